"""The control plane over real Zenoh: a router, the control service and the coordinator as real processes on
loopback. A PATCH of a TTC threshold changes the coordinator's mandatory set at the very next frame, and a restarted
coordinator starts with the current version (latest-value query), not the one it was started with.

The test process plays the fusion head: it publishes one detections frame at a time (a car 30 m ahead closing at
15 m/s: TTC ~1.8 s, outside the braking cone of a standing ego, so only the TTC rule can make it mandatory).
"""
from __future__ import annotations

import os
import time

import httpx
import numpy as np
import pytest

from mmbev.sensors import Box3D
from mmbev.transport import topics
from mmbev.transport.messages import Detections
from mmbev.mesh import free_port
from mmbev.transport.runtime import Node
from service_procs import Proc

TOKEN = "service-test-token-0123456789"


@pytest.fixture
def mesh(tmp_path, monkeypatch):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    http_port = free_port()
    token_file = tmp_path / "token"
    token_file.write_text(TOKEN + "\n")
    env = dict(os.environ, MMBEV_ZENOH_CONNECT=endpoint, PYTHONUNBUFFERED="1", MMBEV_CONTROL__PORT=str(http_port),
               MMBEV_CONTROL__TOKEN_FILE=str(token_file))
    env.pop("MMBEV_ZENOH_LISTEN", None)
    monkeypatch.setenv("MMBEV_ZENOH_CONNECT", endpoint)
    procs = []

    def start(*args, wait_for=None):
        p = Proc(list(args), env)
        procs.append(p)
        if wait_for:
            p.wait_line(wait_for, 60)
        return p
    start("-m", "mmbev.transport.router", "--listen", endpoint, wait_for="mmbev router listening")
    yield start, f"http://127.0.0.1:{http_port}"
    for p in reversed(procs):
        p.stop(strict=False)


def _frame(frame: int) -> Detections:
    car = Box3D("car", np.array([30.0, 0.0, 0.8]), np.array([1.9, 4.6, 1.6]), 0.0, np.array([-15.0, 0.0]),
                instance_id="car-1")
    return Detections(stamp_ns=1_000_000 * (frame + 1), boxes=[car], frame_id="global",
                      meta={"frame": frame, "t": [0.0, 0.0, 0.0], "q": [1.0, 0.0, 0.0, 0.0],
                            "exposure_wall_ns": time.time_ns(), "stage_s": {}})


def _record(pub, sub, frame: int, timeout: float = 30.0, repeat: bool = True) -> dict:
    """Publish `frame` (again every 0.2 s while nothing answers, when `repeat`) until its criticality arrives."""
    deadline = time.monotonic() + timeout
    pub.put(_frame(frame))
    next_put = time.monotonic() + 0.2
    while time.monotonic() < deadline:
        msg = sub.recv(timeout=0.05)
        if msg is not None and msg.meta.get("frame") == frame:
            return msg.meta
        if repeat and time.monotonic() >= next_put:
            pub.put(_frame(frame))
            next_put = time.monotonic() + 0.2
    raise AssertionError(f"no criticality record for frame {frame} within {timeout} s")


def _wait_http(client: httpx.Client, timeout: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            return client.get("/v1/config").raise_for_status().json()
        except httpx.HTTPError:
            time.sleep(0.2)
    raise AssertionError("the control plane did not answer HTTP")


def test_ttc_patch_changes_the_mandatory_set_at_the_next_frame(mesh):
    start, url = mesh
    control = start("-m", "mmbev.cli", "service", "control")
    coordinator = start("-m", "mmbev.cli", "service", "coordinator")
    with Node("fusion_head") as node, httpx.Client(base_url=url, timeout=10.0) as client:
        pub = node.publisher(topics.topic("detections"))
        crit = node.subscriber(topics.topic("criticality"), queue="fifo", depth=64)
        current = _wait_http(client)
        assert current["version"] == 1 and current["config"]["criticality"]["tau_motorized_s"] == 2.5

        before = _record(pub, crit, frame=1)
        assert before["mandatory"] == 1 and before["safety"] == 1 and before["geometry"] == 0, before
        assert before["config_version"] == 1  # the coordinator runs the control plane's version

        r = client.patch("/v1/config", json={"criticality": {"tau_motorized_s": 1.0}},
                         headers={"Authorization": f"Bearer {TOKEN}", "If-Match": client.get("/v1/config")
                                  .headers["ETag"], "X-Actor": "service-test"})
        assert r.status_code == 200, r.text
        assert r.json()["version"] == 2 and r.json()["restart_required"] == []

        # The very next frame is classified with the new threshold: no repeat, one frame.
        after = _record(pub, crit, frame=2, repeat=False, timeout=10.0)
        assert after["config_version"] == 2, after
        assert after["mandatory"] == 0 and after["safety"] == 0, after

        # A restarted coordinator fetches the current version at start (latest-value query of `config`).
        assert coordinator.stop() == 0
        start("-m", "mmbev.cli", "service", "coordinator")
        restarted = _record(pub, crit, frame=3)
        assert restarted["config_version"] == 2 and restarted["mandatory"] == 0, restarted

        # /v1/status sees it alive, running version 2; history says who changed what.
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            entry = client.get("/v1/status").json()["services"]["coordinator"]
            if entry["alive"] and entry.get("config_version") == 2:
                break
            _record(pub, crit, frame=4)  # keep the loop (and its status reports) turning
            time.sleep(0.2)
        assert entry["alive"] and entry["config_version"] == 2 and entry["version"], entry
        hist = client.get("/v1/config/history").json()["history"]
        assert hist[-1]["actor"].startswith("service-test") and hist[-1]["changes"] == [
            {"path": "criticality.tau_motorized_s", "old": 2.5, "new": 1.0}]
        assert client.get("/v1/criticality/latest").json()["frame"] >= 3
    assert control.stop() == 0


def _config_replies(session, timeout: float = 2.0) -> list:
    from mmbev.transport import messages
    out = []
    for reply in session.get(topics.key("config"), timeout=timeout):
        if reply.ok is not None:
            s = reply.ok
            out.append(messages.decode_message(s.attachment.to_bytes(), s.payload.to_bytes(), "config").meta)
    return out


def test_one_config_owner_the_control_plane_when_it_runs(mesh):
    """mmbev up's supervisor answers the config query only while no control plane is alive, and afterwards
    with the last version the control plane announced."""
    from mmbev.config import load_config
    from mmbev.mesh import ConfigFallback
    from mmbev.transport.runtime import open_session
    start, url = mesh
    with open_session(connect=[os.environ["MMBEV_ZENOH_CONNECT"]]) as session:
        fallback = ConfigFallback(session, load_config(environ={}))
        try:
            replies = _config_replies(session)
            assert [(r["version"], r["store"]) for r in replies] == [(1, None)]
            control = start("-m", "mmbev.cli", "service", "control")
            with httpx.Client(base_url=url, timeout=10.0) as client:
                _wait_http(client)
                deadline = time.monotonic() + 20
                while fallback.handovers == 0 and time.monotonic() < deadline:
                    fallback.poll()
                    time.sleep(0.1)
                assert fallback.handovers == 1
                r = client.patch("/v1/config", json={"criticality": {"d_min_m": 15.0}},
                                 headers={"Authorization": f"Bearer {TOKEN}", "If-Match": "1"})
                assert r.status_code == 200, r.text
                store = r.json()["store"]
                replies = _config_replies(session)
                assert [(x["version"], x["store"]) for x in replies] == [(2, store)]  # the control plane alone
            assert control.stop() == 0
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline:
                fallback.poll()
                replies = _config_replies(session, timeout=0.5)
                if replies and replies[0].get("store") == store:
                    break
                time.sleep(0.1)
            assert [(x["version"], x["store"]) for x in replies] == [(2, store)]  # kept, not the startup one
            assert replies[0]["config"]["criticality"]["d_min_m"] == 15.0
            # A restarted control plane carries on with those values (a new store, so old ETags are stale).
            start("-m", "mmbev.cli", "service", "control")
            with httpx.Client(base_url=url, timeout=10.0) as client:
                again = _wait_http(client)
                assert again["store"] != store and again["config"]["criticality"]["d_min_m"] == 15.0
                assert client.get("/v1/config/history").json()["history"][0]["actor"].startswith("restored")
                r = client.patch("/v1/config", json={"criticality": {"d_min_m": 16.0}},
                                 headers={"Authorization": f"Bearer {TOKEN}", "If-Match": f'"2-{store}"'})
                assert r.status_code == 412
        finally:
            fallback.close()
