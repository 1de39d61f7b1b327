"""Temporal-ROI selector (DESIGN section 1, mechanism 1): LiDAR / camera ROIs, ranking, budgets, point mask,
ROI change metrics. Uses the real nuScenes camera calibration of configs/sensors/nuscenes_rig.yaml."""
import numpy as np
import pytest

from mmbev.config.schema import CriticalityConfig, RoiConfig
from mmbev.core.geometry import box_corners, make_transform, transform_points, yaw_to_quat
from mmbev.coordinator.roi import (ObjectCache, camera_roi_change, lidar_roi_change, points_in_lidar_rois,
                       rect_union_area, select_rois, swept_bev_rois)
from mmbev.core.sensors import Box3D, load_rig

RIG = load_rig()
CRIT = CriticalityConfig()
NEAR = RoiConfig().near_plane_m


def box(cls, x, y, vx=0.0, vy=0.0, yaw=0.0, size=(1.9, 4.5, 1.6)):
    return Box3D(cls, np.array([x, y, size[2] / 2]), np.array(size, dtype=float), yaw, np.array([vx, vy]))


def pose(x=0.0, y=0.0, yaw=0.0):
    return make_transform([x, y, 0.0], yaw_to_quat(yaw))


def test_empty_cache_is_a_full_frame_pass():
    rois = select_rois(ObjectCache.empty(), pose(), 50_000_000, [3.0, 0, 0], RIG, CRIT, RoiConfig())
    assert rois.full_frame and not rois.lidar and not rois.cameras
    assert set(rois.image_sizes) == set(RIG.cameras)
    assert "empty" in rois.reason


def test_stale_cache_is_a_full_frame_pass():
    cache = ObjectCache.from_boxes([box("car", 10, 0)], 0)
    rois = select_rois(cache, pose(), int(2e9), [0, 0, 0], RIG, CRIT, RoiConfig(max_extrapolation_s=1.0))
    assert rois.full_frame and "old" in rois.reason


def test_target_before_cache_is_refused():
    cache = ObjectCache.from_boxes([box("car", 10, 0)], 1_000)
    with pytest.raises(ValueError, match="precedes"):
        select_rois(cache, pose(), 0, [0, 0, 0], RIG, CRIT, RoiConfig())


def test_lidar_roi_covers_box_and_its_extrapolation_with_margin():
    # a car moving 10 m/s along +x, extrapolated 0.5 s: b spans x in [17.75, 22.25], b+v dt [22.75, 27.25]
    cache = ObjectCache.from_boxes([box("car", 20, 5, vx=10.0)], 0)
    rois = select_rois(cache, pose(), int(0.5e9), [0, 0, 0], RIG, CRIT, RoiConfig(lidar_margin_m=1.0,
                                                                                   cone_rois=False))
    (cx, cy, length, width, yaw), = rois.lidar_boxes()
    assert (cx, cy, yaw) == pytest.approx((22.5, 5.0, 0.0))
    assert length == pytest.approx(4.5 + 5.0 + 2.0) and width == pytest.approx(1.9 + 2.0)
    inside = np.array([[17.0, 5.0, 0], [28.0, 5.0, 0], [22.5, 6.8, 1.0]])
    outside = np.array([[16.4, 5.0, 0], [28.6, 5.0, 0], [22.5, 7.1, 0]])
    assert points_in_lidar_rois(inside, rois.lidar_boxes()).all()
    assert not points_in_lidar_rois(outside, rois.lidar_boxes()).any()


def test_ego_motion_is_applied_through_the_target_pose():
    # a parked car at global (30, 0); the ego has driven to global x = 10 and turned 90 degrees left
    cache = ObjectCache.from_boxes([box("car", 30, 0)], 0)
    rois = select_rois(cache, pose(10, 0, np.pi / 2), int(0.1e9), [0, 5, 0], RIG, CRIT, RoiConfig())
    cx, cy, _, _, yaw = rois.lidar_boxes()[0]
    assert (cx, cy) == pytest.approx((0.0, -20.0), abs=1e-9)  # now on the ego's right
    assert yaw == pytest.approx(-np.pi / 2)


def test_point_mask_matches_an_oriented_box_test():
    rng = np.random.default_rng(3)
    pts = rng.uniform(-20, 20, size=(4000, 3))
    rois = np.array([[3.0, -2.0, 6.0, 2.0, 0.7], [-10.0, 8.0, 3.0, 3.0, -1.2]])
    mask = points_in_lidar_rois(pts, rois)
    expected = np.zeros(len(pts), dtype=bool)
    for cx, cy, length, width, yaw in rois:
        d = pts[:, :2] - [cx, cy]
        lx = np.cos(yaw) * d[:, 0] + np.sin(yaw) * d[:, 1]
        ly = -np.sin(yaw) * d[:, 0] + np.cos(yaw) * d[:, 1]
        expected |= (np.abs(lx) <= length / 2) & (np.abs(ly) <= width / 2)
    assert mask.any() and np.array_equal(mask, expected)
    assert not points_in_lidar_rois(pts, np.zeros((0, 5))).any()
    with pytest.raises(ValueError):
        points_in_lidar_rois(pts, np.zeros((2, 4)))


def test_camera_roi_per_camera_and_ranking():
    cache = ObjectCache.from_boxes([
        box("car", 40, 25),  # far, optional, front-left
        box("pedestrian", 6, 0.5, vx=-2.0, size=(0.6, 0.7, 1.7)),  # ahead, closing: mandatory
        box("car", -15, 0),  # behind, optional
    ], 0)
    rois = select_rois(cache, pose(), int(0.05e9), [4.0, 0, 0], RIG, CRIT, RoiConfig())
    assert rois.criticality.mandatory.tolist() == [False, True, False]
    assert rois.ranking[0] == 1  # mandatory first
    assert rois.ranking[1:] == (2, 0)  # then by distance (no TTC)
    assert "CAM_FRONT" in rois.cameras and "CAM_BACK" in rois.cameras
    front = {r.object_index for r in rois.cameras["CAM_FRONT"]}
    back = {r.object_index for r in rois.cameras["CAM_BACK"]}
    assert 1 in front and 2 in back and 2 not in front
    for cam, (w, h) in rois.image_sizes.items():
        for r in rois.cameras.get(cam, ()):
            u0, v0, u1, v1 = r.box
            assert 0 <= u0 < u1 <= w and 0 <= v0 < v1 <= h


def test_object_straddling_the_camera_plane_is_clipped_not_mirrored():
    # a long truck alongside the ego: its rear is behind CAM_FRONT, its front well ahead
    cache = ObjectCache.from_boxes([box("truck", 2.0, 3.5, size=(2.5, 12.0, 3.0))], 0)
    rois = select_rois(cache, pose(), int(0.05e9), [0, 0, 0], RIG, CRIT, RoiConfig())
    (front_roi,) = [r for r in rois.cameras["CAM_FRONT"]]
    u0, v0, u1, v1 = front_roi.box
    # the truck is on the left: its ROI must touch the left image edge, not wrap to the right
    assert u0 == 0.0 and u1 < 800


def _visible_projection(corners_ego, cam):
    """Pixel bbox of points sampled densely on the box's 12 edges that lie in front of the camera's near plane,
    clipped to the image; None when not seen. (Edge samples, not just corners: a box crossing the camera plane
    shows parts whose corners are all behind it.)"""
    calib = RIG[cam]
    edges = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)]
    t = np.linspace(0.0, 1.0, 200)[:, None]
    samples = np.vstack([corners_ego[a] + t * (corners_ego[b] - corners_ego[a]) for a, b in edges])
    pc = transform_points(calib.ego_to_sensor, samples)
    front = pc[:, 2] >= NEAR
    if not front.any():
        return None
    uv = pc[front] @ calib.intrinsic.T
    uv = uv[:, :2] / uv[:, 2:3]
    u0, v0 = max(uv[:, 0].min(), 0), max(uv[:, 1].min(), 0)
    u1, v1 = min(uv[:, 0].max(), calib.width), min(uv[:, 1].max(), calib.height)
    if u1 <= u0 or v1 <= v0:
        return None
    return u0, v0, u1, v1


def test_mandatory_objects_are_always_inside_the_rois_even_with_tiny_budgets():
    """Property over random scenes: each mandatory object's extrapolated box lies inside ROI_L and its visible
    projection inside a camera ROI of every camera that sees it, whatever the optional budgets."""
    rng = np.random.default_rng(11)
    tiny = RoiConfig(max_optional_rois=0, max_lidar_area_m2=0.0, camera_area_fraction=0.0,
                     lidar_margin_m=0.5, camera_margin_px=4.0)
    classes = ["car", "truck", "pedestrian", "bicycle", "barrier", "bus"]
    checked = 0
    for _ in range(60):
        n = int(rng.integers(1, 12))
        ego_yaw = rng.uniform(-np.pi, np.pi)
        ego_xy = rng.uniform(-100, 100, size=2)
        ego_speed = rng.uniform(0, 25)
        v_ego = ego_speed * np.array([np.cos(ego_yaw), np.sin(ego_yaw)])
        e2g = pose(*ego_xy, ego_yaw)
        boxes = []
        for _ in range(n):
            local = np.array([rng.uniform(-15, 35), rng.uniform(-12, 12), 0.0])
            g = transform_points(e2g, local[None])[0]
            size = rng.uniform([0.5, 0.5, 1.0], [3.0, 12.0, 4.0])
            vel = rng.uniform(-12, 12, size=2)
            boxes.append(Box3D(str(rng.choice(classes)), np.array([g[0], g[1], size[2] / 2]), size,
                               float(rng.uniform(-np.pi, np.pi)), vel))
        dt = float(rng.uniform(0.02, 0.5))
        cache = ObjectCache.from_boxes(boxes, 0)
        rois = select_rois(cache, e2g, int(dt * 1e9), v_ego, RIG, CRIT, tiny)
        assert not rois.full_frame
        g2e = np.linalg.inv(e2g)
        for i in rois.mandatory_indices:
            b = boxes[i]
            nxt = b.center + np.array([*b.velocity, 0.0]) * dt
            for c in (b.center, nxt):
                corners = box_corners(transform_points(g2e, c[None])[0], b.size_wlh, b.yaw - ego_yaw)
                # shrink a hair: corners lying exactly on the ROI edge are inside up to rounding
                inner = corners[:, :2] + 1e-6 * (corners[:, :2].mean(axis=0) - corners[:, :2])
                assert points_in_lidar_rois(inner, rois.lidar_boxes(mandatory_only=True)).all()
            corners_next = box_corners(transform_points(g2e, nxt[None])[0], b.size_wlh, b.yaw - ego_yaw)
            for cam in RIG.cameras:
                seen = _visible_projection(corners_next, cam)
                if seen is None:
                    continue
                owned = [r.box for r in rois.cameras.get(cam, ()) if r.object_index == i]
                assert owned, f"mandatory object {i} seen by {cam} has no ROI there"
                u0, v0, u1, v1 = owned[0]
                assert u0 - 1e-6 <= seen[0] and v0 - 1e-6 <= seen[1]
                assert seen[2] <= u1 + 1e-6 and seen[3] <= v1 + 1e-6
            checked += 1
        # the tiny budgets left no optional ROI at all
        assert all(r.mandatory for r in rois.lidar)
        assert all(r.mandatory for rs in rois.cameras.values() for r in rs)
    assert checked >= 20  # the random scenes did contain mandatory objects


def test_optional_rois_shrink_then_drop_under_the_budgets():
    boxes = [box("car", 20 + 8 * k, 10, size=(2.0, 4.0, 1.5)) for k in range(6)]  # all optional (not in cone)
    cache = ObjectCache.from_boxes(boxes, 0)
    loose = select_rois(cache, pose(), int(0.1e9), [0, 0, 0], RIG, CRIT, RoiConfig(lidar_margin_m=1.0,
                                                                                   cone_rois=False))
    assert len(loose.lidar) == 6 and not any(r.shrunk for r in loose.lidar)
    full_area = 6.0 * 4.0  # (4 + 2) x (2 + 2) per padded ROI
    # room for two padded ROIs and one tight one (8 m^2)
    tight = select_rois(cache, pose(), int(0.1e9), [0, 0, 0], RIG, CRIT,
                        RoiConfig(lidar_margin_m=1.0, max_lidar_area_m2=2 * full_area + 8.5, cone_rois=False))
    assert [r.shrunk for r in tight.lidar] == [False, False, True]
    assert [r.rank for r in tight.lidar] == [0, 1, 2]  # the most critical kept first
    counted = select_rois(cache, pose(), int(0.1e9), [0, 0, 0], RIG, CRIT, RoiConfig(max_optional_rois=2,
                                                                                     cone_rois=False))
    assert len(counted.lidar) == 2 and len(counted.dropped) == 4
    # a per-camera pixel budget bounds the ROI union of every camera
    frac = 0.002
    px = select_rois(cache, pose(), int(0.1e9), [0, 0, 0], RIG, CRIT, RoiConfig(camera_area_fraction=frac))
    for cam, rs in px.cameras.items():
        w, h = px.image_sizes[cam]
        assert rect_union_area([r.box for r in rs]) <= frac * w * h + 1e-6
    assert sum(len(v) for v in px.cameras.values()) < sum(len(v) for v in loose.cameras.values())


def test_swept_roi_of_a_standing_object_is_the_padded_box():
    rois = swept_bev_rois(np.array([[1.0, 2.0, 0]]), np.array([[1.0, 2.0, 0]]), np.array([[2.0, 4.0, 1.5]]),
                          np.array([0.3]), 0.5)
    assert rois[0] == pytest.approx([1.0, 2.0, 5.0, 3.0, 0.3])


def test_lidar_roi_change_metric():
    a = np.array([[10.0, 0.0, 4.0, 2.0, 0.0]])
    assert lidar_roi_change(a, a) == 0.0
    assert lidar_roi_change(np.zeros((0, 5)), np.zeros((0, 5))) == 0.0
    assert lidar_roi_change(np.zeros((0, 5)), a) == 1.0
    half = np.array([[12.0, 0.0, 4.0, 2.0, 0.0]])  # overlaps by half: IoU 1/3
    assert lidar_roi_change(a, half, cell_m=0.1) == pytest.approx(2 / 3, abs=0.03)
    # the same world box seen after the ego moved 2 m forward: no change once compensated
    prev_to_cur = make_transform([-2.0, 0, 0], [1, 0, 0, 0])
    moved = np.array([[8.0, 0.0, 4.0, 2.0, 0.0]])
    assert lidar_roi_change(a, moved, previous_to_current=prev_to_cur, cell_m=0.1) == pytest.approx(0.0, abs=1e-9)
    assert lidar_roi_change(a, moved, cell_m=0.1) > 0.5


def test_camera_roi_change_metric():
    sizes = {"CAM_FRONT": (1600, 900), "CAM_BACK": (1600, 900)}
    a = {"CAM_FRONT": [[100, 100, 500, 400]]}
    assert camera_roi_change(a, a, sizes) == 0.0
    assert camera_roi_change({}, {}, sizes) == 0.0
    assert camera_roi_change({}, a, sizes) == 1.0
    b = {"CAM_FRONT": [[100, 100, 500, 400]], "CAM_BACK": [[100, 100, 500, 400]]}
    assert camera_roi_change(a, b, sizes) == pytest.approx(0.5, abs=0.02)
    with pytest.raises(ValueError, match="without an image size"):
        camera_roi_change({"CAM_X": [[0, 0, 1, 1]]}, {}, sizes)


def test_rect_union_area_counts_overlaps_once():
    assert rect_union_area([[0, 0, 10, 10], [5, 5, 15, 15]]) == pytest.approx(175.0)
    assert rect_union_area([]) == 0.0


def test_bad_cache_is_refused():
    with pytest.raises(ValueError, match="non-finite"):
        ObjectCache(0, np.array([[np.nan, 0, 0]]), np.ones((1, 3)), np.zeros(1), np.zeros((1, 2)), ("car",))
    with pytest.raises(ValueError, match="shape"):
        ObjectCache(0, np.zeros((2, 3)), np.ones((1, 3)), np.zeros(1), np.zeros((1, 2)), ("car",))
    with pytest.raises(ValueError, match="camera_area_fraction"):
        RoiConfig(camera_area_fraction=2.0)


@pytest.mark.parametrize("speed", [0.0, 8.0, 14.0, 27.0])
def test_braking_cone_rois_cover_the_whole_cone_and_stay_near_it(speed):
    """Every point the criticality module calls geometry-critical lies in a cone ROI; the ROIs reach no further
    than the cone plus the margin."""
    from mmbev.coordinator.criticality import braking_range_m, geometry_critical
    from mmbev.coordinator.roi import braking_cone_rois, points_in_lidar_rois
    rois = braking_cone_rois(speed, CRIT, margin_m=2.0)
    g = np.stack(np.meshgrid(np.linspace(-5, 80, 341), np.linspace(-40, 40, 321)), -1).reshape(-1, 2)
    in_cone = geometry_critical(g, speed, CRIT)
    assert in_cone.any()
    inside = points_in_lidar_rois(g, rois)
    assert inside[in_cone].all()
    d = braking_range_m(speed, CRIT)
    assert g[inside, 0].max() <= d + 2.0 + 0.25 and g[inside, 0].min() >= -2.0 - 0.25
    assert all(r[2] * r[3] > 0 for r in rois)


def test_the_cone_rois_are_mandatory_and_catch_an_object_no_cache_knows():
    from mmbev.coordinator.roi import points_in_lidar_rois
    cache = ObjectCache.from_boxes([box("car", -30, 20)], 0)  # one far optional object behind
    rois = select_rois(cache, pose(), int(0.1e9), [8, 0, 0], RIG, CRIT, RoiConfig(max_lidar_area_m2=0.0))
    cone = [r for r in rois.lidar if r.object_index == -1]
    assert cone and all(r.mandatory for r in cone)
    newcomer = np.array([[7.0, 2.0], [4.0, -3.0]])  # just stepped into the cone, not in the cache
    assert points_in_lidar_rois(newcomer, rois.lidar_boxes(mandatory_only=True)).all()
    off = select_rois(cache, pose(), int(0.1e9), [8, 0, 0], RIG, CRIT, RoiConfig(cone_rois=False))
    assert not any(r.object_index == -1 for r in off.lidar)


def test_decode_windows_cover_every_roi_and_merge_only_where_one_span_costs_no_more_than_two():
    from mmbev.core.geometry import BevGrid
    from mmbev.coordinator.roi import WINDOW_OVERHEAD_CELLS, roi_windows
    grid = BevGrid(cell_m=0.8, range_m=51.2)
    ctx = 8

    def span(w):
        n = grid.size
        return (min(n, w[1] + ctx) - max(0, w[0] - ctx)) * (min(n, w[3] + ctx) - max(0, w[2] - ctx))
    # two cars nose to tail: their contexts overlap, one window is cheaper
    near = np.array([[10.0, 0.0, 4.5, 1.9, 0.0], [16.0, 0.0, 4.5, 1.9, 0.0]])
    (w,) = roi_windows(near, grid, context_cells=ctx)
    # two cars on a diagonal 30 m apart: their bounding window would decode the empty square between them
    far = np.array([[-20.0, -20.0, 4.5, 1.9, 0.0], [5.0, 5.0, 4.5, 1.9, 0.0]])
    ws = roi_windows(far, grid, context_cells=ctx)
    assert len(ws) == 2
    merged = (min(ws[0][0], ws[1][0]), max(ws[0][1], ws[1][1]), min(ws[0][2], ws[1][2]), max(ws[0][3], ws[1][3]))
    assert span(merged) > span(ws[0]) + span(ws[1]) + WINDOW_OVERHEAD_CELLS
    # every ROI's cells lie inside some window, whatever merged
    rng = np.random.default_rng(0)
    rois = np.column_stack([rng.uniform(-45, 45, (30, 2)), rng.uniform(1, 6, 30), rng.uniform(0.5, 3, 30),
                            rng.uniform(-np.pi, np.pi, 30)])
    wins = roi_windows(rois, grid, context_cells=ctx)
    for cx, cy, *_ in rois:
        ix, iy = grid.to_cell(np.array([cx, cy]))
        assert any(x0 <= ix < x1 and y0 <= iy < y1 for x0, x1, y0, y1 in wins)
    assert roi_windows(np.zeros((0, 5)), grid) == []


def test_the_decode_budget_admits_optional_rois_in_rank_order_and_sheds_the_rest_from_every_stage():
    from mmbev.coordinator.coordination import window_span
    from mmbev.coordinator.roi import DecodeBudget, roi_windows
    from mmbev.core.geometry import BevGrid
    grid = BevGrid(cell_m=0.8, range_m=51.2)
    # ten optional cars spread out (no shared windows) and one pedestrian in the braking cone (mandatory)
    boxes = [box("car", -40 + 9 * k, 25 if k % 2 else -25, size=(2.0, 4.0, 1.5)) for k in range(10)]
    boxes.append(box("pedestrian", 6.0, 0.0, size=(0.7, 0.7, 1.8)))
    cache = ObjectCache.from_boxes(boxes, 0)
    params = RoiConfig(cone_rois=True)
    free = select_rois(cache, pose(), int(0.1e9), [8.0, 0, 0], RIG, CRIT, params)
    budget = DecodeBudget(grid, 8, 0.2)  # the cone's spans take 9% of the grid, each car's about 4%
    held = select_rois(cache, pose(), int(0.1e9), [8.0, 0, 0], RIG, CRIT, params, budget)
    assert len(free.lidar) == 10 + 1 + 3 and not free.dropped  # ten cars, the pedestrian, three cone pieces
    kept = [r for r in held.lidar if not r.mandatory]
    assert 0 < len(kept) < 10 and len(held.dropped) == 10 - len(kept)
    assert all(r.mandatory for r in held.lidar if r.object_index == 10 or r.object_index == -1)
    assert {r.object_index for r in held.lidar if r.object_index >= 0} >= {10}  # the mandatory one is never shed
    ranks = sorted(r.rank for r in kept)
    assert ranks == sorted(free_r.rank for free_r in free.lidar if not free_r.mandatory)[:len(kept)]
    # what is decoded fits the budget: the union of the admitted ROIs' window spans
    cover = np.zeros((grid.size, grid.size), bool)
    for w in roi_windows(held.lidar_boxes(), grid, context_cells=8):
        x0, x1, y0, y1 = window_span(w, grid.size, 8)
        cover[x0:x1, y0:y1] = True
    assert cover.mean() <= 0.2 + 0.03  # (window_span rounds its edges to the backbone's stride)
    # a shed object gets no camera crop either
    shed = set(held.dropped)
    assert all(r.object_index not in shed for rs in held.cameras.values() for r in rs)
    assert any(r.object_index in shed for rs in free.cameras.values() for r in rs)
    assert "decode budget" in held.reason


def test_decode_windows_cut_overlapping_regions_into_disjoint_pieces_before_merging():
    """The braking cone at highway speed under the threat corridor: a wedge with narrower rectangles across it. Its
    windows cover every cell of the region, decode no more than its bounding window, and less here."""
    from mmbev.config.schema import load_config
    from mmbev.coordinator.roi import (WINDOW_OVERHEAD_CELLS, _disjoint_cover, braking_cone_rois, roi_windows,
                                       threat_corridor_rois)
    from mmbev.core.geometry import BevGrid
    grid, ctx = BevGrid(cell_m=0.8, range_m=51.2), 4
    cfg = load_config(environ={})
    rois = np.vstack([braking_cone_rois(27.0, cfg.criticality, 1.0),
                      threat_corridor_rois(27.0, cfg.criticality, 1.0, reach_m=51.2, phase=1, revisit=3)])
    n = grid.size

    def cost(ws):
        return sum((min(n, w[1] + ctx) - max(0, w[0] - ctx)) * (min(n, w[3] + ctx) - max(0, w[2] - ctx))
                   + WINDOW_OVERHEAD_CELLS for w in ws)
    wins = roi_windows(rois, grid, context_cells=ctx)
    for cx, cy, length, width, _ in rois:
        for x in np.linspace(cx - length / 2, cx + length / 2, 7):
            for y in np.linspace(cy - width / 2, cy + width / 2, 7):
                ix, iy = grid.to_cell(np.array([x, y]))
                if 0 <= ix < n and 0 <= iy < n:
                    assert any(x0 <= ix < x1 and y0 <= iy < y1 for x0, x1, y0, y1 in wins), (x, y)
    bound = [(min(w[0] for w in wins), max(w[1] for w in wins), min(w[2] for w in wins), max(w[3] for w in wins))]
    assert cost(wins) < cost(bound)
    # the cover itself: disjoint, and the same cells as the rectangles it was cut from
    rects = [(0, 10, 0, 10), (5, 15, 5, 20), (12, 14, 0, 3)]
    cover = _disjoint_cover(rects)
    mask_in, mask_out = np.zeros((20, 20), int), np.zeros((20, 20), int)
    for x0, x1, y0, y1 in rects:
        mask_in[x0:x1, y0:y1] = 1
    for x0, x1, y0, y1 in cover:
        mask_out[x0:x1, y0:y1] += 1
    assert mask_out.max() == 1 and (mask_out == mask_in).all()
