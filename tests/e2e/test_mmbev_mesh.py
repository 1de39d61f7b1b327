"""The mmbev profile through the whole mesh over real Zenoh (short scene): the coordinator's plans reach every
stage, ROI frames run between keyframes (the LiDAR encoder on the decode spans only, camera crops of the ROI cameras
only, the decode within its budget), and the mandatory lane publishes the mandatory set beside the full frames at its own rate,
whatever theirs."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

from mmbev.mesh.processes import free_port

from mmbev.mesh.run import UpOptions, run_up

SCENE, SEED, DURATION_S = "sim:urban", 11, 4.0
REPLAY_RATE = 0.25
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def mmbev_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("mmbev")
    env = {"MMBEV_SIM__CACHE_DIR": os.environ.get("MMBEV_TEST_CACHE") or str(tmp / "cache"),
           # a budget this shared CI machine can hold, so the run shows ROI frames rather than LiDAR-only ones
           "MMBEV_PLANNER__BUDGET_MS": "5000"}
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        frames_path = tmp / "frames.jsonl"
        summary = run_up(UpOptions(source=SCENE, seed=SEED, profile="mmbev", duration_s=DURATION_S, rate=REPLAY_RATE,
                                   results_path=str(tmp / "results.json"), frames_path=str(frames_path),
                                   port=free_port(), log_dir=str(tmp / "logs")))
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    lane = [json.loads(line) for line in open(tmp / "frames.lane.jsonl") if line.strip()]
    return summary, [json.loads(line) for line in open(frames_path) if line.strip()], lane


def test_plans_flow_and_roi_frames_happen(mmbev_run):
    summary, frames, _ = mmbev_run
    assert all(v == 0 for v in summary["restarts"].values()), summary["restarts"]
    planned = [f for f in frames if f["plan_id"] is not None]
    assert planned, "no frame ran under a coordinator plan"
    assert any(f["plan_keyframe"] for f in planned), "no keyframe plan"
    roi = [f for f in planned if not f["plan_full_frame"]]
    assert roi, "no ROI frame"
    from mmbev.config.schema import RoiConfig
    for f in roi:
        assert f["lidar_points_kept"] < f["lidar_points"]  # only the points in the decode spans are pillarised
        assert len(f["roi_cameras"]) < 6 or f["camera_roi_count"] > 0
        # the LiDAR encoder ran on the spans the decode reads, and the decode stayed near its budget (the merged
        # windows' bounding boxes cover a little more than the union the selector budgets)
        assert 0 < f["lidar_cell_fraction"] < 1 and 0 < f["decode_fraction"] <= RoiConfig().decode_budget_fraction + 0.15
    for f in planned:
        if f["plan_full_frame"]:
            assert f["lidar_points_kept"] == f["lidar_points"]


def test_the_mandatory_lane_publishes_beside_the_full_frames(mmbev_run):
    summary, frames, lane = mmbev_run
    assert summary["lane_enabled"] and summary["lane_frames"] > 0 and len(frames) > 0
    # the lane is the mandatory set's only publisher: full frames carry no mandatory-first latency of their own
    assert all(f.get("mandatory_latency_s") is None for f in frames)
    assert len(lane) == summary["lane_frames"]
    stamps = [r["sensor_stamp_ns"] for r in lane]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)  # freshest wins, never out of order
    assert all(r["mandatory_latency_s"] > 0 and r["windows"] >= 1 for r in lane)
    from mmbev.config.schema import LaneConfig
    lane_period_ns = 1e9 / LaneConfig().rate_hz  # the mesh runs the default config
    # The lane keeps its own rate whatever the full frames do: over the scene its outputs are at most two lane
    # periods of sensor time apart (almost everywhere), and there are about as many as lane periods.
    assert np.percentile(np.diff(stamps), 90) <= 2 * lane_period_ns
    assert len(lane) >= 0.7 * DURATION_S * LaneConfig().rate_hz
    # Where two consecutive full frames are further apart than two lane periods (wall time at the replay rate),
    # the lane has published between them: it does not wait for them.
    outs = sorted(f["output_stamp_ns"] for f in frames)
    lane_out = np.array([r["output_wall_ns"] for r in lane])
    wall_period_ns = lane_period_ns / REPLAY_RATE
    assert len(outs) >= 2 and outs[-1] - outs[0] >= 4 * wall_period_ns, "too few full frames to compare with"
    # over the span of the full frames the lane kept its own rate (not one output per full frame)
    inside = ((lane_out > outs[0]) & (lane_out < outs[-1])).sum()
    assert inside >= 0.7 * (outs[-1] - outs[0]) / wall_period_ns, (inside, len(outs))
    gaps = [(a, b) for a, b in zip(outs, outs[1:]) if b - a > 2 * wall_period_ns]
    assert sum(bool(((lane_out > a) & (lane_out < b)).any()) for a, b in gaps) >= 0.8 * len(gaps)
    # live scoring: every keyframe instant had the newest mandatory set and full frame to look at
    assert summary["scoring"] == "live" and summary["live_coverage"]["keyframes"] == summary["keyframes"]
