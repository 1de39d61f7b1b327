"""The two-host layout on one machine: two network namespaces this test creates ("orin" and "laptop"), joined by a
veth pair whose ends get 10.77.0.1/30 and 10.77.0.2/30 inside those namespaces only. The Orin runs the router
(configs/zenoh/orin.json5) and the encoders, fusion head and mandatory lane as peers on its loopback (workstation.json5); the laptop
runs ingest, sync and the coordinator as clients of the Orin's router (laptop.json5). Detections must flow: the
laptop's coordinator answers the Orin's detections with criticality records, and a laptop observer sees both.
No address outside the two namespaces is ever a target."""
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
ROUTER = f"tcp/{ORIN_IP}:7447"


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


def test_mesh_split_across_orin_and_laptop(two_hosts, scene_cache, tmp_path):
    orin, laptop = two_hosts
    base = dict(os.environ, MMBEV_SIM__CACHE_DIR=scene_cache, MMBEV_METRICS__BASE_PORT="0",
                MMBEV_PIPELINE__CAMERA_DEADLINE_S="1.0")
    base.pop("MMBEV_ZENOH_LISTEN", None)
    orin_env = dict(base, MMBEV_ZENOH_CONFIG="workstation", MMBEV_ZENOH_CONNECT="tcp/127.0.0.1:7447")
    laptop_env = dict(base, MMBEV_ZENOH_CONFIG="laptop", MMBEV_ZENOH_CONNECT=ROUTER)
    orin_sup = Supervisor(
        [Child("router", _in(orin, python_argv_module("mmbev.transport.router", "--config", "orin", "--listen",
                                                      f"{ROUTER},tcp/127.0.0.1:7447")), restart=False)]
        + [Child(n, _in(orin, python_argv("service", n)), restart=False)
           for n in ("fusion_head", "lidar_encoder", "camera_encoder", "mandatory_lane")],
        env=orin_env, log_dir=str(tmp_path / "orin"))
    laptop_sup = Supervisor(
        [Child(n, _in(laptop, python_argv("service", n)), restart=False) for n in ("coordinator", "sync")]
        + [Child("ingest", _in(laptop, python_argv("service", "ingest", *ingest_args(0.5))), restart=False)],
        env=laptop_env, log_dir=str(tmp_path / "laptop"))
    orin_sup.start()
    laptop_sup.start()
    try:
        obs = subprocess.run(_in(laptop, [sys.executable, "-c", OBSERVER, "150"]), env=laptop_env,
                             capture_output=True, text=True, timeout=200)
        alive = {**orin_sup.alive(), **laptop_sup.alive()}
    finally:
        laptop_sup.stop()
        orin_sup.stop()
    logs = {f"{d.name}/{p.name}": p.read_text()[-1200:] for d in (tmp_path / "orin", tmp_path / "laptop")
            for p in d.glob("*.log")}
    assert obs.returncode == 0, obs.stderr[-3000:]
    seen = json.loads(obs.stdout.strip().splitlines()[-1])
    assert all(alive.values()), (alive, logs)
    assert seen["detections"] >= 5, (seen, logs)
    assert seen["fused"] >= 3, f"camera features did not reach the Orin's fusion head: {seen}"
    assert seen["criticality"] >= 5, f"the laptop's coordinator did not answer the Orin's detections: {seen}"
    assert seen["mandatory"] >= 5, f"the Orin's mandatory lane did not reach the laptop: {seen}"
