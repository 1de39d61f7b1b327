import numpy as np
import pytest

from mmbev.config.schema import ProposerConfig
from mmbev.stages.lidar.proposer import classify_by_size, propose

P, RANGE = ProposerConfig(), 54.0


def _box_surface_points(center, size_wlh, yaw, n, rng):
    """Points on the visible sides of a box, like a LiDAR would see them."""
    w, l, h = size_wlh
    local = rng.uniform(-0.5, 0.5, size=(n, 3)) * [l, w, h]
    side = rng.integers(0, 2, size=n)
    local[side == 0, 0] = np.sign(local[side == 0, 0]) * l / 2
    local[side == 1, 1] = np.sign(local[side == 1, 1]) * w / 2
    c, s = np.cos(yaw), np.sin(yaw)
    xy = local[:, :2] @ np.array([[c, s], [-s, c]])
    return np.column_stack([xy + center[:2], local[:, 2] + center[2]])


def test_two_objects_and_ground_give_two_boxes():
    rng = np.random.default_rng(1)
    car = _box_surface_points(np.array([12.0, 3.0, 0.85]), (1.9, 4.5, 1.7), 0.4, 400, rng)
    ped = _box_surface_points(np.array([6.0, -4.0, 0.9]), (0.6, 0.7, 1.8), 0.0, 80, rng)
    ground = np.column_stack([rng.uniform(-40, 40, 5000), rng.uniform(-40, 40, 5000), rng.normal(0, 0.03, 5000)])
    boxes = propose(np.vstack([car, ped, ground]), P, RANGE)
    assert len(boxes) == 2
    by_class = {b.class_name: b for b in boxes}
    assert set(by_class) == {"car", "pedestrian"}
    assert np.linalg.norm(by_class["car"].center[:2] - [12.0, 3.0]) < 0.5
    assert by_class["car"].size_wlh[1] == pytest.approx(4.5, abs=0.6)
    yaw = by_class["car"].yaw
    assert min(abs(yaw - 0.4), abs(abs(yaw - 0.4) - np.pi)) < 0.15


def test_nan_points_are_ignored_and_bad_shape_is_an_error():
    pts = np.full((10, 4), np.nan, dtype=np.float32)
    assert propose(pts, P, RANGE) == []
    with pytest.raises(ValueError, match="points must be"):
        propose(np.zeros((5, 2)), P, RANGE)


def test_wall_is_not_an_object():
    rng = np.random.default_rng(2)
    wall = np.column_stack([rng.uniform(0, 30, 3000), np.full(3000, 8.0), rng.uniform(0.3, 3.0, 3000)])
    assert propose(wall, P, RANGE) == []


def test_size_classifier():
    assert classify_by_size(1.9, 4.6, 1.7)[0] == 0  # car
    assert classify_by_size(0.4, 0.4, 1.0)[0] == 9  # traffic cone
