"""The whole mesh as real processes over real Zenoh on loopback: a short synthetic scene through ingest, sync,
both encoders, the fusion head and the coordinator, in both scheduling modes, plus failure injection."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from mmbev.mesh.processes import free_port

from mmbev.mesh.run import UpOptions, run_up

SCENE = "sim:urban"
SEED = 11
DURATION_S = 4.0
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    # One render for the module; the cache key includes the code version, so a stale world is never replayed.
    d = os.environ.get("MMBEV_TEST_CACHE") or str(tmp_path_factory.mktemp("cache"))
    os.environ["MMBEV_SIM__CACHE_DIR"] = d
    yield d
    os.environ.pop("MMBEV_SIM__CACHE_DIR", None)


def _frames(path):
    return [json.loads(line) for line in open(path) if line.strip()]


def _run(tmp_path, tag, **kw):
    results, frames = tmp_path / f"{tag}-results.json", tmp_path / f"{tag}-frames.jsonl"
    hooks = {k: kw.pop(k) for k in ("on_started", "on_run", "until") if k in kw}
    summary = run_up(UpOptions(source=SCENE, seed=SEED, duration_s=DURATION_S, results_path=str(results),
                               frames_path=str(frames), port=free_port(), log_dir=str(tmp_path / f"{tag}-logs"),
                               tracking_results_path=str(tmp_path / f"{tag}-tracks.json"), **kw), **hooks)
    return summary, _frames(frames), json.loads(results.read_text())


@pytest.fixture(scope="module")
def both_modes(cache_dir, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("modes")
    # Real time: the lockstep dense baseline cannot keep up on a small CPU, so its backlog (and latency) must grow,
    # while freshest-wins skips stale bundles and keeps latency bounded. (Faster replay starves the 2-core CI
    # machine so much that the async run has only a handful of frames to fit a trend to.)
    # Every sync frame is judged with the ego at its own stamp (coordinator.step), so the mandatory threshold a box
    # passes does not hang on how far behind the backlogged sync run was: the in-process chain must reproduce its
    # boxes exactly (test_the_in_process_chain_gives_the_processes_boxes_on_the_same_frames).
    sync = _run(tmp, "sync", profile="dense", mode="sync", rate=1.0)
    # freshest-wins at half speed: enough frames on a loaded 2-core machine to fit its (flat) latency trend
    asyn = _run(tmp, "async", profile="scheduler-only", rate=0.5)
    return tmp, sync, asyn


def test_every_service_ran_and_detections_carry_latencies(both_modes):
    _, (s_sum, s_frames, _), (a_sum, a_frames, a_results) = both_modes
    for summary in (s_sum, a_sum):
        assert summary["frames"] > 0
        assert all(v == 0 for v in summary["restarts"].values()), summary["restarts"]
        alive = {k for k, v in summary["alive_at_end"].items() if v}
        assert {"router", "sync", "camera_encoder", "lidar_encoder", "fusion_head", "coordinator"} <= alive
    for f in a_frames + s_frames:
        assert f["e2e_latency_s"] > 0 and f["output_stamp_ns"] > f["exposure_wall_ns"]
        assert {"sync", "lidar_encoder", "fusion"} <= set(f["stage_s"])
    assert sum(1 for f in a_frames if not f["lidar_only"]) > 0, "no frame was fused with camera features"
    assert a_results["results"], "no keyframe results written"


def test_sync_processes_every_bundle_and_async_keeps_latency_bounded(both_modes):
    _, (s_sum, s_frames, s_results), (a_sum, a_frames, _) = both_modes
    sweeps = int(DURATION_S * 20)
    assert abs(s_sum["frames"] - sweeps) <= 1, "sync must process every bundle"
    assert s_sum["keyframes_processed"] == s_sum["keyframes"] > 0
    assert [f["frame"] for f in s_frames] == sorted(f["frame"] for f in s_frames)
    assert a_sum["e2e_p95_s"] < s_sum["e2e_p95_s"]
    # Backlog growth is the trend of latency against sensor time: the lockstep baseline falls further behind with
    # every sweep (slope near 1 - its rate / the input rate); freshest-wins stays flat.
    slope_s, slope_a = _latency_slope(s_frames), _latency_slope(a_frames)
    assert len(a_frames) >= 5
    assert slope_s > 0.3, f"the sync backlog should grow (latency slope {slope_s:.2f} s/s)"
    # with that backlog, part of the sync run comes out only after the scene has ended; async keeps up
    assert s_sum["frames_live"] < s_sum["frames"]
    assert 0 < a_sum["frames_live"] <= a_sum["frames"]
    assert slope_a < 0.5 * slope_s, f"async latency must not grow like sync's ({slope_a:.2f} vs {slope_s:.2f} s/s)"


def _latency_slope(frames) -> float:
    t = np.array([f["exposure_wall_ns"] for f in frames], dtype=float) * 1e-9
    lat = np.array([f["e2e_latency_s"] for f in frames])
    return float(np.polyfit(t - t[0], lat, 1)[0])


def test_live_results_score_against_the_export(both_modes):
    from mmbev.config.schema import load_config
    from mmbev.evaluation.nuscenes import evaluate
    tmp, (s_sum, _, _), _ = both_modes
    metrics = evaluate(s_sum["dataset"], tmp / "sync-results.json", load_config())
    assert metrics["samples"] == s_sum["keyframes"]
    assert metrics["criticality_recall"]["buckets"]["all"]["objects"] > 0
    assert metrics["criticality_recall"]["buckets"]["all"]["recall"] > 0.2


def test_the_runs_tracks_score_in_the_devkits_tracking_eval(both_modes):
    """The sync run's tracking results (mmbev up --tracking-results): the fusion head's track ids recur from one
    keyframe to the next, meta.use_camera says the run fused cameras, and the devkit's tracking eval scores them."""
    from mmbev.evaluation.tracking import evaluate_tracking
    tmp, (s_sum, s_frames, s_results), _ = both_modes
    tracks = json.loads((tmp / "sync-tracks.json").read_text())
    assert s_results["meta"]["use_camera"] is True and tracks["meta"]["use_camera"] is True
    assert s_sum["use_camera"] is True and any(not f["lidar_only"] for f in s_frames)
    assert set(tracks["results"]) == set(s_results["results"])
    ids = [{b["tracking_id"] for b in bs} for bs in tracks["results"].values()]
    assert sum(len(a & b) for a, b in zip(ids, ids[1:])) >= 3, "no track continues from one keyframe to the next"
    report = evaluate_tracking(s_sum["dataset"], tmp / "sync-tracks.json")
    overall = report["tracking"]["overall"]
    assert report["samples"] == s_sum["keyframes"] and 0.0 <= overall["amota"] <= 1.0 and overall["ids"] >= 0


def test_camera_encoder_killed_then_restarted(cache_dir, tmp_path, monkeypatch):
    # A generous camera deadline, so that on a loaded machine a slow (not dead) encoder is not taken for a dead one;
    # a budget this shared machine can hold, so the planner keeps planning the camera (not LiDAR-only) throughout.
    monkeypatch.setenv("MMBEV_PIPELINE__CAMERA_DEADLINE_S", "1.0")
    monkeypatch.setenv("MMBEV_PLANNER__BUDGET_MS", "5000")
    # The restarted encoder reloads its model; under SCHED_IDLE it would only get the CPU the lane and ingest leave
    # and, on a loaded CI machine, come back after the scene has ended. Plain nice keeps the test about the fallback.
    monkeypatch.setenv("MMBEV_LANE__OPTIONAL_POLICY", "nice")  # (the default; kept explicit for this test)
    events = {}

    def chaos(sup, collector):
        def run():
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and sum(not f["lidar_only"] for f in collector.frames) < 5:
                time.sleep(0.05)
            events["killed_at"] = time.time_ns()
            os.kill(sup.pid("camera_encoder"), signal.SIGKILL)
        threading.Thread(target=run, daemon=True).start()

    summary, frames, _ = _run(tmp_path, "chaos", rate=0.15, on_started=chaos)
    assert summary["restarts"]["camera_encoder"] == 1
    before = [f for f in frames if f["output_stamp_ns"] < events["killed_at"]]
    after = [f for f in frames if f["exposure_wall_ns"] > events["killed_at"]]
    assert sum(not f["lidar_only"] for f in before) >= 5
    assert any(f["lidar_only"] for f in after), "detections must continue LiDAR-only while the encoder is down"
    first_lidar_only = next(i for i, f in enumerate(after) if f["lidar_only"])
    assert any(not f["lidar_only"] for f in after[first_lidar_only:]), "fusion must resume after the restart"


def test_mandatory_lane_publishes_while_a_full_frame_is_held_and_the_stall_is_caught(cache_dir, tmp_path):
    """The default config (MM-BEV, mandatory lane on). Once full frames flow, the fusion head is stopped in the
    middle of its work (SIGSTOP: the slowest a stage can be). The mandatory lane must keep publishing while no full
    frame comes out; the stall watch must see the silent stage and restart it; full frames must then resume.
    Counts of outputs between events, no wall-clock thresholds."""
    events = {}

    def hold(sup, collector):
        def run():
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline and len(collector.frames) < 2:
                time.sleep(0.05)
            events["frames_before"] = len(collector.frames)
            events["lane_before"] = len(collector.lane_records)
            os.kill(sup.pid("fusion_head"), signal.SIGSTOP)
            events["stopped"] = True
            while time.monotonic() < deadline and len(collector.lane_records) < events["lane_before"] + 5:
                time.sleep(0.05)
            events["lane_during"] = len(collector.lane_records) - events["lane_before"]
            events["frames_during"] = len(collector.frames) - events["frames_before"]
            # left stopped: the supervisor's stall watch has to find it
        threading.Thread(target=run, daemon=True).start()

    summary, frames, _ = _run(tmp_path, "held", rate=0.15, on_started=hold)
    assert events.get("stopped"), "the mesh produced no full frames to hold"
    assert events["lane_during"] >= 5, "the mandatory lane must not wait for the held full frame"
    assert events["frames_during"] == 0, "a stopped fusion head published full frames"
    stalls = [st for st in summary["stalls"] if st["service"] == "fusion_head"]
    assert stalls and stalls[0]["restarted"] and "no status" in stalls[0]["reason"], summary["stalls"]
    assert summary["restarts"]["fusion_head"] == 1
    assert len(frames) > events["frames_before"], "full frames must resume after the restart"
    lane = [json.loads(line) for line in open(tmp_path / "held-frames.lane.jsonl") if line.strip()]
    assert lane and all(r["mandatory_latency_s"] > 0 for r in lane)
    assert {"lane_ingest", "lane_transport", "lane_queue", "lane_lidar", "lane_decode"} <= set(lane[0]["stage_s"])
    assert summary["lane_frames"] == len(lane) and summary["lane_enabled"]
    # the full frames' latency splits into transport, queueing and compute per stage along the critical path
    assert {"sync.transport", "lidar_encoder.queue", "fusion_head.compute"} <= set(summary["breakdown"])


def test_malformed_messages_are_counted_and_dropped(cache_dir, tmp_path):
    from mmbev.transport import messages
    from mmbev.transport import topics
    from mmbev.transport.runtime import open_session
    injected = {}

    def inject(sup, collector):
        endpoint = sup.env["MMBEV_ZENOH_CONNECT"]

        def run():
            # Inject once the mesh is streaming (a frame has come out): before that a stage may still be loading
            # its model and not yet subscribed, and what it never received it cannot count. On a loaded 2-core
            # machine that takes seconds, and a lost start-up message can hold the lockstep baseline's first
            # frame a few more.
            deadline = time.monotonic() + 90.0
            while not collector.frames and time.monotonic() < deadline:
                time.sleep(0.1)
            with open_session(connect=[endpoint]) as s:
                time.sleep(1.5)  # let gossip link this peer to the services (the router does not relay)
                good = messages.encode_message(messages.Message("lidar_sweep", 1, "LIDAR_TOP",
                                                                {"points": np.zeros((4, 5), np.float32)}))
                nan_pts = np.full((4, 5), np.nan, np.float32)
                bad_version = messages.msgpack.unpackb(good.header)
                bad_version["v"] = 99
                for name in ["sensor/lidar/LIDAR_TOP", "sensor/camera/CAM_FRONT", "sensor/ego", "bundle",
                             "feature/lidar", "feature/camera", "detections", "plan"]:
                    key = topics.key(name)
                    # paced, so that a latest-only consumer reads (and rejects) them instead of skipping them all
                    for _ in range(4):
                        s.put(key, b"\x00garbage", attachment=b"\xc1\xc1not msgpack")
                        time.sleep(0.02)
                        s.put(key, bytes(good.payload), attachment=messages.msgpack.packb(bad_version))
                        time.sleep(0.02)
                        s.put(key, b"123", attachment=good.header)  # wrong array size
                        time.sleep(0.02)
                    injected[name] = 12
                nan_sweep = messages.encode_message(messages.Message("lidar_sweep", 2, "LIDAR_TOP",
                                                                     {"points": nan_pts}, {"channel": "LIDAR_TOP"}))
                for _ in range(3):
                    s.put(topics.key("sensor/lidar/LIDAR_TOP"), bytes(nan_sweep.payload), attachment=nan_sweep.header)
                # while the mesh runs: every latest-value topic answers a get (asked a few times, since a reply
                # can miss a short get window under load), and `mmbev status` sees everyone
                for name in ("config", "calibration", "plan", "detections", "detections/mandatory", "criticality"):
                    for _ in range(3):
                        replies = [r for r in s.get(topics.key(name), timeout=2.0) if r.ok is not None]
                        answered[name] = len(replies)
                        if replies:
                            break
            answered["status"] = subprocess.run(
                [sys.executable, "-m", "mmbev.cli", "status", "--connect", endpoint, "--json"],
                capture_output=True, text=True, timeout=60).stdout
        threads.append(threading.Thread(target=run, daemon=True))
        threads[-1].start()

    answered, threads = {}, []
    # sync mode: sensor inputs are FIFO there, so every injected sweep is decoded (a ring of one may skip it)
    summary, frames, _ = _run(tmp_path, "inject", mode="sync", rate=0.5, on_started=inject)
    for t in threads:
        t.join(timeout=5.0)
    assert injected, "injection did not run"
    for name in ("config", "calibration", "plan", "detections", "detections/mandatory", "criticality"):
        assert answered.get(name, 0) >= 1, f"no latest value for {name}: {answered}"
    alive = set(json.loads(answered["status"])["alive"])
    assert {"ingest", "sync", "camera_encoder", "lidar_encoder", "fusion_head", "coordinator"} <= alive
    assert all(v == 0 for v in summary["restarts"].values()), summary["restarts"]
    assert len(frames) > 0
    logs = {p.stem: p.read_text() for p in (tmp_path / "inject-logs").glob("*.log")}
    for service in ("sync", "lidar_encoder", "camera_encoder", "fusion_head", "coordinator"):
        text = logs[service]
        lines = [ln for ln in text.splitlines() if "dropped a message" in ln]
        assert lines, f"{service} logged no dropped message"
        # logged once per (topic, reason), however many arrived
        keys = [(ln.split(": dropped")[0].split()[-1], ln.split("(")[1].split(")")[0]) for ln in lines]
        assert len(keys) == len(set(keys)), f"{service} logged a reason twice: {lines}"
    assert "non_finite" in logs["sync"]


def test_the_mesh_on_the_onnxruntime_backend_gives_the_torch_backends_detections(both_modes, cache_dir, tmp_path,
                                                                                  monkeypatch):
    """detector.backend onnxruntime in every model stage (issue 15): the three processes that load the fusion
    model reuse the one export in the engine folder (made beforehand by `mmbev onnx`, as a deployment does: a stage
    exporting at start-up on a loaded 2-core machine took ~15 s there, and sync mode's 10 s lockstep wait lost the
    frames behind it), and in sync mode (every bundle, in order) the keyframes' detections match the PyTorch run's
    above."""
    import glob
    import subprocess
    import sys
    _, (s_sum, s_frames, s_results), _ = both_modes
    made = subprocess.run([sys.executable, "-m", "mmbev.cli", "onnx", "--model", "fusion", "--engine-dir",
                           str(tmp_path / "engines"), "--out", str(tmp_path / "onnx-check")], capture_output=True,
                          text=True, timeout=600)
    assert made.returncode == 0, made.stdout[-2000:] + made.stderr[-2000:]
    monkeypatch.setenv("MMBEV_DETECTOR__BACKEND", "onnxruntime")
    monkeypatch.setenv("MMBEV_DETECTOR__ENGINE_DIR", str(tmp_path / "engines"))
    summary, frames, results = _run(tmp_path, "onnx", profile="dense", mode="sync", rate=1.0)
    assert abs(summary["frames"] - s_sum["frames"]) <= 1 and all(v == 0 for v in summary["restarts"].values())
    logs = {p.rsplit("/", 1)[-1]: open(p).read() for p in glob.glob(str(tmp_path / "onnx-logs" / "*.log"))}
    for stage in ("lidar_encoder", "camera_encoder", "fusion_head"):  # (the dense profile runs no lane)
        assert "onnxruntime (CPUExecutionProvider" in logs[f"{stage}.log"], stage
    folders = [p for p in (tmp_path / "engines").iterdir() if not p.name.startswith(".")]
    assert [p.name.split("-")[0] for p in folders] == ["fusion"]  # the one export, reused by the three, no debris
    assert not [p for p in (tmp_path / "engines").iterdir() if p.name.startswith(".")]
    def matched(box, others):  # the same class within 0.2 m, the score within 0.02
        return any(o["detection_name"] == box["detection_name"] and abs(o["detection_score"] - box["detection_score"])
                   <= 0.02 and np.hypot(*np.subtract(o["translation"][:2], box["translation"][:2])) < 0.2
                   for o in others)

    # A keyframe is compared where both runs fed the model the same input: the mesh decides some of it at run
    # time (a frame decoded before the camera features arrived is LiDAR-only; the first frames have fewer sweeps)
    inputs = lambda f: (f["sweeps"], f["lidar_only"], tuple(sorted(f["cameras"] or [])), f["lidar_points_kept"])
    # (and a frame published twice, LiDAR-only at the camera deadline and then fused, is left out: which of the
    # two the results keep is a race)
    fed = lambda fs, t: {inputs(f) for f in fs if f["keyframe"] and f["sample_token"] == t}
    same = {t for t in s_results["results"] if len(fed(frames, t)) == 1 and fed(frames, t) == fed(s_frames, t)}
    assert len(same) >= len(s_results["results"]) // 2, (len(same), len(s_results["results"]))
    compared = 0
    for token, want in s_results["results"].items():
        got = results["results"].get(token)
        assert got is not None, token
        if token not in same:
            continue
        # every confident box of one run is in the other (0.35 against 0.3: a score on the edge may fall either side)
        for a, b in ((want, got), (got, want)):
            sure = [x for x in a if x["detection_score"] > 0.35]
            missing = [x for x in sure if not matched(x, [y for y in b if y["detection_score"] > 0.3])]
            assert not missing, (token, missing[:3])
            compared += len(sure)
    assert compared > 0


def test_the_in_process_chain_gives_the_processes_boxes_on_the_same_frames(both_modes, cache_dir):
    """One pipeline, run two ways: the services' stage steps chained in this process (mesh.chain, every message
    through the wire codec) give, frame for frame, the boxes the real processes published in the sync run."""
    from mmbev.config.schema import load_config
    from mmbev.mesh.chain import InProcessChain, run_chain
    from mmbev.mesh.results import box_to_result
    from mmbev.stages.ingest import Replay, open_source
    _, (s_sum, s_frames, s_results), _ = both_modes
    cfg = load_config(profile="dense", overrides={"pipeline": {"mode": "sync"}}, environ=os.environ)
    assert cfg.detector.mandatory_score_threshold < cfg.detector.score_threshold  # both thresholds in play
    source = open_source(SCENE, SEED, DURATION_S, cfg.sim.cache_dir, sim=cfg.sim)
    replay = Replay(source, DURATION_S, 1, 1.0, cfg.pipeline.image_encoding == "raw")
    chain = InProcessChain(cfg, source.rig)
    fused = {f["frame"] for f in s_frames if not f["lidar_only"]}  # the mesh decoded these with camera features
    compared = 0
    for det in run_chain(chain, replay):
        token = det.meta.get("sample_token")
        if not det.meta.get("keyframe") or not token or det.meta["frame"] not in fused:
            continue
        mine = sorted((box_to_result(token, b) for b in det.boxes), key=lambda r: -r["detection_score"])
        theirs = sorted(s_results["results"][token], key=lambda r: -r["detection_score"])
        assert [r["detection_name"] for r in mine] == [r["detection_name"] for r in theirs], token
        # the same boxes up to float rounding (the services' BLAS runs on one thread, this process's may not): mm in
        # position, hundredths of a m/s in the tracked velocity (a difference of positions over 50 ms)
        for a, b in zip(mine, theirs):
            for key, tol in (("translation", 1e-3), ("size", 1e-3), ("rotation", 1e-4), ("velocity", 1e-2)):
                assert np.allclose(a[key], b[key], atol=tol), (token, key, a[key], b[key])
            assert abs(a["detection_score"] - b["detection_score"]) < 1e-4
        compared += 1
    source.close()
    assert chain.frames == s_sum["frames"] and compared >= 3, (chain.frames, s_sum["frames"], compared)
