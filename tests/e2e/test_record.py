"""A short mesh run recorded: `mmbev up --record` (the run's own recorder process) and `mmbev record` (a process
joining the running mesh), both read back with the mcap reader: channels, schema names, message counts, decoded
Foxglove messages."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from mcap.reader import make_reader

from mmbev.mesh.processes import free_port

from mmbev.mesh.run import UpOptions, run_up
from mmbev.record.mcap_writer import decode_foxglove
from mmbev.transport.mcap_raw import decode_raw
from mmbev.record import render

SCENE, SEED, DURATION_S = "sim:urban", 11, 4.0
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    d = os.environ.get("MMBEV_TEST_CACHE") or str(tmp_path_factory.mktemp("cache"))
    os.environ["MMBEV_SIM__CACHE_DIR"] = d
    tmp = tmp_path_factory.mktemp("record")
    port = free_port()
    joined = {}

    def on_run(handle):  # a second recorder, as a user would start one beside a running mesh
        joined["proc"] = subprocess.Popen(
            [sys.executable, "-m", "mmbev.cli", "record", "--out", str(tmp / "joined.mcap"), "--connect",
             f"tcp/127.0.0.1:{port}", "--topics", "calibration", "sensor/ego", "detections",
             "plan"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    try:
        summary = run_up(UpOptions(source=SCENE, seed=SEED, duration_s=DURATION_S, port=port, log_dir=str(tmp / "logs"),
                                   record_path=str(tmp / "run.mcap")), on_run=on_run)
    finally:
        os.environ.pop("MMBEV_SIM__CACHE_DIR", None)
        proc = joined.get("proc")
        if proc is not None:
            proc.terminate()  # SIGTERM: it finishes its file and prints what it holds
            out, err = proc.communicate(timeout=60)
            joined.update(rc=proc.returncode, out=out, err=err)
    return tmp, summary, joined


def _read(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        s = reader.get_summary()
        channels = {c.topic: (s.schemas[c.schema_id].name if c.schema_id else "", c.message_encoding)
                    for c in s.channels.values()}
        counts = {s.channels[i].topic: n for i, n in s.statistics.channel_message_counts.items()}
        firsts = {}
        for schema, ch, m in reader.iter_messages():
            firsts.setdefault(ch.topic, (schema, m))
    return channels, counts, firsts


def test_up_record_holds_foxglove_and_raw_channels_of_the_whole_run(recorded):
    tmp, summary, _ = recorded
    assert summary["frames"] > 0 and summary["recording"]["path"] == str(tmp / "run.mcap")
    assert summary["recording"]["exit_code"] == 0 and summary["restarts"]["recorder"] == 0
    channels, counts, firsts = _read(tmp / "run.mcap")
    print(json.dumps({t: [*channels[t], counts.get(t, 0)] for t in sorted(channels)}, indent=1))
    assert channels["/lidar/LIDAR_TOP"] == ("foxglove.PointCloud", "protobuf")
    assert channels["/camera/CAM_FRONT"] == ("foxglove.CompressedImage", "protobuf")
    assert channels["/detections"][0] == channels["/detections/mandatory"][0] == channels["/plan"][0] \
        == "foxglove.SceneUpdate"
    assert channels["/tf"][0] == "foxglove.FrameTransform"
    assert channels["sensor/lidar/LIDAR_TOP"] == ("mmbev.lidar_sweep", "mmbev.lidar_sweep")
    assert channels["bundle"][0] == "mmbev.bundle" and channels["criticality"][0] == "mmbev.criticality"
    sweeps = counts["sensor/lidar/LIDAR_TOP"]
    assert sweeps >= 0.8 * DURATION_S * 20 and counts["/lidar/LIDAR_TOP"] == sweeps
    assert counts["detections"] == summary["frames"] and counts["/detections"] == counts["detections"]
    assert counts["detections/mandatory"] > 0 and counts["plan"] > 0 and counts["bundle"] > 0
    assert counts["/camera/CAM_FRONT"] == counts["sensor/camera/CAM_FRONT"] > 0
    assert summary["recording"]["conversion_errors"] == {} and summary["recording"]["header_errors"] == {}
    schema, m = firsts["/camera/CAM_FRONT"]
    img = decode_foxglove(schema, m.data)
    assert img.format == "jpeg" and img.data[:2] == b"\xff\xd8" and img.frame_id == "CAM_FRONT"
    schema, m = firsts["/detections"]
    update = decode_foxglove(schema, m.data)
    assert update.deletions and all(e.frame_id == "ego" and e.cubes for e in update.entities)
    h, msg = decode_raw(firsts["bundle"][1].data)  # the bundle's frame record, without its arrays
    assert "frame" in msg.meta and not msg.arrays
    # the newest cloud: by then a plan (its cone) is out even when a loaded machine's first frame takes 2-3 s of the
    # 4 s scene (the default mid-run instant then precedes every plan's sensor stamp)
    drawn = render.render(tmp / "run.mcap", tmp / "scene.png", at_s=DURATION_S)
    assert drawn["points"] > 1000 and drawn["cone"] and drawn["corridor"]


def test_mmbev_record_joins_a_running_mesh(recorded):
    tmp, summary, joined = recorded
    assert joined["rc"] == 0, joined["err"][-2000:]
    said = json.loads(joined["out"])
    channels, counts, _ = _read(tmp / "joined.mcap")
    assert counts == said["messages"]
    assert set(channels) == {"calibration", "sensor/ego", "detections", "plan", "/tf", "/detections", "/plan"}
    assert counts["calibration"] >= 1  # fetched as the latest value on joining
    assert counts["detections"] > 0 and counts["/tf"] > counts["sensor/ego"]  # the rig's frames too
