"""The two-host layout on one machine: two network namespaces this test creates ("orin" and "laptop"), joined by a
veth pair whose ends get 10.77.0.1/30 and 10.77.0.2/30 inside those namespaces only. The Orin runs the router
(configs/zenoh/orin.json5, as shipped: loopback TCP for its own services, TLS with mutual authentication and the
access-control policy for the LAN) and the encoders, fusion head and mandatory lane as peers on its loopback
(workstation.json5); the laptop runs ingest, sync and the coordinator as TLS clients of the Orin's router
(laptop.json5) with certificates from deploy/make-certs.sh. Detections must flow: the laptop's coordinator answers
the Orin's detections with criticality records, and a laptop observer sees both. Then, with the pipeline still
running, intruders on the laptop's side of the link: a certificate from another CA and no certificate cannot open
a session, a certificate from the right CA with another common name receives nothing and gets nothing through,
and the laptop's own certificate cannot publish a topic of the Orin's (its feature/camera and detections never
reach an Orin subscriber, while its status/control does). No address outside the two namespaces is ever a
target. (Every topic of the table against the policy, on loopback: tests/deploy/test_zenoh_tls.py.)"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap

import pytest

from deploy_mesh import ingest_args
from mmbev.mesh.processes import python_argv_module
from mmbev.mesh.supervisor import Child, Supervisor, python_argv

pytestmark = pytest.mark.slow
ORIN_IP, LAPTOP_IP = "10.77.0.1", "10.77.0.2"
ROUTER = f"tls/{ORIN_IP}:7448"  # orin.json5's LAN listener (tls/0.0.0.0:7448 inside the Orin namespace)
MAKE_CERTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "deploy", "make-certs.sh")


def _ip(*args, check=True):
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10, check=check)


@pytest.fixture
def two_hosts():
    if shutil.which("ip") is None:
        pytest.skip("no `ip` (iproute2) to create network namespaces")
    tag = str(os.getpid() % 100000)
    orin, laptop = f"mmbev-orin-{tag}", f"mmbev-laptop-{tag}"
    veth_o, veth_l = f"mbo{tag}", f"mbl{tag}"
    r = _ip("netns", "add", orin, check=False)
    if r.returncode != 0:
        pytest.skip(f"cannot create network namespaces here: {r.stderr.strip()}")
    try:
        _ip("netns", "add", laptop)
        _ip("link", "add", veth_o, "type", "veth", "peer", "name", veth_l)
        _ip("link", "set", veth_o, "netns", orin)
        _ip("link", "set", veth_l, "netns", laptop)
        for ns, dev, addr in ((orin, veth_o, ORIN_IP), (laptop, veth_l, LAPTOP_IP)):
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", ns, "addr", "add", f"{addr}/30", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
        ping = subprocess.run(["ip", "netns", "exec", laptop, "python3", "-c",
                               f"import socket; s=socket.socket(); s.settimeout(2); "
                               f"print(s.connect_ex(('{ORIN_IP}', 9)))"], capture_output=True, text=True, timeout=10)
        assert ping.returncode == 0, ping.stderr  # the link is up (port 9: refused, i.e. reachable)
        yield orin, laptop
    finally:
        for ns in (orin, laptop):  # deleting a namespace removes its end of the veth pair, and so the pair
            _ip("netns", "del", ns, check=False)


@pytest.fixture
def certs(tmp_path):
    """The test CA's folder (router certificate for 10.77.0.1, clients laptop and intruder) and a rogue CA's."""
    if shutil.which("openssl") is None:
        pytest.skip("no openssl to make certificates")
    good, rogue = str(tmp_path / "certs"), str(tmp_path / "rogue")
    for argv in (["-c", "laptop", "-c", "intruder", good, f"IP:{ORIN_IP}"], [rogue, f"IP:{ORIN_IP}"]):
        r = subprocess.run(["sh", MAKE_CERTS, *argv], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
    return good, rogue


def _in(ns, argv):
    return ["ip", "netns", "exec", ns, *argv]


OBSERVER = textwrap.dedent("""
    import json, sys, time
    from mmbev.transport import topics
    from mmbev.transport.runtime import TopicSubscriber, open_session
    seen = {"detections": 0, "fused": 0, "criticality": 0, "plans": 0, "mandatory": 0}
    deadline = time.monotonic() + float(sys.argv[1])
    with open_session("laptop") as s:
        det = TopicSubscriber(s, topics.topic("detections"), "ego", queue="fifo", depth=1000)
        crit = TopicSubscriber(s, topics.topic("criticality"), "ego", queue="fifo", depth=1000)
        mand = TopicSubscriber(s, topics.topic("detections/mandatory"), "ego", queue="fifo", depth=1000)
        while time.monotonic() < deadline and not (seen["criticality"] >= 5 and seen["fused"] >= 3
                                                   and seen["mandatory"] >= 5):
            d = det.recv(timeout=0.2)
            if d is not None:
                seen["detections"] += 1
                seen["fused"] += 0 if d.meta.get("lidar_only") else 1
            while crit.poll() is not None:
                seen["criticality"] += 1
            while mand.poll() is not None:
                seen["mandatory"] += 1
        det.close(); crit.close(); mand.close()
    print(json.dumps(seen), flush=True)
""")


# An Orin-side subscriber (a loopback peer like the Orin's services) that records the intruders' samples.
PROBE = textwrap.dedent("""
    import json, sys, threading
    from mmbev.transport.runtime import open_session
    got, lock = {}, threading.Lock()
    def on(sample):
        payload = sample.payload.to_bytes()
        if payload.startswith(b"probe-"):
            with lock:
                got.setdefault(str(sample.key_expr), []).append(payload.decode())
    with open_session("workstation", shared_memory=False) as s:
        sub = s.declare_subscriber("mmbev/ego/**", on)
        print("ready", flush=True)
        sys.stdin.readline()  # until the test says the attack is over
        sub.undeclare()
    with lock:
        print(json.dumps(got), flush=True)
""")

# The intruders, on the laptop's side of the link.
ATTACK = textwrap.dedent("""
    import json, os, sys, threading, time
    import zenoh
    from mmbev.transport.runtime import open_session
    certs, rogue = sys.argv[1], sys.argv[2]
    ca = os.path.join(certs, "ca.pem")
    fast = {"connect/timeout_ms": 2000}
    def client(cert, folder=certs, **tls):
        o = dict(fast, **{"transport/link/tls/root_ca_certificate": ca,
                          "transport/link/tls/connect_certificate": cert + ".pem",
                          "transport/link/tls/connect_private_key": cert + ".key"})
        o.update({"transport/link/tls/" + k: v for k, v in tls.items()})
        return open_session("laptop", certs=folder, overrides=o)
    out = {"refused": {}}
    for what, make in (("other CA", lambda: client("laptop", rogue)),
                       ("no certificate", lambda: client("laptop", connect_certificate=None,
                                                         connect_private_key=None, enable_mtls=False))):
        try:
            make().close()
            out["refused"][what] = None
        except zenoh.ZError as err:
            out["refused"][what] = str(err)
    def counter(session, key):
        n = [0]
        def on(_sample):
            n[0] += 1
        return n, session.declare_subscriber(key, on)
    with client("intruder") as intruder, client("laptop") as laptop:
        n_intruder, s1 = counter(intruder, "mmbev/ego/detections")
        n_laptop, s2 = counter(laptop, "mmbev/ego/detections")
        mine = {k: laptop.declare_publisher("mmbev/ego/" + k) for k in ("feature/camera", "detections",
                                                                        "status/control")}
        theirs = [intruder.declare_publisher("mmbev/ego/" + k) for k in ("bundle", "status/control")]
        deadline = time.monotonic() + 15  # the router announces the Orin's subscribers to the laptop client
        while time.monotonic() < deadline and not all(p.matching_status.matching for p in mine.values()):
            time.sleep(0.05)
        out["matching"] = {k: p.matching_status.matching for k, p in mine.items()}
        for _ in range(20):
            for p in mine.values():
                p.put(b"probe-laptop")
            for p in theirs:
                p.put(b"probe-intruder")
            time.sleep(0.05)
        deadline = time.monotonic() + 15  # until the Orin's detections have reached the laptop meanwhile
        while time.monotonic() < deadline and n_laptop[0] < 3:
            time.sleep(0.1)
        time.sleep(1.0)
        out.update(laptop_detections=n_laptop[0], intruder_detections=n_intruder[0])
        s1.undeclare(); s2.undeclare()
    print(json.dumps(out), flush=True)
""")


def test_mesh_split_across_orin_and_laptop(two_hosts, certs, scene_cache, tmp_path):
    orin, laptop = two_hosts
    good, rogue = certs
    base = dict(os.environ, MMBEV_SIM__CACHE_DIR=scene_cache, MMBEV_METRICS__BASE_PORT="0",
                MMBEV_PIPELINE__CAMERA_DEADLINE_S="1.0", MMBEV_ZENOH_CERTS=good)
    base.pop("MMBEV_ZENOH_LISTEN", None)
    orin_env = dict(base, MMBEV_ZENOH_CONFIG="workstation", MMBEV_ZENOH_CONNECT="tcp/127.0.0.1:7447")
    laptop_env = dict(base, MMBEV_ZENOH_CONFIG="laptop", MMBEV_ZENOH_CONNECT=ROUTER)
    orin_sup = Supervisor(  # the router listens where orin.json5 says: tcp/127.0.0.1:7447 and tls/0.0.0.0:7448
        [Child("router", _in(orin, python_argv_module("mmbev.transport.router", "--config", "orin")), restart=False)]
        + [Child(n, _in(orin, python_argv("service", n)), restart=False)
           for n in ("fusion_head", "lidar_encoder", "camera_encoder", "mandatory_lane")],
        env=orin_env, log_dir=str(tmp_path / "orin"))
    laptop_sup = Supervisor(
        [Child(n, _in(laptop, python_argv("service", n)), restart=False) for n in ("coordinator", "sync")]
        + [Child("ingest", _in(laptop, python_argv("service", "ingest", *ingest_args(0.5))), restart=False)],
        env=laptop_env, log_dir=str(tmp_path / "laptop"))
    orin_sup.start()
    laptop_sup.start()
    probe = attack = None
    try:
        obs = subprocess.run(_in(laptop, [sys.executable, "-c", OBSERVER, "150"]), env=laptop_env,
                             capture_output=True, text=True, timeout=200)
        probe = subprocess.Popen(_in(orin, [sys.executable, "-c", PROBE]), env=orin_env, stdin=subprocess.PIPE,
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        ready = probe.stdout.readline().strip()
        if ready == "ready":
            attack = subprocess.run(_in(laptop, [sys.executable, "-c", ATTACK, good, rogue]), env=laptop_env,
                                    capture_output=True, text=True, timeout=120)
        probed, probe_err = probe.communicate("done\n", timeout=30)
        alive = {**orin_sup.alive(), **laptop_sup.alive()}
    finally:
        if probe is not None and probe.poll() is None:
            probe.kill()
        laptop_sup.stop()
        orin_sup.stop()
    logs = {f"{d.name}/{p.name}": p.read_text()[-1200:] for d in (tmp_path / "orin", tmp_path / "laptop")
            for p in d.glob("*.log")}
    assert obs.returncode == 0, (obs.stderr[-3000:], logs)
    seen = json.loads(obs.stdout.strip().splitlines()[-1])
    assert all(alive.values()), (alive, logs)
    assert seen["detections"] >= 5, (seen, logs)
    assert seen["fused"] >= 3, f"camera features did not reach the Orin's fusion head: {seen}"
    assert seen["criticality"] >= 5, f"the laptop's coordinator did not answer the Orin's detections: {seen}"
    assert seen["mandatory"] >= 5, f"the Orin's mandatory lane did not reach the laptop: {seen}"

    assert ready == "ready", probe_err[-3000:]
    assert attack.returncode == 0, attack.stderr[-3000:]
    out = json.loads(attack.stdout.strip().splitlines()[-1])
    got = json.loads(probed.strip().splitlines()[-1])
    for what, err in out["refused"].items():  # the TLS handshake fails: zenoh.open gives up
        assert err is not None and "Unable to connect" in err, f"a client with {what} opened a session: {out}"
    assert out["matching"] == {"feature/camera": True, "detections": True, "status/control": True}, out
    assert "probe-laptop" in got.get("mmbev/ego/status/control", []), f"the laptop's own topic did not pass: {got}"
    for key in ("mmbev/ego/feature/camera", "mmbev/ego/detections"):
        assert key not in got, f"the laptop published {key}, which only the Orin's services may: {got}"
    assert not any("probe-intruder" in v for v in got.values()), f"the intruder's samples reached the Orin: {got}"
    assert out["laptop_detections"] >= 3 and out["intruder_detections"] == 0, out
