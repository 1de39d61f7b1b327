import numpy as np
import pytest

from mmbev.core import geometry as g
from mmbev.core.classes import CLASSES, CATEGORY_OF_CLASS, MEAN_SIZE_WLH, STATIC, MOTORIZED, VULNERABLE, detection_class
from mmbev.core.sensors import CAMERAS, LIDAR, load_rig


def test_class_table_is_consistent():
    assert len(CLASSES) == 10 and len(set(CLASSES)) == 10
    assert VULNERABLE | MOTORIZED | STATIC == set(CLASSES)
    assert not (VULNERABLE & MOTORIZED) and not (STATIC & (VULNERABLE | MOTORIZED))
    for c in CLASSES:
        assert detection_class(CATEGORY_OF_CLASS[c]) == c
        assert len(MEAN_SIZE_WLH[c]) == 3


def test_quaternion_roundtrip_and_yaw():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        r = g.quat_to_rotmat(q)
        assert np.allclose(r @ r.T, np.eye(3), atol=1e-9)
        q2 = g.rotmat_to_quat(r)
        assert np.allclose(g.quat_to_rotmat(q2), r, atol=1e-9)
    for yaw in (-3.0, -1.0, 0.0, 0.5, 3.1):
        assert g.quat_to_yaw(g.yaw_to_quat(yaw)) == pytest.approx(yaw)


def test_transform_inverse():
    t = g.make_transform([1.0, 2.0, 3.0], g.yaw_to_quat(0.7))
    p = np.array([[1.0, 0.0, 0.0], [0.0, 5.0, -1.0]])
    assert np.allclose(g.transform_points(g.invert_transform(t), g.transform_points(t, p)), p)


def test_box_corners_and_points_in_box():
    corners = g.box_corners([10, 5, 1], (2.0, 4.0, 2.0), np.pi / 2)
    # l = 4 along the heading (+y after a 90 degree yaw): front face at y = 5 + 2
    assert np.allclose(corners[:4, 1], 7.0)
    inside = g.points_in_box(np.array([[10, 6.9, 1], [11.1, 5, 1], [10, 5, 2.1]]), [10, 5, 1], (2, 4, 2), np.pi / 2)
    assert inside.tolist() == [True, False, False]


def test_rig_has_real_nuscenes_calibration():
    rig = load_rig()
    assert rig.cameras == CAMERAS and LIDAR in rig.sensors
    front = rig["CAM_FRONT"]
    assert (front.width, front.height) == (1600, 900)
    # camera z (optical axis) points along ego +x for CAM_FRONT, -x for CAM_BACK
    assert front.sensor_to_ego[:3, 2] @ [1, 0, 0] > 0.99
    assert rig["CAM_BACK"].sensor_to_ego[:3, 2] @ [-1, 0, 0] > 0.99
    # a point 10 m ahead of the ego at camera height projects near CAM_FRONT's principal point
    p = g.transform_points(front.ego_to_sensor, [[11.7, 0.0, 1.51]])
    uv, depth = g.project_to_image(p, front.intrinsic)
    assert depth[0] == pytest.approx(10.0, abs=0.05)
    assert abs(uv[0, 0] - 800) < 40 and abs(uv[0, 1] - 490) < 40
