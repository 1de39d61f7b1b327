"""The reader on one real nuScenes v1.0-mini keyframe, checked against nuscenes-devkit's own projections."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mmbev.core.classes import detection_class
from mmbev.core.geometry import box_corners, project_to_image, transform_points
from mmbev.nuscenes_io.reader import NuScenesReader
from mmbev.core.sensors import CAMERAS, CameraFrame, EgoState, GroundTruth, LidarSweep, load_rig

DATA = Path(__file__).resolve().parents[3] / ".." / "shared" / "data" / "nuscenes-mini-1"
SAMPLE = "ca9a282c9e77460f8360f564131a8af5"

pytestmark = pytest.mark.realdata


@pytest.fixture(scope="module")
def reader():
    if not DATA.is_dir():
        pytest.skip(f"{DATA} not present")
    return NuScenesReader(DATA)


@pytest.fixture(scope="module")
def messages(reader):
    return list(reader.stream())


def test_seven_sensor_messages_with_their_calibration(reader, messages):
    sensors = [m for m in messages if isinstance(m, (LidarSweep, CameraFrame))]
    assert sorted(m.channel for m in sensors) == sorted((*CAMERAS, "LIDAR_TOP"))
    assert all(m.is_key_frame and m.sample_index == 0 for m in sensors)
    stamps = [m.stamp_ns for m in messages]
    assert stamps == sorted(stamps)
    lidar = next(m for m in sensors if isinstance(m, LidarSweep))
    assert lidar.points.shape == (34688, 5) and lidar.points.dtype == np.float32
    assert all(m.image.shape == (900, 1600, 3) for m in sensors if isinstance(m, CameraFrame))
    # The reader's rig equals the calibrated_sensor table, and the project's rig yaml (copied from this keyframe).
    table = {row["token"]: row for row in json.loads((DATA / "v1.0-mini" / "calibrated_sensor.json").read_text())}
    sd = json.loads((DATA / "v1.0-mini" / "sample_data.json").read_text())
    project_rig = load_rig()
    for row in sd:
        name = row["filename"].split("/")[1]
        cs = table[row["calibrated_sensor_token"]]
        got = reader.rig[name]
        np.testing.assert_allclose(got.translation, cs["translation"])
        np.testing.assert_allclose(got.rotation, cs["rotation"])
        np.testing.assert_allclose(got.rotation, project_rig[name].rotation, atol=1e-9)
        if cs["camera_intrinsic"]:
            np.testing.assert_allclose(got.intrinsic, cs["camera_intrinsic"])
            assert (got.width, got.height) == (1600, 900)
    # Each camera carries its own ego pose (they differ: the car moves ~9 m/s between the exposures).
    poses = {m.channel: m.ego_pose.translation for m in sensors}
    assert np.linalg.norm(poses["CAM_FRONT_LEFT"] - poses["LIDAR_TOP"]) > 0.3
    truths = [m for m in messages if isinstance(m, GroundTruth)]
    assert len(truths) == 1 and truths[0].sample_token == SAMPLE
    assert messages[messages.index(truths[0]) - 1] is lidar
    assert len(truths[0].boxes) == 68  # 69 annotations less the pushable_pullable trolley
    ego = [m for m in messages if isinstance(m, EgoState)]
    assert len(ego) == 7 and all(m.speed == pytest.approx(9.2, abs=0.1) for m in ego)


def test_ego_velocity_from_the_cameras_own_poses(reader):
    v = reader.ego_velocity(SAMPLE)
    assert np.linalg.norm(v[:2]) == pytest.approx(9.2, abs=0.1)
    lidar_pose = reader.ego_pose_at(SAMPLE)
    assert lidar_pose.stamp_ns == 1532402927647951 * 1000
    yaw_heading = lidar_pose.ego_to_global[:3, 0]
    assert float(v @ yaw_heading) > 9.0  # forward


def test_velocities_come_from_the_sidecar(reader):
    sidecar = json.loads((DATA / "velocities.json").read_text())
    anns = json.loads((DATA / "v1.0-mini" / "sample_annotation.json").read_text())
    velocity_of_instance = {a["instance_token"]: sidecar.get(a["token"]) for a in anns}
    boxes = reader.ground_truth(SAMPLE).boxes
    for box in boxes:
        expected = velocity_of_instance[box.instance_id]
        if expected is None:
            assert np.all(np.isnan(box.velocity))
        else:
            np.testing.assert_allclose(box.velocity, expected)


def test_cam_front_projection_matches_devkit(messages):
    from nuscenes.nuscenes import NuScenes
    from nuscenes.utils.geometry_utils import BoxVisibility, view_points
    nusc = NuScenes(version="v1.0-mini", dataroot=str(DATA), verbose=False)
    cam_token = nusc.get("sample", SAMPLE)["data"]["CAM_FRONT"]
    _, dev_boxes, k = nusc.get_sample_data(cam_token, box_vis_level=BoxVisibility.ANY)
    dev_uv = {}
    for b in dev_boxes:
        instance = nusc.get("sample_annotation", b.token)["instance_token"]
        dev_uv[instance] = view_points(b.corners(), k, normalize=True)[:2].T

    frame = next(m for m in messages if isinstance(m, CameraFrame) and m.channel == "CAM_FRONT")
    truth = next(m for m in messages if isinstance(m, GroundTruth))
    calib = NuScenesReader(DATA).rig["CAM_FRONT"]
    global_to_cam = calib.ego_to_sensor @ frame.ego_pose.global_to_ego
    ours = {}
    for box in truth.boxes:
        corners = transform_points(global_to_cam, box_corners(box.center, box.size_wlh, box.yaw))
        uv, depth = project_to_image(corners, calib.intrinsic)
        inside = (uv[:, 0] > 0) & (uv[:, 0] < calib.width) & (uv[:, 1] > 0) & (uv[:, 1] < calib.height) & (depth > 1)
        if inside.any() and np.all(depth > 0.1):  # the devkit's BoxVisibility.ANY rule
            ours[box.instance_id] = uv
    # The devkit also returns the trolley (not a detection class); every detection box matches within 0.5 px.
    detection_boxes = {i for i in dev_uv if detection_class(_category(nusc, i)) is not None}
    assert len(ours) >= 10 and set(ours) == detection_boxes
    worst = max(float(np.abs(ours[i] - dev_uv[i]).max()) for i in ours)
    print(f"CAM_FRONT: {len(ours)} boxes, worst corner disagreement {worst:.2e} px")
    assert worst < 0.5, f"worst corner disagreement {worst:.3f} px"


def _category(nusc, instance_token: str) -> str:
    return nusc.get("category", nusc.get("instance", instance_token)["category_token"])["name"]
