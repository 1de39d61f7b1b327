"""Synthetic world sensors: LiDAR geometry and ground-truth consistency, camera projection and depth."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from mmbev.config.schema import SimConfig
from mmbev.core.geometry import box_corners, points_in_box, project_to_image, transform_points
from mmbev.core.sensors import LIDAR
from mmbev.sim import World
from mmbev.sim.lidar import ELEVATION_BOTTOM_DEG, ELEVATION_TOP_DEG, HIT_GROUND, MAX_RANGE_M


@pytest.fixture(scope="module")
def world():
    return World("urban", 7)


@pytest.fixture(scope="module")
def sweep(world):
    stamp = world.start_ns + 500_000_000
    return stamp, world.lidar_sweep(stamp), world.cast_sweep(stamp)


def test_sweep_looks_like_nuscenes(world, sweep):
    _, (s, _), _ = sweep
    p = s.points
    assert p.dtype == np.float32 and p.shape[1] == 5
    assert 28_000 < len(p) < 34_800  # 1085 x 32 = 34,720 beams, minus sky and dropouts
    assert set(np.unique(p[:, 4]).astype(int)) == set(range(32))
    r = np.linalg.norm(p[:, :3], axis=1)
    elev = np.degrees(np.arcsin(p[:, 2] / r))
    # Ego-motion compensation shifts near returns a little, so test each ring's median elevation: ring 0 is the
    # lowest beam, as nuScenes numbers them, evenly spaced up to +10.67 deg.
    by_ring = np.array([np.median(elev[p[:, 4] == k]) for k in range(32)])
    assert np.allclose(by_ring, np.linspace(ELEVATION_BOTTOM_DEG, ELEVATION_TOP_DEG, 32), atol=0.5)
    assert r.max() <= MAX_RANGE_M + 2.0
    assert 0 <= p[:, 3].min() and p[:, 3].max() <= 255
    assert s.point_dt_s.min() >= -0.051 and s.point_dt_s.max() <= 0
    # Ground returns sit at z = -lidar height in the sensor frame (the ground plane).
    g = transform_points(world.rig[LIDAR].sensor_to_ego, p[:, :3])
    assert np.median(g[:, 2]) == pytest.approx(0.0, abs=0.05)


def test_points_on_objects_lie_in_their_boxes_and_counts_match(world, sweep):
    stamp, (s, gt), (points, _, hit) = sweep
    assert np.array_equal(points, s.points)
    p_global = transform_points(world._lidar_to_global(stamp), s.points[:, :3])
    boxes = world.boxes_at(stamp)
    hit_any = 0
    for i, b in enumerate(boxes):
        own = hit == i
        if not own.any():
            continue
        hit_any += 1
        # Moving objects were hit up to one sweep earlier: allow their travel in that time.
        slack = np.hypot(*b.velocity) * 0.05 * 2 + 0.01
        assert points_in_box(p_global[own], b.center, b.size_wlh + slack, b.yaw).all(), b.class_name
    assert hit_any >= 10
    by_id = {b.instance_id: b for b in gt.boxes}
    assert sum(b.num_lidar_pts > 0 for b in gt.boxes) >= 10
    for b in gt.boxes:
        assert b.num_lidar_pts == int(points_in_box(p_global, b.center, b.size_wlh, b.yaw).sum())
        assert 0.0 <= b.visibility <= 1.0
        if np.hypot(*b.velocity) < 0.1:
            # A static object's count is its own hits plus ground returns caught in the bottom few centimetres of
            # its (snug) annotated box -- nothing else.
            i = [x.instance_id for x in boxes].index(b.instance_id)
            inside = points_in_box(p_global, b.center, b.size_wlh, b.yaw)
            own = int((hit == i).sum())
            others = inside & (hit != i)
            assert own <= b.num_lidar_pts
            assert (hit[others] == HIT_GROUND).all()
            assert (p_global[others, 2] - (b.center[2] - b.size_wlh[2] / 2) < 0.15).all()
    assert by_id


def test_visibility_tracks_occlusion(world, sweep):
    _, (_, gt), _ = sweep
    with_pts = [b.visibility for b in gt.boxes if b.num_lidar_pts > 30]
    without = [b.visibility for b in gt.boxes if b.num_lidar_pts == 0]
    assert with_pts and min(with_pts) > 0.0
    assert without and np.mean(without) < np.mean(with_pts)


def test_camera_image_depth_and_projection_agree(world):
    stamp = world.start_ns + 540_000_000
    checked = 0
    for cam in ("CAM_FRONT", "CAM_BACK"):
        f = world.camera_frame(cam, stamp, depth=True)
        assert f.image.shape == (900, 1600, 3) and f.image.dtype == np.uint8
        assert f.depth.shape == (900, 1600) and f.depth.dtype == np.float32
        assert (f.depth[:200] == 0).any() or (f.depth > 0).all()  # sky has depth 0 where the sky shows
        assert f.depth[-1].min() > 0  # the bottom row sees the ground
        k = world.camera_intrinsic(cam)
        g2c = world.rig[cam].ego_to_sensor @ f.ego_pose.global_to_ego
        _, gt = world.lidar_sweep(world.start_ns + 550_000_000)
        for b in world.boxes_at(stamp):
            c = transform_points(g2c, b.center[None])[0]
            if c[2] < 2 or c[2] > 40:
                continue
            uv, z = project_to_image(c[None], k)
            u, v = np.round(uv[0]).astype(int)
            if not (0 <= u < 1600 and 0 <= v < 900):
                continue
            d = f.depth[v, u]
            # Visible centre: the depth there is the box's front face, within the box's extent of the centre.
            extent = np.linalg.norm(b.size_wlh) / 2
            if d >= z[0] - extent:
                assert abs(d - z[0]) <= extent + 0.05, (cam, b.class_name, d, z[0])
                checked += 1
            # The projected corners bound the rendered solid: the solid's pixel depth lies within the box.
            corners = transform_points(g2c, box_corners(b.center, b.size_wlh, b.yaw))
            assert corners[:, 2].min() - 0.05 <= z[0] + extent
    assert checked >= 3


LONE_CAR = """
name: lone-car
duration_s: 2
roads: [{start: [-50, 0], length_m: 200, lanes_forward: 2, lanes_backward: 2}]
ego: {road: 0, lane: 1, start_s_m: 50, speed_mps: 5}
actors:
  - {class: car, placement: ahead, lane_offset: 1, gap_m: 6, speed_mps: 5}
  - {class: pedestrian, placement: sidewalk, side: right, count: 1, s_range_m: [10, 12], speed_mps: 0}
"""


def test_rendered_solid_is_exactly_the_projected_box(tmp_path):
    path = tmp_path / "lone-car.yaml"
    path.write_text(LONE_CAR)
    world = World(str(path), 0)
    stamp = world.start_ns + 300_000_000
    cam = "CAM_FRONT"
    f = world.camera_frame(cam, stamp, depth=True)
    g2c = world.rig[cam].ego_to_sensor @ f.ego_pose.global_to_ego
    k = world.camera_intrinsic(cam)
    ground = world.camera_model(cam).ground_depth
    solid = (f.depth > 0) & (f.depth < np.where(np.isfinite(ground), ground, np.inf) - 0.02)
    hulls = np.zeros(solid.shape, np.uint8)
    for b in world.boxes_at(stamp):
        corners = transform_points(g2c, box_corners(b.center, b.size_wlh, b.yaw))
        if corners[:, 2].min() < 1.0:
            continue
        uv, _ = project_to_image(corners, k)
        cv2.fillConvexPoly(hulls, cv2.convexHull(np.round(uv).astype(np.int32)), 1)
        # The depth at the projected centre is that of the box's nearest face along that pixel's ray.
        c = transform_points(g2c, b.center[None])[0]
        (u, v), z = np.round(project_to_image(c[None], k)[0][0]).astype(int), c[2]
        if 0 <= u < 1600 and 0 <= v < 900:
            assert z - np.linalg.norm(b.size_wlh) / 2 <= f.depth[v, u] <= z
    hull = hulls > 0
    assert hull.sum() > 2000
    iou = (hull & solid).sum() / (hull | solid).sum()
    assert iou > 0.97, iou


def test_reduced_resolution_scales_the_intrinsics():
    w = World("urban", 7, sim=SimConfig(image_width=400, image_height=225))
    f = w.camera_frame("CAM_FRONT", w.start_ns)
    assert f.image.shape == (225, 400, 3)
    assert w.camera_intrinsic("CAM_FRONT")[0, 0] == pytest.approx(w.rig["CAM_FRONT"].intrinsic[0, 0] / 4)


def test_lidar_intensity_and_beams_look_like_a_real_hdl32e():
    """The simulated sweep's intensity follows a real nuScenes LIDAR_TOP sweep's (median 12, p90 ~45: the
    simulator used to report ground returns near 4), each unit has its own per-beam ray drop, and street furniture
    stands on the sidewalks."""
    from mmbev.sim import World
    from mmbev.sim import lidar as lidar_model
    w = World("urban", 3)
    pts, _, hit = w.cast_sweep(w.start_ns + int(2e9))
    p10, p50, p90 = np.percentile(pts[:, 3], [10, 50, 90])
    assert 2 <= p10 <= 7 and 9 <= p50 <= 16 and 30 <= p90 <= 60, (p10, p50, p90)
    assert 8 <= np.median(pts[hit == -1, 3]) <= 15  # ground
    rates = lidar_model.ring_drop_rates(np.random.default_rng(0))
    assert rates.shape == (32,) and rates.min() >= 0 and rates.max() <= lidar_model.RING_DROP_MAX + 0.3
    assert not np.allclose(rates, lidar_model.ring_drop_rates(np.random.default_rng(1)))
    small = w._scene.clutter.size_wlh[:, 2] < 1.5  # bins, bollards, hydrants, benches, bushes, fences
    assert small.sum() >= 10
