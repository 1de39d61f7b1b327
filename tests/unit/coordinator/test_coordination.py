"""The MM-BEV mechanisms as the services run them (mmbev.coordinator.coordination): the coordinator's cache -> keyframe ->
ROIs -> budget plan cycle fed with measured stage times, the sync-side frame correction, ROI-aware point selection,
the shared camera crop and the mandatory set. No network; the real nuScenes rig calibration."""
import numpy as np
import pytest

from mmbev.config.schema import load_config
from mmbev.coordinator.coordination import (CoordinatorCore, camera_crops, effective_planner_params, lidar_keep_mask,
                                mandatory_mask, plan_for_bundle, pose_tq, predict_pose, select_sweeps)
from mmbev.core.geometry import make_transform
from mmbev.coordinator.planner import Plan
from mmbev.core.sensors import Box3D, load_rig

RIG = load_rig()
NS = 1_000_000_000
PERIOD = NS // 20


def box(cls, x, y, vx=0.0, vy=0.0, yaw=0.0, size=(1.9, 4.5, 1.6), score=0.9):
    return Box3D(cls, np.array([x, y, 0.8]), np.array(size), yaw, score=score, velocity=np.array([vx, vy]))


def cfg(profile="mmbev", **over):
    return load_config(profile=profile, environ={}, overrides=over)


def core_for(profile="mmbev", **over):
    return CoordinatorCore(cfg(profile, **over), RIG)


def step(core, frame, boxes, ego_v=(8.0, 0.0), meta=None):
    """Detections of `frame` (global = ego at the origin, moving +x) in; the plan for frame + 1 out."""
    stamp = frame * PERIOD
    if meta is not None:
        core.observe(meta)
    core.update_cache(boxes, stamp)
    pose = predict_pose(make_transform([0, 0, 0], [1, 0, 0, 0]), [*ego_v, 0], 0.0, 0.0)
    return core.plan(stamp + PERIOD, pose, [*ego_v, 0.0], float(np.hypot(*ego_v)), source_frame=frame)


def ran(s, lidar_ms=150.0, camera_ms=50.0, fusion_ms=140.0, points=330000):
    """The frame meta a frame run under step s's plan comes back with."""
    return {"plan_id": s.meta["plan_id"], "sweeps": s.plan.sweeps, "lidar_points": points,
            "stage_s": {"lidar_encoder": lidar_ms / 1e3, "camera_encoder": camera_ms / 1e3, "fusion": fusion_ms / 1e3}}


def test_empty_cache_is_a_full_frame_keyframe_then_roi_frames_until_the_interval():
    core = core_for()
    first = step(core, 0, [])
    assert first.plan.keyframe and first.plan.full_frame and set(first.plan.cameras) == set(RIG.cameras)
    boxes = [box("car", 15.0, 0.0, 8.0), box("pedestrian", 25.0, 8.0)]
    kinds = [step(core, f, boxes).plan for f in range(1, 11)]
    assert not kinds[0].full_frame, kinds[0].reasons  # a cache -> an ROI frame
    keyframes = [p.keyframe for p in kinds]
    interval = core.cfg.keyframe.interval
    # a keyframe every `interval` plans
    assert sum(keyframes) == 2 and keyframes.index(True) == interval - 1
    roi = kinds[0]
    # the two objects' ROIs; the braking cone is the mandatory lane's (it decodes it at sensor rate)
    assert roi.rho_out == core.cfg.planner.rho_out and len(roi.lidar_rois) == 2
    assert set(roi.cameras) < set(RIG.cameras)  # only the cameras that hold an ROI are in the sync group
    # with the lane off, the full frame covers the cone itself: its three slices after the objects (mandatory)
    off = core_for(lane={"enabled": False})
    step(off, 0, [])
    roi = step(off, 1, boxes).plan
    assert len(roi.lidar_rois) == 2 + 3 and roi.lidar_roi_mandatory[2:] == [True] * 3


def test_roi_off_profiles_plan_full_frames_with_their_fixed_sweeps():
    for profile in ("dense", "scheduler-only", "lidar"):
        core = core_for(profile)
        for f in range(4):
            p = step(core, f, [box("car", 15.0, 0.0)]).plan
            assert p.full_frame and not p.keyframe and p.sweeps == 10 and p.rho_out == 1.0 and not p.lidar_only


def test_a_mandatory_object_is_never_outside_the_rois_even_with_no_optional_budget():
    core = core_for(roi={"max_optional_rois": 0, "max_lidar_area_m2": 0.0, "camera_area_fraction": 0.0,
                         "decode_budget_fraction": 0.01}, lane={"enabled": False})
    step(core, 0, [])
    ahead = box("car", 12.0, 0.5, vx=-2.0)  # in the braking cone, closing: mandatory
    far = box("car", -40.0, 30.0)  # behind, far: optional
    s = step(core, 1, [ahead, far])
    assert not s.plan.full_frame
    assert s.plan.lidar_roi_mandatory == [True] * (1 + 3)  # the object, then the braking cone's slices
    # the extrapolated object (its points at the next frame) is inside the mandatory ROI, and its points are kept
    dt = 1 / 20
    pts = np.array([[12.0 - 2.0 * dt + dx, 0.5 + dy, 0.5, 10, 0] for dx in (-2, 0, 2) for dy in (-0.8, 0, 0.8)],
                   dtype=np.float32)
    keep, _ = lidar_keep_mask(pts, dict(s.meta, rho_out=0.0), np.random.default_rng(0))
    assert keep.all()
    # and its camera ROI survives the zero pixel budget
    assert any(any(m) for m in s.plan.camera_roi_mandatory.values())


def test_new_object_entering_the_braking_cone_is_inside_the_rois_at_once():
    """With the mandatory lane off, the full frame's ROIs hold the braking cone (with it on, the lane decodes the
    cone: tests/unit/stages/test_mandatory_lane.py)."""
    core = core_for(lane={"enabled": False})
    step(core, 0, [])
    known = [box("car", -25.0, 10.0, 8.0)]
    newcomer = np.array([[6.0 + dx, -2.0 + dy, 0.5, 10, 0] for dx in np.linspace(-1, 1, 5)
                         for dy in np.linspace(-0.8, 0.8, 5)], dtype=np.float32)  # in the cone, no cache entry
    for f in range(1, 4):
        s = step(core, f, known)
        assert not s.plan.full_frame
        keep, _ = lidar_keep_mask(newcomer, dict(s.meta, rho_out=0.0), np.random.default_rng(f))
        assert keep.all()
    off = core_for(roi={"cone_rois": False}, lane={"enabled": False})
    step(off, 0, [])
    s = step(off, 1, known)
    keep, _ = lidar_keep_mask(newcomer, dict(s.meta, rho_out=0.0), np.random.default_rng(0))
    assert not keep.any()  # without the cone ROIs only the next keyframe would catch it


def test_new_object_outside_the_rois_is_caught_by_the_next_keyframe():
    core = core_for()
    step(core, 0, [])
    known = [box("car", 15.0, 0.0, 8.0)]
    newcomer = np.array([[-20.0 + dx, -15.0 + dy, 0.5, 10, 0] for dx in np.linspace(-2, 2, 8)
                         for dy in np.linspace(-1, 1, 8)], dtype=np.float32)
    rng = np.random.default_rng(1)
    caught_at = None
    for f in range(1, 12):
        s = step(core, f, known)
        keep, _ = lidar_keep_mask(newcomer, s.meta, rng)
        if keep.all():
            caught_at = f
            break
        assert keep.mean() < 0.6  # on ROI frames only the rho_out share of its points survives
    assert caught_at is not None and caught_at <= core.cfg.keyframe.interval
    assert s.plan.keyframe and set(s.plan.cameras) == set(RIG.cameras)


def test_roi_change_trigger_fires_a_keyframe_when_an_object_appears():
    core = core_for(keyframe={"policy": "roi_change", "interval": 50})
    step(core, 0, [])
    a = [box("car", 15.0, 0.0, 8.0)]
    plans = [step(core, f, a).plan for f in (1, 2, 3)]
    assert not any(p.keyframe for p in plans[1:]), [p.reasons["keyframe"] for p in plans]
    p = step(core, 4, a + [box("truck", -20.0, -15.0), box("car", 30.0, -12.0)]).plan
    assert p.keyframe and "Delta ROI" in p.reasons["keyframe"]


def _settled_roi_plan(budget):
    """The ROI-frame plan after 15 frames of measured times (LiDAR time grows with its points, as measured)."""
    core = core_for(planner={"budget_ms": budget, "slow_speed_mps": 0.5, "fast_speed_mps": 5.0, "sparse_objects": 4,
                             "max_smear_m": 0.0})  # the budget's order alone; the smear cap has its own test
    s = step(core, 0, [])
    boxes = [box("car", 30.0, 0.0), box("car", -30.0, 10.0), box("car", 20.0, -12.0),
             box("pedestrian", 8.0, 2.0, vx=-1.0)]
    for f in range(1, 16):
        w = s.plan.work
        s = step(core, f, boxes, meta=ran(s, lidar_ms=10 + 0.5 * w["lidar"], camera_ms=20 + 100 * w["camera"],
                                          fusion_ms=100))
        if s.plan.keyframe:  # keep going until an ROI frame
            w = s.plan.work
            s = step(core, f, boxes, meta=ran(s, lidar_ms=10 + 0.5 * w["lidar"], camera_ms=20 + 100 * w["camera"],
                                              fusion_ms=100))
    return core, s.plan


def test_coordinator_sheds_sweeps_then_resolution_then_optional_cameras_then_camera_as_budget_shrinks():
    rows = []
    for budget in (5000, 600, 450, 400, 360, 330, 300, 260, 200, 110):
        core, p = _settled_roi_plan(float(budget))
        assert not p.full_frame
        opt = sum(1 for ms in p.camera_roi_mandatory.values() for m in ms if not m)
        mand = sum(1 for ms in p.camera_roi_mandatory.values() for m in ms if m)
        rows.append({"budget": budget, "sweeps": p.sweeps, "scale": p.resolution_scale, "optional": opt,
                     "mandatory": mand, "lidar_only": p.lidar_only})
    smax, smin = core.planner.params.sweeps_max, core.planner.params.sweeps_min
    assert rows[0]["sweeps"] == smax and rows[0]["scale"] == 1.0 and rows[0]["optional"] > 0
    assert not rows[0]["lidar_only"] and rows[-1]["lidar_only"]
    # sweeps go first: the first plan that differs from the unconstrained one differs only in its sweep count,
    # and sweeps reach their floor before resolution, optional crops or the camera pass are touched
    changed = next(i for i, r in enumerate(rows) if r != dict(rows[0], budget=r["budget"]))
    assert rows[changed]["sweeps"] < smax and rows[changed]["scale"] == 1.0 and not rows[changed]["lidar_only"]
    first_floor = next(i for i, r in enumerate(rows) if r["sweeps"] == smin)
    for r in rows[:first_floor]:
        assert r["scale"] == 1.0 and r["optional"] == rows[0]["optional"] and not r["lidar_only"]
    # once LiDAR-only, it stays for every smaller budget; while the camera runs, its mandatory crops stay
    lo = [r["lidar_only"] for r in rows]
    assert lo == sorted(lo)
    assert all(r["mandatory"] == rows[0]["mandatory"] > 0 for r in rows if not r["lidar_only"])


def test_non_adaptive_never_sheds_and_lowres_switch_shapes_the_levels():
    assert effective_planner_params(cfg("roi")).resolution_levels == [1.0]
    assert effective_planner_params(cfg("roi-lowres")).resolution_levels == [0.5]
    assert effective_planner_params(cfg("mmbev")).resolution_levels == [1.0, 0.5]
    for smear, sweeps in ((0.0, 10), (1.0, 3)):  # 8 m/s ego: the motion-smear cap allows 1 + 1 m / 0.4 m sweeps
        core = core_for("roi", planner={"max_smear_m": smear})
        s = step(core, 0, [])
        for f in range(1, 8):
            s = step(core, f, [box("car", 15.0, 0.0)], meta=ran(s, 4000, 4000, 4000))
            assert s.plan.sweeps == sweeps and not s.plan.lidar_only


def test_motion_smear_caps_the_sweeps_from_the_fastest_cached_mover_or_the_ego_speed():
    # a 30 m/s car in the cache: one sweep (a second would streak it 1.5 m > 1 m), even though the budget is
    # loose and sweeps_min is 5; the reason says why
    core = core_for("mmbev", planner={"max_smear_m": 1.0, "budget_ms": 5000})
    step(core, 0, [])
    s = step(core, 1, [box("car", 30.0, -4.0, vx=30.0)], ego_v=(2.0, 0.0))
    assert s.plan.sweeps == 1 and "motion smear" in s.plan.reasons["sweeps"], s.plan.reasons
    # nothing fast cached, the ego at 27 m/s: traffic moves with the road, so the ego's speed counts
    core = core_for("mmbev", planner={"max_smear_m": 1.5, "budget_ms": 5000})
    assert step(core, 0, [], ego_v=(27.0, 0.0)).plan.sweeps == 2
    # a slow scene keeps the context's preference (no cap when 10 sweeps would streak less than the limit)
    core = core_for("mmbev", planner={"max_smear_m": 1.0, "budget_ms": 5000})
    step(core, 0, [])
    s = step(core, 1, [box("car", 20.0, 3.0, vx=1.0)], ego_v=(1.0, 0.0))
    assert s.plan.sweeps == core.planner.params.sweeps_min and "motion smear" not in s.plan.reasons["sweeps"]
    # the dense and scheduler-only baselines have no cache to know movers by: BEVFusion's fixed 10 sweeps
    for profile in ("dense", "scheduler-only"):
        core = core_for(profile, planner={"max_smear_m": 1.0})
        assert effective_planner_params(core.cfg).max_smear_m == 0.0
        assert step(core, 0, [], ego_v=(27.0, 0.0)).plan.sweeps == 10


def test_plan_round_trips_and_bundle_correction_moves_rois_into_the_actual_frame():
    core = core_for()
    step(core, 0, [])
    s = step(core, 1, [box("car", 15.0, 0.0, 8.0)])
    Plan.from_dict(s.meta)  # the published meta is a valid plan
    planned = np.asarray(s.meta["lidar_rois"])
    actual = make_transform([1.0, 0.0, 0.0], [1, 0, 0, 0])  # the ego is 1 m further than predicted
    moved = np.asarray(plan_for_bundle(s.meta, actual)["lidar_rois"])
    np.testing.assert_allclose(moved[:, 0], planned[:, 0] - 1.0, atol=1e-9)
    t, q = pose_tq(actual)
    assert plan_for_bundle(None, actual) is None and t == [1.0, 0.0, 0.0]


def test_camera_crops_share_one_shape_over_the_roi_cameras_and_keep_mandatory_full_res():
    plan = {"cameras": ["CAM_FRONT", "CAM_BACK"], "resolution_scale": 0.5,
            "camera_rois": {"CAM_FRONT": [[400, 300, 800, 600], [900, 400, 1000, 500]], "CAM_BACK": [[0, 0, 200, 100]]},
            "camera_roi_mandatory": {"CAM_FRONT": [False, False], "CAM_BACK": [False]}}
    c = camera_crops(plan, RIG, ["CAM_FRONT", "CAM_BACK"], (144, 256), 8)
    assert c.rig.cameras == ("CAM_FRONT", "CAM_BACK") and c.downsample == 2
    h, w = c.crop_plan.shape_hw
    assert h % 16 == 0 and w % 16 == 0 and w >= (1000 - 400) * 256 / 1600
    assert 0 < c.pixels_fraction < 0.2
    plan["camera_roi_mandatory"]["CAM_BACK"] = [True]
    assert camera_crops(plan, RIG, ["CAM_FRONT", "CAM_BACK"], (144, 256), 8).downsample == 1
    assert camera_crops(plan, RIG, [], (144, 256), 8) is None  # no image arrived: nothing to crop


def test_mandatory_mask_from_rois_and_from_criticality():
    ahead = box("car", 9.0, 0.0)
    behind = box("car", -30.0, 0.0)
    plan = {"lidar_rois": [[-30.0, 0.0, 8.0, 4.0, 0.0]], "lidar_roi_mandatory": [True], "ego_velocity": [5.0, 0.0],
            "ego_speed_mps": 5.0, "target_q": [1, 0, 0, 0]}
    m = mandatory_mask([ahead, behind], plan, cfg().criticality)
    assert m.tolist() == [True, True]  # ahead: in the braking cone now; behind: inside a mandatory ROI
    plan["lidar_roi_mandatory"] = [False]
    assert mandatory_mask([ahead, behind], plan, cfg().criticality).tolist() == [True, False]
    assert mandatory_mask([], None, cfg().criticality).shape == (0,)


def test_select_sweeps_and_full_frame_keeps_everything():
    pts = np.zeros((10, 5), np.float32)
    pts[:, 4] = -0.05 * np.arange(10)
    assert len(select_sweeps(pts, 5)) == 5 and len(select_sweeps(pts, 10)) == 10
    # range-split sweeps: the older sweeps add only their points beyond far_range_m
    far = np.zeros((20, 5), np.float32)
    far[:, 4] = -0.05 * np.repeat(np.arange(10), 2)
    far[::2, 0], far[1::2, 0] = 5.0, 30.0  # each sweep: one point at 5 m, one at 30 m
    kept = select_sweeps(far, 3, 8, 20.0)
    got = sorted((float(x), int(round(-dt / 0.05))) for x, dt in kept[:, [0, 4]])
    assert got == sorted([(5.0, k) for k in range(3)] + [(30.0, k) for k in range(8)])
    assert len(select_sweeps(far, 3, 8, 0.0)) == 6 and len(select_sweeps(far, 3, 3, 20.0)) == 6
    keep, frac = lidar_keep_mask(pts, {"full_frame": True}, np.random.default_rng(0))
    assert keep.all() and frac is None


def test_observe_ignores_unknown_plans_and_learns_known_ones():
    core = core_for()
    s = step(core, 0, [])
    assert not core.observe({"plan_id": 999, "stage_s": {"fusion": 0.1}})
    assert core.observe(ran(s))
    assert core.points_per_sweep == pytest.approx(330000 / s.plan.sweeps)


def test_a_keyframe_plan_carries_the_roi_plan_of_the_same_instant_with_its_own_id():
    core = core_for()
    step(core, 0, [])  # the first keyframe: empty cache, nothing to follow it with
    boxes = [box("car", 15.0, 0.0, 8.0), box("pedestrian", 25.0, 8.0)]
    steps = [step(core, f, boxes) for f in range(1, 11)]
    key = next(s for s in steps if s.plan.keyframe)
    then = key.meta["then"]
    assert Plan.from_dict(then).full_frame is False and then["keyframe"] is False
    assert then["plan_id"] != key.meta["plan_id"] and then["target_stamp_ns"] == key.meta["target_stamp_ns"]
    assert len(then["lidar_rois"]) == len(steps[0].plan.lidar_rois)  # the same objects' ROIs + the cone
    # each id trains the latency model against its own work: a frame run under the follow-up is known
    assert core.observe({**ran(key), "plan_id": then["plan_id"]})
    # ROI plans carry no follow-up, nor does a keyframe forced by an empty cache
    assert all("then" not in s.meta for s in steps if not s.plan.keyframe)
    assert "then" not in step(core_for(), 0, []).meta


def test_sync_runs_a_keyframe_plan_once_then_its_roi_plan_until_a_newer_plan():
    from types import SimpleNamespace
    from mmbev.mesh.counters import FrameCounter
    from mmbev.stages.sync.step import SyncStage
    core = core_for()
    step(core, 0, [])
    boxes = [box("car", 15.0, 0.0, 8.0), box("pedestrian", 25.0, 8.0)]
    key = next(s for s in (step(core, f, boxes) for f in range(1, 11)) if s.plan.keyframe)
    stage = SyncStage(RIG, {}, FrameCounter("sync"))
    stage.offer_plan(key.meta)
    sweep = lambda k: SimpleNamespace(stamp_ns=k * PERIOD)  # noqa: E731  (push only reads the stamp)
    stage.sweeps.push = lambda s: True
    used = [stage.push(sweep(k))["plan_id"] for k in range(3)]
    assert used == [key.meta["plan_id"], key.meta["then"]["plan_id"], key.meta["then"]["plan_id"]]
    newer = step(core, 11, boxes)
    stage.offer_plan(newer.meta)
    assert stage.push(sweep(3))["plan_id"] == newer.meta["plan_id"]
    # a keyframe held back by the pacer still goes first, and a newer plan is not overwritten by its follow-up
    stage.offer_plan(key.meta)
    stage.offer_plan(newer.meta)
    assert stage.push(sweep(4))["plan_id"] == key.meta["plan_id"]
    assert stage.push(sweep(5))["plan_id"] == newer.meta["plan_id"]


def test_rolling_scan_covers_the_grid_in_turn_and_replaces_the_interval_keyframes():
    from mmbev.coordinator.coordination import MODEL_BEV_GRID, plan_windows
    parts = 5
    core = core_for(keyframe={"rolling_parts": parts})
    assert step(core, 0, []).plan.keyframe  # a cold start is still a full pass
    boxes = [box("car", 15.0, 0.0, 8.0), box("pedestrian", 25.0, 8.0)]
    plans = [step(core, f, boxes) for f in range(1, 1 + 3 * parts)]
    assert not any(s.plan.keyframe for s in plans)  # the interval (5) passed three times: no full pass
    assert all(len(s.plan.lidar_rois) == 3 and not s.plan.lidar_roi_mandatory[-1] for s in plans)
    covered = np.zeros((MODEL_BEV_GRID.size,) * 2, dtype=bool)
    stripes = []
    for s in plans[:parts]:
        cx, cy, length, width, yaw = s.plan.lidar_rois[-1]
        stripes.append(cx)
        assert width == pytest.approx(2 * MODEL_BEV_GRID.range_m) and length == pytest.approx(width / parts)
        for x0, x1, y0, y1 in plan_windows(s.meta, MODEL_BEV_GRID, 0):
            covered[x0:x1, y0:y1] = True
    assert covered.all()  # every cell decoded once in `parts` frames
    assert abs(stripes[0]) < abs(stripes[-1])  # the middle stripe (around the ego) first
    assert [s.plan.lidar_rois[-1][0] for s in plans[parts:2 * parts]] == pytest.approx(stripes)  # and again
    # the stripe's points are all kept (no rho_out thinning inside it)
    rng = np.random.default_rng(0)
    cx = stripes[1]
    pts = np.array([[cx, y, 0.5, 10, 0] for y in np.linspace(-45, 45, 50)], dtype=np.float32)
    keep, _ = lidar_keep_mask(pts, plans[1].meta, rng)
    assert keep.all()
    # off (the default), the interval keyframes run as before
    assert cfg().keyframe.rolling_parts == 0


def test_span_point_mask_keeps_exactly_the_points_whose_cell_is_in_a_span():
    from mmbev.coordinator.coordination import MODEL_BEV_GRID, span_point_mask
    g = MODEL_BEV_GRID
    rng = np.random.default_rng(3)
    pts = np.hstack([rng.uniform(-60, 60, (5000, 2)), rng.uniform(-1, 2, (5000, 1))])  # some beyond the grid
    spans = [(0, 10, 0, 128), (40, 62, 50, 80), (60, 70, 70, 90), (120, 128, 126, 128)]
    cells = g.to_cell(pts[:, :2])
    want = np.zeros(len(pts), dtype=bool)
    for x0, x1, y0, y1 in spans:
        want |= (cells[:, 0] >= x0) & (cells[:, 0] < x1) & (cells[:, 1] >= y0) & (cells[:, 1] < y1)
    got = span_point_mask(pts, spans, g)
    assert want.any() and (~want).any() and np.array_equal(got, want)
    assert not span_point_mask(pts, [], g).any()


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_a_frame_is_judged_with_the_ego_at_its_own_stamp_not_the_newest(mode):
    """A backlogged sync frame is seconds older than the newest ego state: its criticality record and its plan use
    the ego at the frame's stamp, so they do not depend on how far behind the frame ran. Freshest-wins plans for the
    frame after the newest ego state, from it."""
    from mmbev.coordinator.step import CoordinatorStage
    from mmbev.core.sensors import EgoPose, EgoState
    from mmbev.mesh.counters import FrameCounter
    from mmbev.transport.messages import Detections
    cfg = load_config(overrides={"pipeline": {"mode": mode}}, environ={})
    stage = CoordinatorStage(cfg, FrameCounter("coordinator"))
    stage.set_rig(cfg, RIG)
    q = np.array([1.0, 0.0, 0.0, 0.0])

    def ego(t_s):  # accelerating along x: speed = 2 + t
        x, v = 2.0 * t_s + 0.5 * t_s ** 2, 2.0 + t_s
        return EgoState(int(t_s * NS), EgoPose(int(t_s * NS), np.array([x, 0.0, 0.0]), q), np.array([v, 0, 0]), v,
                        0.0, 1.0)
    stage.add_egos([ego(k * 0.02) for k in range(151)])  # 0 .. 3 s at 50 Hz
    stage.add_egos([ego(1.0)])  # not after the newest: dropped
    assert stage.ego.stamp_ns == 3 * NS and len(stage.egos) == 151
    det = Detections(int(0.5 * NS) + 5, [box("car", 12.0, 0.0)], "global",
                     {"frame": 7, "t": [1.125, 0.0, 0.0], "q": q.tolist(), "exposure_wall_ns": 1})
    crit, plan = stage.step(det, cfg, 1)
    assert crit.meta["ego_speed_mps"] == pytest.approx(2.5)  # the ego at 0.5 s, not the newest (5 m/s)
    if mode == "sync":
        assert plan.meta["ego_speed_mps"] == pytest.approx(2.5)
        assert plan.meta["target_stamp_ns"] == det.stamp_ns + stage.period_ns
    else:
        assert plan.meta["ego_speed_mps"] == pytest.approx(5.0)
        assert plan.meta["target_stamp_ns"] == 3 * NS + stage.period_ns // 2
