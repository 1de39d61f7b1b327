"""The control plane over real Zenoh: a router, the control service and the coordinator as real processes on
loopback. A PATCH of a TTC threshold changes the coordinator's mandatory set at the very next frame, and a restarted
coordinator starts with the current version (latest-value query), not the one it was started with. A restarted
control plane resumes its history from control.data_dir (same store, next version, rollback to a version from
before); a damaged history file or the shipped placeholder token stop it with exit 2 and the reason; without a
token it is read-only.

The test process plays the fusion head: it publishes one detections frame at a time (a car 30 m ahead closing at
15 m/s: TTC ~1.8 s, outside the braking cone of a standing ego, so only the TTC rule can make it mandatory).
"""
from __future__ import annotations

import os
import time

import httpx
import numpy as np
import pytest

from mmbev.core.sensors import Box3D
from mmbev.transport import topics
from mmbev.transport.messages import Detections
from mmbev.mesh.processes import free_port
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
               MMBEV_CONTROL__TOKEN_FILE=str(token_file), MMBEV_CONTROL__DATA_DIR=str(tmp_path / "history"))
    env.pop("MMBEV_ZENOH_LISTEN", None)
    monkeypatch.setenv("MMBEV_ZENOH_CONNECT", endpoint)
    procs = []

    def start(*args, wait_for=None, **env_extra):
        p = Proc(list(args), dict(env, **env_extra))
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
    from mmbev.config.schema import load_config
    from mmbev.mesh.watch import ConfigFallback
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
            # A restarted control plane resumes its history (control.data_dir): the same store, so the ETag from
            # before the restart still matches, the next version number, every entry kept.
            control = start("-m", "mmbev.cli", "service", "control")
            with httpx.Client(base_url=url, timeout=10.0) as client:
                again = _wait_http(client)
                deadline = time.monotonic() + 20
                while fallback.handovers == 1 and time.monotonic() < deadline:  # as mmbev up's loop does
                    fallback.poll()
                    time.sleep(0.1)
                assert fallback.handovers == 2
                assert again["store"] == store and again["version"] == 2
                assert again["config"]["criticality"]["d_min_m"] == 15.0
                hist = client.get("/v1/config/history").json()["history"]
                assert [h["version"] for h in hist] == [1, 2] and hist[1]["changes"][0]["new"] == 15.0
                r = client.patch("/v1/config", json={"criticality": {"d_min_m": 16.0}},
                                 headers={"Authorization": f"Bearer {TOKEN}", "If-Match": f'"2-{store}"'})
                assert r.status_code == 200 and r.json()["version"] == 3, r.text
                fallback.poll()  # it follows config/update
            assert control.stop() == 0
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline:  # the supervisor answers again, with version 3
                fallback.poll()
                replies = _config_replies(session, timeout=0.5)
                if replies and replies[0].get("version") == 3:
                    break
                time.sleep(0.1)
            assert [(x["version"], x["store"]) for x in replies] == [(3, store)]
            # In memory (control.data_dir empty) it carries on with the values the mesh runs, as version 1 of a new
            # store (new ETags: an old If-Match gets 412).
            start("-m", "mmbev.cli", "service", "control", MMBEV_CONTROL__DATA_DIR="")
            with httpx.Client(base_url=url, timeout=10.0) as client:
                again = _wait_http(client)
                assert again["store"] != store and again["config"]["criticality"]["d_min_m"] == 16.0
                assert client.get("/v1/config/history").json()["history"][0]["actor"].startswith("restored")
                r = client.patch("/v1/config", json={"criticality": {"d_min_m": 17.0}},
                                 headers={"Authorization": f"Bearer {TOKEN}", "If-Match": f'"3-{store}"'})
                assert r.status_code == 412
        finally:
            fallback.close()


def test_the_history_survives_a_control_plane_restart_with_a_new_port(mesh, tmp_path):
    """PATCH twice, kill the control plane, restart it on another port: versions 1..3 with their actors, a
    "startup" version 4 recording the new port, and a rollback to version 2 from before the restart."""
    start, url = mesh
    control = start("-m", "mmbev.cli", "service", "control")
    auth = {"Authorization": f"Bearer {TOKEN}"}
    with httpx.Client(base_url=url, timeout=10.0) as client:
        first = _wait_http(client)
        for actor, value in (("alice", 12.0), ("bob", 13.0)):
            r = client.patch("/v1/config", json={"criticality": {"d_min_m": value}},
                             headers={**auth, "X-Actor": actor, "If-Match": client.get("/v1/config").headers["ETag"]})
            assert r.status_code == 200, r.text
    control.popen.kill()  # no clean shutdown
    control.popen.wait(timeout=10)
    new_port = free_port()
    start("-m", "mmbev.cli", "service", "control", MMBEV_CONTROL__PORT=str(new_port))
    with httpx.Client(base_url=f"http://127.0.0.1:{new_port}", timeout=10.0) as client:
        again = _wait_http(client)
        assert again["store"] == first["store"] and again["version"] == 4
        hist = client.get("/v1/config/history").json()["history"]
        assert [(h["version"], h["kind"], h["actor"].split(" (")[0]) for h in hist] == [
            (1, "initial", "startup"), (2, "patch", "alice"), (3, "patch", "bob"), (4, "startup", "startup")]
        assert hist[3]["changes"] == [{"path": "control.port", "old": int(url.rsplit(":", 1)[1]), "new": new_port}]
        r = client.post("/v1/config/rollback/2", headers={**auth, "If-Match": "4"})
        assert r.status_code == 200 and r.json()["version"] == 5, r.text
        assert r.json()["config"]["criticality"]["d_min_m"] == 12.0 and r.json()["config"]["control"]["port"] == new_port


def test_a_damaged_history_or_the_placeholder_token_stop_the_control_plane_with_exit_2(mesh, tmp_path):
    start, _ = mesh
    history = tmp_path / "damaged"
    history.mkdir()
    (history / "control-ego.sqlite3").write_bytes(b"this is not a database" * 100)
    before = (history / "control-ego.sqlite3").read_bytes()
    p = start("-m", "mmbev.cli", "service", "control", MMBEV_CONTROL__DATA_DIR=str(history))
    line = p.wait_line("mmbev service control:", 60)
    assert str(history / "control-ego.sqlite3") in line and "damaged" in line, line
    assert p.popen.wait(timeout=30) == 2
    assert (history / "control-ego.sqlite3").read_bytes() == before  # never silently reset
    example = os.path.join(os.path.dirname(__file__), "..", "..", "deploy", "control-token.example")
    p = start("-m", "mmbev.cli", "service", "control", MMBEV_CONTROL__TOKEN_FILE=example)
    assert "placeholder" in p.wait_line("mmbev service control:", 60)
    assert p.popen.wait(timeout=30) == 2


def test_without_a_token_the_control_plane_is_read_only(mesh):
    start, url = mesh
    start("-m", "mmbev.cli", "service", "control", MMBEV_CONTROL__TOKEN_FILE="")
    with httpx.Client(base_url=url, timeout=10.0) as client:
        _wait_http(client)
        r = client.patch("/v1/config", json={"criticality": {"d_min_m": 12.0}},
                         headers={"Authorization": f"Bearer {TOKEN}", "If-Match": "*"})
        assert r.status_code == 403 and r.headers["content-type"] == "application/problem+json"
        assert "writes are disabled" in r.json()["detail"]


# ------------------------------------------------------------------ every x-live field, in the running processes
PATCHED = {  # a value for each live criticality field (within its bounds and the section's ordering rules)
    "d_min_m": 20.0, "a_brake_mps2": 3.0, "theta_max_deg": 80.0, "theta_min_deg": 30.0, "speed_low_mps": 8.0,
    "speed_high_mps": 40.0, "tau_vulnerable_s": 4.0, "tau_motorized_s": 5.0, "collision_radius_m": 6.0}


def _flipping_object(field: str):
    """(ego speed, class, position, velocity) of one object the patched value makes mandatory and the default
    does not, found with the pure classifier (the oracle; its rules are unit-tested)."""
    from mmbev.config.schema import CriticalityConfig
    from mmbev.coordinator.criticality import classify
    default, patched = CriticalityConfig(), CriticalityConfig(**{field: PATCHED[field]})
    xs, ys = np.meshgrid(np.arange(-4.0, 60.0, 1.0), np.arange(-20.0, 21.0, 1.0))
    pos = np.column_stack([xs.ravel(), ys.ravel()])
    for speed in (0.0, 5.0, 10.0, 15.0, 25.0):
        for cls in ("car", "pedestrian"):
            for vx in (0.0, -4.0, -10.0):
                v_rel = np.tile([vx - speed, 0.0], (len(pos), 1))
                a = classify(pos, v_rel, [cls] * len(pos), speed, default).mandatory
                b = classify(pos, v_rel, [cls] * len(pos), speed, patched).mandatory
                hit = np.flatnonzero(b & ~a)
                if len(hit):
                    x, y = pos[hit[len(hit) // 2]]
                    return speed, cls, (float(x), float(y)), (vx, 0.0)
    raise AssertionError(f"no object flips with {field}={PATCHED[field]}")


def test_every_live_value_applies_in_the_running_coordinator_within_two_frames(mesh):
    """For each x-live value the coordinator reads: a PATCH over HTTP shows in what the running process publishes
    within two frames. Criticality thresholds: an object the new value makes mandatory is in the next records'
    mandatory set (and tau_motorized_s takes its ROI out of the plan's mandatory ROIs); pipeline.sweeps and
    pipeline.slop_s: the plan's sweep count and sync window follow (sync applies the same bounds to every bundle)."""
    from mmbev.config.schema import Config, flagged_paths
    from mmbev.core.sensors import EgoPose, EgoState, load_rig, rig_to_dict
    from mmbev.transport import messages
    start, url = mesh
    start("-m", "mmbev.cli", "service", "control")
    start("-m", "mmbev.cli", "service", "coordinator")
    live_fields = {p for p in flagged_paths("x-live") if "." in p} | {
        f"criticality.{k}" for k in Config().criticality.model_dump()}
    covered = set()
    with Node("fusion_head") as node, httpx.Client(base_url=url, timeout=10.0) as client:
        calib = node.publisher(topics.topic("calibration"))
        calib.put(messages.Message("calibration", 1, "ego", meta={"rig": rig_to_dict(load_rig())}))
        ego_pub = node.publisher(topics.topic("sensor/ego"))
        det_pub = node.publisher(topics.topic("detections"))
        crit = node.subscriber(topics.topic("criticality"), queue="fifo", depth=64)
        plans = node.subscriber(topics.topic("plan"), queue="fifo", depth=64)
        _wait_http(client)
        frame = [0]

        def step(speed, cls, pos, vel):
            """One frame of one object; returns (criticality record, plan) of that frame."""
            frame[0] += 1
            f = frame[0]
            stamp = 1_000_000_000 + 50_000_000 * f
            pose = EgoPose(stamp, np.zeros(3), np.array([1.0, 0, 0, 0]))
            ego_pub.put_encoded(messages.encode_ego_state(EgoState(stamp, pose, np.array([speed, 0.0, 0.0]), speed,
                                                                   0.0, 0.0), {}))
            time.sleep(0.05)
            box = Box3D(cls, np.array([pos[0], pos[1], 0.8]), np.array([1.9, 4.6, 1.6]), 0.0, np.array(vel),
                        instance_id="obj-1")
            det_pub.put(Detections(stamp_ns=stamp, boxes=[box], frame_id="global",
                                   meta={"frame": f, "t": [0.0, 0.0, 0.0], "q": [1.0, 0.0, 0.0, 0.0],
                                         "exposure_wall_ns": time.time_ns(), "stage_s": {}}))
            record = plan = None
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and (record is None or plan is None):
                m = crit.recv(timeout=0.05)
                if m is not None and m.meta.get("frame") == f:
                    record = m.meta
                p = plans.poll()
                if p is not None and p.meta.get("source_frame") == f:
                    plan = p.meta
            assert record is not None, f"no criticality record for frame {f}"
            return record, plan

        def patch(body):
            r = client.patch("/v1/config", json=body, headers={"Authorization": f"Bearer {TOKEN}", "If-Match": "*"})
            assert r.status_code == 200, r.text
            assert r.json()["restart_required"] == [], r.json()
            return r.json()["version"]

        def within_two_frames(version, scene, ok):
            got = [step(*scene) for _ in range(2)]
            assert any(rec["config_version"] == version and ok(rec, plan) for rec, plan in got), (version, got)

        # the plan needs the calibration: wait for the first one (the core is built once the rig is known)
        deadline = time.monotonic() + 30
        while step(0.0, "car", (30.0, 0.0), (-15.0, 0.0))[1] is None:
            assert time.monotonic() < deadline, "the coordinator never planned (no calibration?)"

        # health flows downstream: detections marked invalid make the criticality record and the plan say so
        frame[0] += 1
        stamp = 1_000_000_000 + 50_000_000 * frame[0]
        det_pub.put(Detections(stamp_ns=stamp, boxes=[], frame_id="global", valid=False,
                               meta={"frame": frame[0], "t": [0.0, 0.0, 0.0], "q": [1.0, 0.0, 0.0, 0.0],
                                     "exposure_wall_ns": time.time_ns(), "stage_s": {}, "inputs_valid": False,
                                     "invalid_inputs": ["fusion_head: no camera features within 0.25 s"]}))
        deadline = time.monotonic() + 10
        while (m := crit.recv(timeout=0.1)) is None or m.meta.get("frame") != frame[0]:
            assert time.monotonic() < deadline, "no criticality record for the invalid frame"
        assert m.valid is False and m.meta["invalid_inputs"] == ["fusion_head: no camera features within 0.25 s"]
        rec, plan = step(0.0, "car", (30.0, 0.0), (-15.0, 0.0))
        assert rec["inputs_valid"] is True and plan["inputs_valid"] is True

        for field in PATCHED:
            scene = _flipping_object(field)
            rec, _ = step(*scene)
            assert rec["mandatory_ids"] == [], (field, scene, rec)
            version = patch({"criticality": {field: PATCHED[field]}})
            within_two_frames(version, scene, lambda rec, plan: rec["mandatory_ids"] == ["obj-1"])
            version = patch({"criticality": {field: None}})  # merge patch null: back to the schema default
            within_two_frames(version, scene, lambda rec, plan: rec["mandatory_ids"] == [])
            covered.add(f"criticality.{field}")

        # tau_motorized_s also reaches the planner's ROIs: the closing car's mandatory ROI leaves the plan
        closing = (0.0, "car", (30.0, 0.0), (-15.0, 0.0))  # TTC ~1.8 s, outside a standing ego's cone
        _, before = step(*closing)
        _, before = step(*closing)
        version = patch({"criticality": {"tau_motorized_s": 1.0}})
        within_two_frames(version, closing,
                          lambda rec, plan: plan is not None and
                          plan["mandatory_roi_count"] == before["mandatory_roi_count"] - 1)
        patch({"criticality": {"tau_motorized_s": None}})

        # pipeline.sweeps bounds the planner's sweep count, pipeline.slop_s its sync window (a parked car: no
        # motion-smear cap, no close TTC narrowing the window)
        parked = (0.0, "car", (30.0, 10.0), (0.0, 0.0))
        _, plan = step(*parked)
        _, plan = step(*parked)
        assert plan["sweeps"] > 2 and plan["far_sweeps"] > 2 and plan["slop_s"] > 0.02, plan
        version = patch({"pipeline": {"sweeps": 2}})  # it bounds the far field's sweeps too (planner.far_range_m)
        within_two_frames(version, parked, lambda rec, plan: plan is not None and plan["sweeps"] == 2
                          and plan["far_sweeps"] == 2)
        covered.add("pipeline.sweeps")
        version = patch({"pipeline": {"slop_s": 0.02}})
        within_two_frames(version, parked, lambda rec, plan: plan is not None and plan["slop_s"] == 0.02)
        covered.add("pipeline.slop_s")
    # the fusion head's live values: the next test; the threat corridor's, read by the mandatory lane:
    # tests/service/test_lane_corridor.py
    corridor = {f for f in live_fields if "corridor" in f}
    assert live_fields - covered - corridor == {"pipeline.camera_deadline_s", "pipeline.camera_reuse_s"}, \
        live_fields - covered - corridor


def test_the_fusion_heads_live_values_apply_at_its_next_frame(mesh):
    """pipeline.camera_deadline_s and pipeline.camera_reuse_s, read by a running fusion head (classical detector,
    so no model loads): the test plays both encoders. A longer deadline shows as a longer camera wait on the next
    frame; a reuse window of 0 makes the next frame whose own camera features are missing LiDAR-only instead of
    fused with its neighbour's."""
    from mmbev.core.sensors import load_rig, rig_to_dict
    from mmbev.transport import messages
    start, url = mesh
    # camera reuse is freshest-wins' (async): lockstep, the default, fuses a frame's own camera features only
    start("-m", "mmbev.cli", "service", "control", MMBEV_PIPELINE__MODE="async")
    start("-m", "mmbev.cli", "service", "fusion_head", MMBEV_DETECTOR__KIND="classical", MMBEV_PIPELINE__MODE="async")
    with Node("lidar_encoder") as node, httpx.Client(base_url=url, timeout=10.0) as client:
        node.publisher(topics.topic("calibration")).put(
            messages.Message("calibration", 1, "ego", meta={"rig": rig_to_dict(load_rig())}))
        lidar = node.publisher(topics.topic("feature/lidar"))
        camera = node.publisher(topics.topic("feature/camera"))
        dets = node.subscriber(topics.topic("detections"), queue="fifo", depth=64)
        _wait_http(client)
        frame = [0]

        def meta(f):
            return {"frame": f, "t": [0.0, 0.0, 0.0], "q": [1.0, 0.0, 0.0, 0.0], "exposure_wall_ns": time.time_ns(),
                    "stage_s": {}}

        def step(neighbour_camera: bool, timeout: float = 20.0) -> dict:
            """Frame f's LiDAR features (one car), after camera features of frame f - 1 when asked; the fusion
            head's record of frame f."""
            frame[0] += 2
            f = frame[0]
            if neighbour_camera:
                camera.put(messages.Message("camera_features", 50_000_000 * (f - 1), "ego",
                                            {"bev": np.zeros((3, 200, 200), np.float16)}, meta(f - 1)))
                time.sleep(0.1)
            car = Box3D("car", np.array([12.0, 3.0, 0.8]), np.array([1.9, 4.6, 1.6]), 0.0, np.zeros(2), score=0.9)
            arrays, strings = messages.boxes_to_arrays([car])
            lidar.put(messages.Message("lidar_features", 50_000_000 * f, "ego", arrays, dict(meta(f), **strings)))
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                d = dets.recv(timeout=0.1)
                if d is not None and d.meta.get("frame") == f:
                    return d.meta
            raise AssertionError(f"no detections for frame {f} within {timeout} s")

        def patch(body):
            r = client.patch("/v1/config", json=body, headers={"Authorization": f"Bearer {TOKEN}", "If-Match": "*"})
            assert r.status_code == 200 and r.json()["restart_required"] == [], r.text

        deadline = time.monotonic() + 60
        while True:  # the fusion head is up once it answers a frame
            try:
                first = step(False, timeout=2.0)
                break
            except AssertionError:
                assert time.monotonic() < deadline, "the fusion head never answered"
        assert first["lidar_only"] and first["stage_s"]["camera_wait"] < 1.5  # the default 0.25 s deadline

        patch({"pipeline": {"camera_deadline_s": 3.0}})
        waits = [step(False)["stage_s"]["camera_wait"] for _ in range(2)]
        assert max(waits) > 2.0, waits  # the next frames wait for the new deadline
        patch({"pipeline": {"camera_deadline_s": 0.25}})
        waits = [step(False)["stage_s"]["camera_wait"] for _ in range(2)]
        assert min(waits) < 1.5, waits

        # health flows downstream: LiDAR features marked invalid upstream make the detections invalid, with the
        # root cause carried on; the next valid frame is valid again
        frame[0] += 2
        f = frame[0]
        car = Box3D("car", np.array([12.0, 3.0, 0.8]), np.array([1.9, 4.6, 1.6]), 0.0, np.zeros(2), score=0.9)
        arrays, strings = messages.boxes_to_arrays([car])
        bad = dict(meta(f), **strings, inputs_valid=False, invalid_inputs=["sync: the LiDAR sweep was marked invalid"])
        lidar.put(messages.Message("lidar_features", 50_000_000 * f, "ego", arrays, bad, valid=False))
        deadline = time.monotonic() + 20
        while (d := dets.recv(timeout=0.1)) is None or d.meta.get("frame") != f:
            assert time.monotonic() < deadline, "no detections for the invalid frame"
        assert d.valid is False and d.meta["inputs_valid"] is False
        assert "sync: the LiDAR sweep was marked invalid" in d.meta["invalid_inputs"], d.meta
        again = step(False)
        assert again["inputs_valid"] is False and any("LiDAR-only" in r for r in again["invalid_inputs"]), again

        fused = step(True)  # the neighbour's features, 50 ms older: within the default 0.1 s reuse window
        assert fused["inputs_valid"] is True and "invalid_inputs" not in fused, fused
        assert not fused["lidar_only"] and fused["camera_age_s"] == pytest.approx(0.05), fused
        patch({"pipeline": {"camera_reuse_s": 0.0}})
        after = [step(True) for _ in range(2)]
        assert any(a["lidar_only"] for a in after), after
