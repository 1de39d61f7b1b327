"""`mmbev replay`: a recording fed back through the whole mesh produces detections on the recorded stamps, scored
against the recorded ground truth (its sample tokens). The recording is tests/replay/data/sensors.mcap: three
LiDAR sweeps (thinned to every 16th point) with their images, ego and truth, cut from an `mmbev up --record` run
of sim:urban seed 11 (tests/replay/regen.py)."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from mmbev.mesh.processes import free_port
from mmbev.transport.mcap_raw import decode_raw, read_messages

RECORDING = Path(__file__).resolve().parents[1] / "replay" / "data" / "sensors.mcap"
pytestmark = pytest.mark.slow


def test_mmbev_replay_runs_a_recording_through_the_mesh(tmp_path):
    sweeps, tokens = [], set()
    for _, ch, rec in read_messages(RECORDING, ["sensor/lidar/LIDAR_TOP", "truth"]):
        h, msg = decode_raw(rec.data)
        (sweeps.append(h["s"]) if ch.topic != "truth" else tokens.add(msg.meta["sample_token"]))
    proc = subprocess.run(
        [sys.executable, "-m", "mmbev.cli", "replay", str(RECORDING), "--fast", "--port", str(free_port()),
         "--results", str(tmp_path / "results.json"), "--frames", str(tmp_path / "frames.jsonl"),
         "--summary", str(tmp_path / "summary.json"), "--log-dir", str(tmp_path / "logs"), "--status-every", "0"],
        capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((tmp_path / "summary.json").read_text())
    frames = [json.loads(line) for line in (tmp_path / "frames.jsonl").read_text().splitlines()]
    assert summary["source_errors"] == {}
    assert summary["frames"] == len(sweeps) == 3  # --fast is sync mode: every recorded sweep, none dropped
    assert sorted(f["sensor_stamp_ns"] for f in frames) == sorted(sweeps)  # the recorded stamps
    assert sum(f["objects"] for f in frames) > 0
    results = json.loads((tmp_path / "results.json").read_text())["results"]
    assert set(results) == tokens and all(results[t] for t in tokens)  # the keyframe, under its recorded token
