"""The mcap:RUN.mcap ingest source (mmbev.stages.ingest.mcap_source): a recording's sensor messages back as the
objects ingest publishes, in stamp order, with the recorded rig and sample tokens; refusals and bad input."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from mmbev import cli
from mmbev.config.schema import load_config
from mmbev.core.sensors import CameraFrame, EgoPose, EgoState, GroundTruth, LidarSweep, load_rig, rig_to_dict
from mmbev.record.mcap_writer import McapRecorder
from mmbev.stages.ingest import Replay
from mmbev.stages.ingest.mcap_source import McapSource
from mmbev.stages.ingest.sources import check_source, open_source
from mmbev.transport import messages

RIG = load_rig()
T0 = 1_700_000_000_000_000_000
MS = 1_000_000


def pose(stamp):
    return EgoPose(stamp, np.array([10.0, 2.0, 0.0]), np.array([1.0, 0.0, 0.0, 0.0]))


def sweep(stamp, key=False, token=None):
    pts = np.random.default_rng(stamp % 997).normal(size=(50, 5)).astype(np.float32)
    meta = {"exposure_wall_ns": 5, "ingest_wall_ns": 6, **({"sample_token": token} if token else {})}
    return messages.encode_lidar_sweep(LidarSweep("LIDAR_TOP", stamp, pts, pose(stamp), key, 0 if key else None),
                                       meta)


def camera(ch, stamp):
    img = np.full((20, 30, 3), 77, np.uint8)
    return messages.encode_camera_frame(CameraFrame(ch, stamp, img, pose(stamp)), "jpeg")


def record(path, items, calibration=True):
    """items: (topic, Encoded) in the order they reached the recorder."""
    cfg = load_config(environ={})
    with McapRecorder(path, cfg.criticality, foxglove=False) as rec:
        if calibration:
            rec.write("calibration", *messages.encode_message(messages.Message("calibration", T0, "ego",
                                                                               meta={"rig": rig_to_dict(RIG)})))
        for name, enc in items:
            rec.write(name, enc.header, enc.payload)
    return path


def drive():
    """Two sweeps, cameras arriving after the sweep they precede (another link), ego, truth; one duplicate."""
    cam = RIG.cameras[0]
    ego = messages.encode_ego_state(EgoState(T0 + 40 * MS, pose(T0 + 40 * MS), np.zeros(3), 1.0, 0.0, 0.0))
    truth = messages.encode_ground_truth(GroundTruth(T0 + 50 * MS, [], 0, "tok-0"))
    return [("sensor/ego", ego), ("sensor/lidar/LIDAR_TOP", sweep(T0 + 50 * MS, True, "tok-0")), ("truth", truth),
            (f"sensor/camera/{cam}", camera(cam, T0 + 45 * MS)),  # older than the sweep, recorded after it
            ("sensor/lidar/LIDAR_TOP", sweep(T0 + 100 * MS)), ("sensor/lidar/LIDAR_TOP", sweep(T0 + 100 * MS)),
            (f"sensor/camera/{cam}", camera(cam, T0 + 90 * MS)), ("plan", messages.encode_message(
                messages.Message("plan", T0 + 60 * MS, "ego", meta={"frame": 0})))]


def test_the_source_yields_the_recorded_sensor_messages_in_stamp_order(tmp_path):
    src = open_source(f"mcap:{record(tmp_path / 'run.mcap', drive())}", 0, 0.0, str(tmp_path))
    assert isinstance(src, McapSource) and src.rig.cameras == RIG.cameras
    got = list(src.messages())
    kinds = [(type(m).__name__, m.stamp_ns - T0) for m, _ in got]
    assert kinds == [("EgoState", 40 * MS), ("CameraFrame", 45 * MS), ("LidarSweep", 50 * MS),
                     ("GroundTruth", 50 * MS), ("CameraFrame", 90 * MS), ("LidarSweep", 100 * MS)]
    assert src.errors == {"sensor/lidar/LIDAR_TOP: duplicate": 1}  # recorded twice, played once
    (_, e0), (s0, e1), (t0, _) = got[0], got[2], got[3]
    assert e0 == {} and e1 == {"sample_token": "tok-0"} and s0.is_key_frame and t0.sample_token == "tok-0"
    assert np.array_equal(s0.points, messages.decode_lidar_sweep(*sweep(T0 + 50 * MS, True)).points)
    cam = got[1][0]
    assert cam.image is None and cam.jpeg[:2] == b"\xff\xd8"  # the JPEG travels as recorded
    assert list(src.messages(decode_images=True))[1][0].image.shape == (20, 30, 3)


def test_replay_timeline_loops_a_recording_with_its_own_stamps(tmp_path):
    src = McapSource(record(tmp_path / "run.mcap", drive()))
    clock = iter(range(0, 10 ** 12, 1000)).__next__
    out = list(Replay(src, loop=2, rate=2.0, clock=clock))
    assert len(out) == 12 and out[0][0].stamp_ns == T0 + 40 * MS
    assert out[6][0].stamp_ns == out[5][0].stamp_ns + 100 * MS  # the second pass: one LiDAR period later
    assert out[5][1] - out[0][1] == 30 * MS  # 60 ms of recording at twice real time


def test_a_malformed_recorded_message_is_counted_logged_once_and_skipped(tmp_path, caplog):
    bad = messages.Encoded(b"\x93garbage", b"")
    path = record(tmp_path / "run.mcap", [("sensor/lidar/LIDAR_TOP", sweep(T0))] + [("sensor/lidar/LIDAR_TOP", bad)] * 3
                  + [("sensor/lidar/LIDAR_TOP", sweep(T0 + 50 * MS))])
    src = McapSource(path)
    with caplog.at_level("WARNING", "mmbev.ingest"):
        got = [m.stamp_ns for m, _ in src.messages()]
    assert got == [T0, T0 + 50 * MS]
    assert src.errors == {"sensor/lidar/LIDAR_TOP: garbage": 3}
    assert Replay(src).status["source_errors"] == src.errors  # on ingest's status record and the run summary
    assert len([r for r in caplog.records if "skipped a recorded" in r.message]) == 1


def test_a_torn_recording_replays_what_it_holds(tmp_path):
    items = [("sensor/lidar/LIDAR_TOP", sweep(T0 + k * 50 * MS)) for k in range(40)]
    cfg = load_config(environ={})
    path = tmp_path / "torn.mcap"
    rec = McapRecorder(path, cfg.criticality, chunk_bytes=4096, foxglove=False)
    rec.write("calibration", *messages.encode_message(messages.Message("calibration", T0, "ego",
                                                                       meta={"rig": rig_to_dict(RIG)})))
    for name, enc in items:
        rec.write(name, enc.header, enc.payload)
    rec.flush()  # never closed: no summary, as a killed writer leaves it; then cut mid-record
    data = path.read_bytes()
    path.write_bytes(data[:int(len(data) * 0.7)])
    got = [m.stamp_ns for m, _ in McapSource(path).messages()]
    assert 10 < len(got) < 40 and got == [T0 + k * 50 * MS for k in range(len(got))]


def test_a_recording_without_lidar_or_calibration_is_refused_in_one_line(tmp_path, capsys):
    cam = RIG.cameras[0]
    no_lidar = record(tmp_path / "cams.mcap", [(f"sensor/camera/{cam}", camera(cam, T0))])
    no_calib = record(tmp_path / "nocal.mcap", [("sensor/lidar/LIDAR_TOP", sweep(T0))], calibration=False)
    with pytest.raises(ValueError, match="no LiDAR messages"):
        check_source(f"mcap:{no_lidar}")
    with pytest.raises(ValueError, match="no readable calibration"):
        check_source(f"mcap:{no_calib}")
    with pytest.raises(ValueError, match="does not exist"):
        check_source(f"mcap:{tmp_path / 'missing.mcap'}")
    assert cli.main(["replay", str(no_lidar), "--port", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mmbev replay: recording") and "no LiDAR" in err[0]


def test_the_source_module_imports_no_zenoh():
    code = ("import sys, mmbev.stages.ingest.mcap_source; "
            "sys.exit(any(m == 'zenoh' or m.startswith('zenoh.') for m in sys.modules))")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
