"""The BEV picture of a recorded instant (mmbev.record.render) and a nuScenes dataset as MCAP (mmbev mcap): the
real keyframe of ../shared/data/nuscenes-mini-1 (skipped when absent) and a synthetic recording."""
import json
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from mmbev.cli import main as mmbev_main
from mmbev.record import render
from mmbev.record.mcap_writer import McapRecorder, decode_foxglove
from mmbev.transport.mcap_raw import read_messages, recording_summary

from conftest import T0, cfg, instant

REAL = Path(__file__).resolve().parents[4] / "shared" / "data" / "nuscenes-mini-1"


def _recording(path, instants=3):
    with McapRecorder(path, cfg().criticality) as rec:
        for k in range(instants):
            for i, (name, enc) in enumerate(instant(stamp=T0 + k * 50_000_000)):
                rec.write(name, enc.header, enc.payload, log_time_ns=T0 + k * 50_000_000 + i)
    return path


def test_render_draws_points_boxes_by_bucket_rois_and_the_cone(tmp_path):
    path = _recording(tmp_path / "run.mcap")
    drawn = render.render(path, tmp_path / "scene.png", at_s=0.05)
    assert drawn["stamp_ns"] == T0 + 50_000_000 and drawn["age_ms"]["/detections"] == 0.0
    assert drawn["buckets"] == {"safety_critical": 1, "geometry_critical": 1, "mandatory": 1}
    assert drawn["mandatory_set"] == 1 and drawn["mandatory_buckets"] == {"geometry_critical": 1}
    assert drawn["truth"] == 3 and drawn["cone"] and drawn["corridor"]
    assert drawn["rois"] > 0 and drawn["mandatory_rois"] > 0
    assert drawn["points"] == 2000  # every point of the sweep within +-50 m
    img = mpimg.imread(tmp_path / "scene.png")
    assert img.shape[:2] == (900, 900)
    # the safety-critical box's fill colour is in the picture
    red = (img[..., 0] > 0.8) & (img[..., 1] < 0.35) & (img[..., 2] < 0.35)
    assert red.sum() > 50


def test_lidar_points_reach_the_ego_frame_through_the_recorded_sensor_frame(tmp_path):
    path = _recording(tmp_path / "run.mcap", instants=1)
    picked = render.pick_instant(path)
    pts = render.cloud_points_ego(picked["cloud"], picked["lidar_tf"])
    from conftest import RIG
    sweep = np.frombuffer(picked["cloud"].data, "<f4").reshape(-1, 4).astype(float)
    want = sweep[:, :3] @ RIG["LIDAR_TOP"].sensor_to_ego[:3, :3].T + RIG["LIDAR_TOP"].translation
    np.testing.assert_allclose(pts[:, :3], want, atol=1e-4)


def test_an_older_update_is_moved_into_the_clouds_ego_frame():
    from mmbev.core.geometry import make_transform, yaw_to_quat
    yaw = 0.7
    before = make_transform([10.0, 5.0, 0.0], yaw_to_quat(yaw))
    after = make_transform([10.0 + 8 * np.cos(yaw), 5.0 + 8 * np.sin(yaw), 0.0], yaw_to_quat(yaw + 0.1))
    move = render.mover([(0, before), (10**9, after)], 10**9)
    moved = move(np.array([[10.0, 0.0]]), 0)  # 10 m ahead a second ago; the ego has driven 8 m and turned
    c, s = np.cos(0.1), np.sin(0.1)
    np.testing.assert_allclose(moved[0], [c * 2.0, -s * 2.0], atol=1e-9)
    np.testing.assert_allclose(render.mover([], 0)(np.ones((1, 2)), 5), np.ones((1, 2)))


def test_render_cli_refuses_a_file_without_point_clouds(tmp_path, capsys):
    with McapRecorder(tmp_path / "empty.mcap", cfg().criticality):
        pass
    assert render.main([str(tmp_path / "empty.mcap"), "--out", str(tmp_path / "x.png")]) == 2


@pytest.mark.realdata
@pytest.mark.skipif(not (REAL / "v1.0-mini").is_dir(), reason="needs ../shared/data/nuscenes-mini-1")
def test_mmbev_mcap_converts_the_real_keyframe(tmp_path, capsys):
    out = tmp_path / "nus.mcap"
    assert mmbev_main(["mcap", "--dataset", str(REAL), "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["conversion_errors"] == {} and summary["scenes"] == ["scene-0061"]
    got = recording_summary(out)
    assert got["/lidar/LIDAR_TOP"] == {"schema": "foxglove.PointCloud", "encoding": "protobuf", "messages": 1}
    assert all(got[f"/camera/{c}"]["schema"] == "foxglove.CompressedImage" for c in
               ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"))
    assert got["sensor/lidar/LIDAR_TOP"]["schema"] == "mmbev.lidar_sweep" and got["truth"]["messages"] == 1
    truth = [decode_foxglove(s, m.data) for s, _, m in read_messages(out, ["/truth"])][0]
    assert len(truth.entities) > 10  # the keyframe's annotated objects
    cam = [decode_foxglove(s, m.data) for s, _, m in read_messages(out, ["/camera/CAM_FRONT"])][0]
    assert cam.data[:2] == b"\xff\xd8" and cam.frame_id == "CAM_FRONT"
    drawn = render.render(out, tmp_path / "nus.png")
    # most annotated objects in range hold LiDAR points: the boxes and the cloud share the ego frame
    assert drawn["truth"] == len(truth.entities) and drawn["points"] > 20000


def test_mmbev_mcap_reports_a_folder_that_is_no_dataset(tmp_path, capsys):
    assert mmbev_main(["mcap", "--dataset", str(tmp_path), "--out", str(tmp_path / "x.mcap")]) == 2
