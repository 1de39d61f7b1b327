"""The two-host profiles' security as zenoh enforces it, on 127.0.0.1 in this process: the Orin router
(configs/zenoh/orin.json5: TLS with mutual authentication, the access-control policy), one of the Orin's own
services as a loopback peer (workstation.json5), and laptop clients (laptop.json5) with the certificates
deploy/make-certs.sh makes. Every topic of the table is tried: a client with the laptop's certificate gets exactly
the laptop services' topics through, a certificate with another common name gets nothing through either way, and
a client without a certificate from the CA cannot open a session. (Across two network namespaces, with the
pipeline running: tests/deploy/test_two_hosts.py.)"""
from __future__ import annotations

import shutil
import subprocess
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from deploy_mesh import free_ports, wait_until
from mmbev.transport import acl
from mmbev.transport import topics
from mmbev.transport.runtime import open_session

REPO = Path(__file__).resolve().parents[2]
MAKE_CERTS = REPO / "deploy" / "make-certs.sh"
ROBOT = "ego"
CONNECT_TIMEOUT = {"connect/timeout_ms": 1000}  # a refused client gives up after 1 s (laptop.json5: 5 s)
needs_openssl = pytest.mark.skipif(shutil.which("openssl") is None, reason="no openssl to make certificates")


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    if shutil.which("openssl") is None:
        pytest.skip("no openssl to make certificates")
    root = tmp_path_factory.mktemp("certs")
    good, rogue = root / "ca", root / "rogue"
    r = subprocess.run(["sh", str(MAKE_CERTS), "-c", "laptop", "-c", "intruder", str(good), "IP:127.0.0.1"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    r = subprocess.run(["sh", str(MAKE_CERTS), str(rogue), "IP:127.0.0.1"], capture_output=True, text=True,
                       timeout=60)  # another CA: its laptop.pem has the right common name, the wrong issuer
    assert r.returncode == 0, r.stderr
    return SimpleNamespace(good=good, rogue=rogue)


class Collector:
    """(key, payload) of every sample a subscriber receives."""

    def __init__(self, session, key_expr):
        self.lock = threading.Lock()
        self.samples: list = []
        self.sub = session.declare_subscriber(key_expr, self._on)

    def _on(self, sample):
        with self.lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes()))

    def keys(self, payload: bytes) -> set:
        with self.lock:
            return {k for k, p in self.samples if p == payload}


@pytest.fixture
def orin(certs):
    tcp, tls = free_ports(2)
    router = open_session("orin", listen=[f"tcp/127.0.0.1:{tcp}", f"tls/127.0.0.1:{tls}"], certs=certs.good)
    peer = open_session("workstation", listen="tcp/127.0.0.1:0", connect=f"tcp/127.0.0.1:{tcp}",
                        shared_memory=False)
    try:
        yield SimpleNamespace(router=router, peer=peer, tls=f"tls/127.0.0.1:{tls}", tcp=f"tcp/127.0.0.1:{tcp}")
    finally:
        peer.close()
        router.close()


def laptop_client(orin, certs, cert: str = "laptop", folder=None, connect=None, **tls):
    """A laptop.json5 client that trusts the real CA and presents certificate `cert` from `folder` (default: the
    real CA's folder); `tls` overrides transport.link.tls settings."""
    overrides = dict(CONNECT_TIMEOUT)
    overrides.update({"transport/link/tls/root_ca_certificate": str(certs.good / "ca.pem"),
                      "transport/link/tls/connect_certificate": f"{cert}.pem",
                      "transport/link/tls/connect_private_key": f"{cert}.key"})
    overrides.update({f"transport/link/tls/{k}": v for k, v in tls.items()})
    return open_session("laptop", connect=connect or orin.tls, certs=folder or certs.good, overrides=overrides)


def _alive(session) -> set:
    out = set()
    for reply in session.liveliness().get(topics.alive_key("*", ROBOT), timeout=1.0):
        if reply.ok is not None:
            out.add(topics.service_of_alive_key(str(reply.ok.key_expr), ROBOT))
    return out


def _put_all(session, payload: bytes) -> list:
    """Publish `payload` once on every topic of the table, after the router has announced the Orin peer's
    subscriber to each publisher (so nothing is held back for want of a subscriber: a missing sample was dropped)."""
    pubs = [session.declare_publisher(t.key(ROBOT)) for t in topics.TOPICS.values()]
    assert wait_until(lambda: all(p.matching_status.matching for p in pubs), 10, 0.05), \
        "the laptop client never saw the Orin peer's subscriber"
    for p in pubs:
        p.put(payload)
    return pubs


@needs_openssl
def test_make_certs_issues_a_chain_the_ca_verifies(tmp_path, certs):
    good = certs.good
    for name in ("router", "laptop", "intruder"):
        assert (good / f"{name}.pem").is_file() and (good / f"{name}.key").stat().st_mode & 0o077 == 0, name
    # the CA's private key never sits in the folder compose mounts into the containers: it is beside it
    ca_key = good.parent / f"{good.name}.ca" / "ca.key"
    assert (good / "ca.pem").is_file() and not (good / "ca.key").exists()
    assert ca_key.is_file() and ca_key.stat().st_mode & 0o077 == 0
    text = subprocess.run(["openssl", "x509", "-in", str(good / "router.pem"), "-noout", "-subject", "-ext",
                           "subjectAltName,extendedKeyUsage"], capture_output=True, text=True, check=True).stdout
    assert "CN = mmbev-router" in text and "IP Address:127.0.0.1" in text and "Server Authentication" in text
    text = subprocess.run(["openssl", "x509", "-in", str(good / "laptop.pem"), "-noout", "-subject", "-ext",
                           "extendedKeyUsage"], capture_output=True, text=True, check=True).stdout
    assert f"CN = {acl.LAPTOP_CN}" in text and "Client Authentication" in text
    v = subprocess.run(["openssl", "verify", "-CAfile", str(good / "ca.pem"), str(certs.rogue / "laptop.pem")],
                       capture_output=True, text=True)
    assert v.returncode != 0  # the rogue CA's certificate does not chain to ours
    # a second run reuses the CA and only issues what it is asked for
    ca_before = (good / "ca.pem").read_bytes()
    again = tmp_path / "again"
    shutil.copytree(good, again)
    shutil.copytree(good.parent / f"{good.name}.ca", tmp_path / "again.ca")
    r = subprocess.run(["sh", str(MAKE_CERTS), "-c", "viewer", str(again), "DNS:orin.local"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0 and "reusing the CA" in r.stdout, r.stderr
    assert (again / "ca.pem").read_bytes() == ca_before and (again / "viewer.pem").is_file()
    for bad in (["/tmp/x", "FOO:bar"], ["-c", "../evil", str(tmp_path / "y")], ["-d", "ten", str(tmp_path / "z")],
                []):
        r = subprocess.run(["sh", str(MAKE_CERTS), *bad], capture_output=True, text=True, timeout=30)
        assert r.returncode == 2, (bad, r.stdout, r.stderr)


def test_laptop_certificate_passes_exactly_the_laptop_services_topics(orin, certs):
    owned = {t.key(ROBOT) for t in acl.laptop_topics()}
    every = {t.key(ROBOT) for t in topics.TOPICS.values()}
    at_orin = Collector(orin.peer, f"mmbev/{ROBOT}/**")
    with laptop_client(orin, certs) as laptop:
        at_laptop = Collector(laptop, f"mmbev/{ROBOT}/**")
        # publish: exactly the laptop's own topics reach the Orin
        _put_all(laptop, b"from-laptop")
        assert wait_until(lambda: at_orin.keys(b"from-laptop") >= owned, 10, 0.05), owned - at_orin.keys(
            b"from-laptop")
        time.sleep(0.5)  # the denied ones had the same link and the same time to arrive
        assert at_orin.keys(b"from-laptop") == owned
        assert "mmbev/ego/feature/camera" not in at_orin.keys(b"from-laptop")
        # subscribe: everything the Orin publishes reaches the laptop
        orin_pubs = [orin.peer.declare_publisher(k) for k in sorted(every)]
        assert wait_until(lambda: all(p.matching_status.matching for p in orin_pubs), 10, 0.05)
        for p in orin_pubs:
            p.put(b"from-orin")
        assert wait_until(lambda: at_laptop.keys(b"from-orin") == every, 10, 0.05), every - at_laptop.keys(
            b"from-orin")
        # liveliness: the laptop holds tokens for its own services only
        tokens = [laptop.liveliness().declare_token(topics.alive_key(s, ROBOT)) for s in topics.SERVICES]
        assert wait_until(lambda: _alive(orin.peer) >= set(acl.LAPTOP_SERVICES), 10, 0.1)
        time.sleep(0.3)
        assert _alive(orin.peer) == set(acl.LAPTOP_SERVICES)
        # queryables: the Orin's get is answered for the laptop's own queryable topics only
        queryable = [t for t in topics.TOPICS.values() if t.queryable]
        qs = [laptop.declare_queryable(t.key(ROBOT), lambda q: q.reply(q.key_expr, b"laptop-answer"))
              for t in queryable]
        time.sleep(0.5)

        def answered(t):
            return any(r.ok is not None and r.ok.payload.to_bytes() == b"laptop-answer"
                       for r in orin.peer.get(t.key(ROBOT), timeout=1.0))
        assert wait_until(lambda: answered(topics.topic("calibration")), 10, 0.1)
        assert {t.name for t in queryable if answered(t)} == {t.name for t in acl.laptop_topics() if t.queryable}
        for e in (*tokens, *qs):
            e.undeclare()


def test_other_common_name_gets_nothing_through_either_way(orin, certs):
    """A certificate from the right CA but not the laptop's common name: the TLS session opens, the access control
    matches no subject and denies (default) everything it sends and everything sent to it."""
    at_orin = Collector(orin.peer, f"mmbev/{ROBOT}/**")
    with laptop_client(orin, certs, cert="intruder") as intruder, laptop_client(orin, certs) as laptop:
        got_intruder = Collector(intruder, f"mmbev/{ROBOT}/**")
        got_laptop = Collector(laptop, f"mmbev/{ROBOT}/**")
        token = intruder.liveliness().declare_token(topics.alive_key("sync", ROBOT))
        pub = orin.peer.declare_publisher(topics.key("detections", ROBOT))
        pubs = [intruder.declare_publisher(t.key(ROBOT)) for t in topics.TOPICS.values()]

        def flowing():  # the Orin's detections reach the real laptop client: the mesh works meanwhile
            pub.put(b"from-orin")
            for p in pubs:
                p.put(b"from-intruder")
            return got_laptop.keys(b"from-orin")
        assert wait_until(flowing, 10, 0.1)
        for _ in range(10):
            flowing()
            time.sleep(0.05)
        time.sleep(0.5)
        assert got_intruder.keys(b"from-orin") == set()
        assert at_orin.keys(b"from-intruder") == set()
        assert "sync" not in _alive(orin.peer)
        assert not any(r.ok is not None for r in intruder.get(topics.key("detections", ROBOT), timeout=0.5))
        token.undeclare()


def test_client_without_a_certificate_from_the_ca_is_refused(orin, certs, caplog):
    """The router's TLS handshake needs a client certificate from ca.pem: zenoh.open on the client fails (and the
    runtime logs what to check, since zenoh's message reads like an unreachable router)."""
    from zenoh import ZError
    cases = {
        "certificate from another CA": lambda: laptop_client(orin, certs, folder=certs.rogue),
        "no client certificate": lambda: laptop_client(orin, certs, connect_certificate=None,
                                                       connect_private_key=None, enable_mtls=False),
        "plain TCP to the TLS port": lambda: open_session("laptop", connect=orin.tls.replace("tls/", "tcp/"),
                                                          certs=certs.good, overrides=CONNECT_TIMEOUT),
        # the router certificate names 127.0.0.1 only: verify_name_on_connect refuses it under another name
        "router under a name its certificate lacks": lambda: laptop_client(
            orin, certs, connect=orin.tls.replace("127.0.0.1", "localhost")),
    }
    for what, open_client in cases.items():
        caplog.clear()
        with pytest.raises(ZError, match="Unable to connect"):
            s = open_client()
            s.close()
            pytest.fail(f"{what}: the session opened")
        if "TCP" not in what:
            assert "no zenoh session over TLS to tls/" in caplog.text, what
    with laptop_client(orin, certs) as s:  # the same router takes the laptop's certificate
        assert s.info.routers_zid()
