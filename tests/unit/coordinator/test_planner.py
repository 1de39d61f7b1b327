"""Coordinator cores (DESIGN section 1, mechanism 3): latency model, budget planner and its shedding order,
keyframe policies, sync group and slop window, Plan transport."""
import math

import msgpack
import numpy as np
import pytest

from mmbev.config.schema import CriticalityConfig, KeyframeConfig, PlannerConfig, RoiConfig, SyncGroupConfig
from mmbev.coordinator.planner import (BudgetPlanner, KeyframeScheduler, LatencyModel, Plan, StageLatencyModel, slop_window_s,
                           speed_cluster_interval, sync_cameras)
from mmbev.coordinator.roi import (ObjectCache, camera_roi_change, full_frame_rois, lidar_roi_change, points_in_lidar_rois,
                                   select_rois)
from mmbev.core.sensors import Box3D, load_rig

RIG = load_rig()
CRIT = CriticalityConfig()


def box(cls, x, y, vx=0.0, vy=0.0, size=(1.9, 4.5, 1.6)):
    return Box3D(cls, np.array([x, y, size[2] / 2]), np.array(size, dtype=float), 0.0, np.array([vx, vy]))


def scene_rois(ego_speed=12.0):
    """One mandatory car ahead (closing), optional cars left and behind."""
    cache = ObjectCache.from_boxes([box("car", 12, 0, vx=2.0), box("car", 30, 15), box("car", -20, 3)], 0)
    return select_rois(cache, np.eye(4), int(0.05e9), [ego_speed, 0, 0], RIG, CRIT, RoiConfig())


# ----------------------------------------------------------------------------------------- latency model

def test_stage_model_learns_a_linear_cost_and_tracks_a_change():
    m = StageLatencyModel(PlannerConfig(forgetting=0.85))
    assert m.predict(100.0) is None  # nothing measured yet
    for k in range(30):
        work = 100.0 + 50.0 * (k % 5)
        m.observe(work, 5.0 + 0.1 * work)
    assert m.predict(200.0) == pytest.approx(25.0, rel=1e-3)
    assert m.predict(400.0) == pytest.approx(45.0, rel=1e-3)
    # the stage gets twice as slow (e.g. thermal throttling): the model follows within a few dozen samples
    for k in range(40):
        work = 100.0 + 50.0 * (k % 5)
        m.observe(work, 2 * (5.0 + 0.1 * work))
    assert m.predict(200.0) == pytest.approx(50.0, rel=0.05)


def test_stage_model_clips_a_single_stall_and_scales_flat_work_in_proportion():
    m = StageLatencyModel(PlannerConfig())
    for _ in range(20):
        m.observe(100.0, 20.0)
    m.observe(100.0, 500.0)  # one stall
    assert m.predict(100.0) < 30.0
    assert m.predict(50.0) == pytest.approx(m.predict(100.0) / 2)  # one work value seen: proportional
    with pytest.raises(ValueError):
        m.observe(-1.0, 3.0)
    with pytest.raises(ValueError, match="unknown stage"):
        LatencyModel(PlannerConfig()).observe("radar", 1.0, 1.0)


# ---------------------------------------------------------------------------------------------- planner

class SyntheticPipeline:
    """Stage times as a hidden function of the plan's work: what the planner has to learn from measurements."""

    def __init__(self, lidar_ms_per_kpt=0.1, camera_ms_per_mpx=4.0, fusion_ms=5.0, camera_base_ms=1.0):
        self.lidar, self.camera, self.fusion = lidar_ms_per_kpt, camera_ms_per_mpx, fusion_ms
        self.camera_base = camera_base_ms

    def run(self, plan: Plan) -> dict:
        out = {"lidar": 2.0 + self.lidar * plan.work["lidar"], "fusion": self.fusion}
        if not plan.lidar_only:
            out["camera"] = self.camera_base + self.camera * plan.work["camera"]
        return out


def run_frames(planner, rois, pipeline, frames, keyframe=False, speed=12.0, start=0):
    plans = []
    for f in range(start, start + frames):
        plan = planner.plan(f, rois, keyframe=keyframe, ego_speed_mps=speed, points_per_sweep=30000)
        planner.observe(plan, pipeline.run(plan))
        plans.append(plan)
    return plans


def knobs(plan):
    return (plan.sweeps, plan.resolution_scale, all(all(m) for m in plan.camera_roi_mandatory.values()),
            plan.lidar_only)


def test_untrained_planner_runs_the_preferred_configuration():
    planner = BudgetPlanner(PlannerConfig(budget_ms=1.0), SyncGroupConfig())
    plan = planner.plan(0, scene_rois(), keyframe=False, ego_speed_mps=12.0)
    assert plan.sweeps == 10 and plan.resolution_scale == 1.0 and not plan.lidar_only
    assert plan.predicted_ms is None and "no latency model" in plan.reasons["budget"]


def test_context_preferences_sweeps_and_resolution():
    planner = BudgetPlanner(PlannerConfig(sweeps_min=5), SyncGroupConfig())
    assert planner.preferred_sweeps(15.0, 3)[0] == 10  # fast, sparse
    assert planner.preferred_sweeps(1.0, 3)[0] == 5  # slow
    assert planner.preferred_sweeps(15.0, 40)[0] == 5  # dense
    assert planner.preferred_level(1.0, 3)[0] == 1  # slow and sparse: half resolution
    assert planner.preferred_level(15.0, 3)[0] == 0
    assert planner.preferred_level(1.0, 40)[0] == 0


def explored_planner(rois, pipeline):
    """A planner whose latency model has measured a spread of sweep counts and camera loads."""
    planner = BudgetPlanner(PlannerConfig(budget_ms=1000.0), SyncGroupConfig())
    for k in range(12):
        plan = planner.plan(k, rois, keyframe=k % 2 == 0, ego_speed_mps=12.0, points_per_sweep=30000 + 3000 * k)
        planner.observe(plan, pipeline.run(plan))
    return planner


def test_planner_sheds_in_order_then_grows_back():
    """Budget shrinks step by step: sweeps go first (down to the minimum), then resolution, then the optional
    camera ROIs, then the camera altogether; when the budget relaxes everything comes back.
    Hidden costs: LiDAR 2 + 3 ms/sweep (17 ms at 5 sweeps, 32 at 10); camera 14 ms + 35 ms/Mpx of ROI pixels
    (19.4 full, 17.8 half, 17.3 mandatory only); fusion 5 ms."""
    rois = scene_rois()
    pipeline = SyntheticPipeline(lidar_ms_per_kpt=0.1, camera_ms_per_mpx=35.0, camera_base_ms=14.0)
    planner = explored_planner(rois, pipeline)
    seen = []
    for budget in np.arange(40.0, 15.0, -0.25):
        planner.params = PlannerConfig(budget_ms=float(budget))
        plan = run_frames(planner, rois, pipeline, 2, start=100)[-1]
        seen.append(knobs(plan))
        assert plan.lidar_rois and plan.lidar_roi_mandatory[0]  # the mandatory LiDAR ROI stays
        if not plan.lidar_only:
            assert plan.predicted_ms <= budget + 1e-9
            assert any(any(m) for m in plan.camera_roi_mandatory.values())  # mandatory camera ROI stays
            for cam, scales in plan.camera_roi_scales.items():
                for mand, s in zip(plan.camera_roi_mandatory[cam], scales):
                    assert s == (1.0 if mand else plan.resolution_scale)
    assert seen[0] == (10, 1.0, False, False)
    assert seen[-1][3] is True  # ends LiDAR-only
    first_res_cut = next(i for i, s in enumerate(seen) if s[1] < 1.0)
    first_mand_only = next(i for i, s in enumerate(seen) if s[2] and not s[3])
    first_lidar_only = next(i for i, s in enumerate(seen) if s[3])
    full_res_sweeps = [s[0] for s in seen[:first_res_cut]]
    assert full_res_sweeps == sorted(full_res_sweeps, reverse=True)  # sweeps only go down
    assert set(range(5, 11)) <= set(full_res_sweeps)  # one step at a time, down to the minimum
    assert full_res_sweeps[-1] == 5  # sweeps hit the floor before resolution is touched
    assert first_res_cut < first_mand_only < first_lidar_only
    assert "over budget" in plan.reasons["budget"] and "dropped" in plan.reasons["lidar_only"]
    # the budget relaxes: back to the full configuration
    planner.params = PlannerConfig(budget_ms=1000.0)
    plan = run_frames(planner, rois, pipeline, 3, start=500)[-1]
    assert knobs(plan) == (10, 1.0, False, False)
    assert plan.reasons["sweeps"].startswith("context")


def test_growth_needs_headroom():
    rois = scene_rois()
    pipeline = SyntheticPipeline(lidar_ms_per_kpt=0.1, camera_ms_per_mpx=35.0, camera_base_ms=14.0)
    planner = explored_planner(rois, pipeline)
    # frame time max(2 + 3 s, 19.4) + 5: 7 sweeps 28 ms, 8 sweeps 31 ms, 9 sweeps 34 ms
    planner.params = PlannerConfig(budget_ms=30.0, grow_headroom=0.1)
    assert run_frames(planner, rois, pipeline, 2)[-1].sweeps == 7
    planner.params = PlannerConfig(budget_ms=33.0, grow_headroom=0.1)  # 8 sweeps fit, but not 0.9 * 33 = 29.7
    assert run_frames(planner, rois, pipeline, 2)[-1].sweeps == 7
    planner.params = PlannerConfig(budget_ms=35.0, grow_headroom=0.1)  # 31 <= 0.9 * 35 = 31.5: grows
    assert run_frames(planner, rois, pipeline, 2)[-1].sweeps == 8


def test_resolution_cut_is_only_taken_when_minimum_sweeps_do_not_fit():
    rois = scene_rois()
    pipeline = SyntheticPipeline(lidar_ms_per_kpt=0.1, camera_ms_per_mpx=20.0)
    planner = BudgetPlanner(PlannerConfig(budget_ms=1000.0), SyncGroupConfig())
    for k in range(12):
        plan = planner.plan(k, rois, keyframe=k % 2 == 0, ego_speed_mps=12.0, points_per_sweep=30000 + 3000 * k)
        planner.observe(plan, pipeline.run(plan))
    for budget in np.linspace(40.0, 5.0, 36):
        planner.params = PlannerConfig(budget_ms=float(budget))
        plan = run_frames(planner, rois, pipeline, 1, start=200)[-1]
        if plan.resolution_scale < 1.0 and not plan.lidar_only:
            full_res_min_sweeps = planner.latency.frame_ms(
                planner.work(rois, type(planner._previous)(5, 0, True, False), False, 30000, None), False)
            assert full_res_min_sweeps > budget * (1 - planner.params.grow_headroom)
        if plan.predicted_ms is not None and not plan.lidar_only:
            assert plan.predicted_ms <= budget + 1e-9


def test_latency_change_moves_the_plan():
    rois = scene_rois()
    planner = BudgetPlanner(PlannerConfig(budget_ms=30.0), SyncGroupConfig())
    fast = SyntheticPipeline(lidar_ms_per_kpt=0.05, camera_ms_per_mpx=5.0)
    plans = run_frames(planner, rois, fast, 20)
    assert plans[-1].sweeps == 10
    slow = SyntheticPipeline(lidar_ms_per_kpt=0.12, camera_ms_per_mpx=5.0)  # LiDAR stage slows down
    plans = run_frames(planner, rois, slow, 40, start=20)
    assert plans[-1].sweeps < 10 and not plans[-1].lidar_only
    assert plans[-1].predicted_ms <= 30.0


def test_keyframe_plan_is_a_full_pass():
    rois = scene_rois()
    plan = BudgetPlanner(PlannerConfig(), SyncGroupConfig()).plan(3, rois, keyframe=True, ego_speed_mps=12.0)
    assert plan.keyframe and plan.full_frame and plan.rho_out == 1.0
    assert plan.cameras == RIG.cameras
    for cam in RIG.cameras:
        assert plan.camera_rois[cam] == [[0.0, 0.0, 1600.0, 900.0]]
    roi_plan = BudgetPlanner(PlannerConfig(), SyncGroupConfig()).plan(4, rois, keyframe=False, ego_speed_mps=12.0)
    assert not roi_plan.full_frame and roi_plan.rho_out == PlannerConfig().rho_out
    assert set(roi_plan.cameras) == set(rois.roi_cameras) and len(roi_plan.cameras) < len(RIG.cameras)


def test_empty_cache_plan_is_full_frame():
    rois = select_rois(ObjectCache.empty(), np.eye(4), 1, [0, 0, 0], RIG, CRIT, RoiConfig())
    plan = BudgetPlanner(PlannerConfig(), SyncGroupConfig()).plan(0, rois, keyframe=False, ego_speed_mps=0.0)
    assert plan.full_frame and plan.cameras == RIG.cameras and plan.rho_out == 1.0 and not plan.lidar_rois


def test_plan_round_trips_through_msgpack_and_rejects_garbage():
    plan = BudgetPlanner(PlannerConfig(), SyncGroupConfig()).plan(7, scene_rois(), keyframe=False, ego_speed_mps=12.0)
    wire = msgpack.unpackb(msgpack.packb(plan.to_dict()), raw=False)
    back = Plan.from_dict(wire)
    assert back.to_dict() == plan.to_dict()
    bad = dict(wire)
    del bad["sweeps"]
    with pytest.raises(ValueError, match="missing"):
        Plan.from_dict(bad)
    bad = dict(wire, lidar_rois=[[1.0, 2.0]], lidar_roi_mandatory=[True])
    with pytest.raises(ValueError, match="5 values"):
        Plan.from_dict(bad)
    with pytest.raises(ValueError, match="malformed"):
        Plan.from_dict(dict(wire, rho_out=2.0))


# ------------------------------------------------------------------------------------------- sync group

def test_slop_window_bounds_and_monotonicity():
    p = SyncGroupConfig()
    assert slop_window_s(0.0, math.inf, p) == p.slop_max_s
    assert slop_window_s(100.0 / 3.6 * 3, math.inf, p) == p.slop_min_s  # very fast: the floor
    assert slop_window_s(0.0, 0.1, p) == p.slop_min_s  # imminent collision: the floor
    windows = [slop_window_s(v, math.inf, p) for v in np.linspace(0, 30, 31)]
    assert all(b <= a for a, b in zip(windows, windows[1:]))
    assert slop_window_s(10.0, math.inf, p) == pytest.approx(0.05)  # 0.5 m / 10 m/s
    assert slop_window_s(0.0, 1.0, p) == pytest.approx(0.05)  # 5 % of 1 s
    assert all(p.slop_min_s <= slop_window_s(v, t, p) <= p.slop_max_s
               for v in (0, 1, 5, 50) for t in (0.0, 0.5, 3.0, math.inf))
    with pytest.raises(ValueError):
        slop_window_s(-1.0, 1.0, p)
    with pytest.raises(ValueError):
        SyncGroupConfig(slop_min_s=0.2, slop_max_s=0.1)


def test_sync_group_is_roi_cameras_except_on_keyframes():
    rois = scene_rois()
    assert set(sync_cameras(rois, keyframe=False)) == set(rois.cameras) != set(RIG.cameras)
    assert sync_cameras(rois, keyframe=True) == RIG.cameras
    empty = select_rois(ObjectCache.empty(), np.eye(4), 1, [0, 0, 0], RIG, CRIT, RoiConfig())
    assert sync_cameras(empty, keyframe=False) == RIG.cameras


# -------------------------------------------------------------------------------------------- keyframes

def test_interval_policy():
    s = KeyframeScheduler(KeyframeConfig(policy="interval", interval=5))
    flags = [s.decide().keyframe for _ in range(12)]
    assert flags == [True, False, False, False, False, True, False, False, False, False, True, False]
    assert s.decide(cache_empty=True).keyframe


def test_roi_change_policy_triggers_on_delta_and_keeps_the_interval_backstop():
    s = KeyframeScheduler(KeyframeConfig(policy="roi_change", interval=5, roi_change_threshold=0.4))
    assert s.decide().keyframe  # first frame
    assert not s.decide(delta_roi_lidar=0.3, delta_roi_camera=0.2).keyframe
    d = s.decide(delta_roi_camera=0.6)
    assert d.keyframe and "ROI_C" in d.reason
    assert [s.decide().keyframe for _ in range(5)] == [False, False, False, False, True]
    with pytest.raises(ValueError):
        s.decide(delta_roi_lidar=1.5)


def test_speed_cluster_policy_interval_range():
    p = KeyframeConfig(policy="speed_cluster")
    assert speed_cluster_interval(0.0, 0.0, p) == 10
    assert speed_cluster_interval(25.0, 0.0, p) == 1
    assert speed_cluster_interval(0.0, 0.9, p) == 1
    ks = [speed_cluster_interval(v, 0.0, p) for v in np.linspace(0, 25, 26)]
    assert all(b <= a for a, b in zip(ks, ks[1:])) and all(1 <= k <= 10 for k in ks)
    s = KeyframeScheduler(p)
    flags = [s.decide(ego_speed_mps=20.0).keyframe for _ in range(4)]
    assert flags == [True, True, True, True]  # K = 1 at speed_for_k_min
    with pytest.raises(ValueError, match="policy"):
        KeyframeConfig(policy="sometimes")


# --------------------------------------------------------------- a new object is caught (closed loop sim)

def _simulate(policy: KeyframeConfig, world, frames, appear_at):
    """Closed loop: detect = the world objects whose centre lies in the plan's LiDAR ROIs (all on a full pass);
    returns the frame at which the object that appears at `appear_at` is first detected."""
    scheduler = KeyframeScheduler(policy)
    cache = ObjectCache.empty()
    prev_lidar, prev_cams = np.zeros((0, 5)), {}
    dt_ns = int(0.1e9)
    for f in range(frames):
        stamp = f * dt_ns
        present = [b for k, b in enumerate(world(f)) if k == 0 or f >= appear_at]
        rois = select_rois(cache, np.eye(4), stamp, [0, 0, 0], RIG, CRIT, RoiConfig(lidar_margin_m=1.0))
        d_l = lidar_roi_change(prev_lidar, rois.lidar_boxes())
        d_c = camera_roi_change(prev_cams, {c: rois.camera_boxes(c) for c in rois.cameras}, rois.image_sizes)
        decision = scheduler.decide(cache_empty=len(cache) == 0, delta_roi_lidar=d_l, delta_roi_camera=d_c)
        full = decision.keyframe or rois.full_frame
        if full:
            detected = present
        else:
            centers = np.array([b.center for b in present]).reshape(-1, 3)
            detected = [b for b, m in zip(present, points_in_lidar_rois(centers, rois.lidar_boxes())) if m]
        if f >= appear_at and len(detected) == 2:
            return f
        cache = ObjectCache.from_boxes(detected, stamp)
        prev_lidar = rois.lidar_boxes()
        prev_cams = {c: rois.camera_boxes(c) for c in rois.cameras}
    return None


def _world_static(f):
    return [box("car", 15, 0), box("pedestrian", 8, -12, size=(0.6, 0.7, 1.7))]


def test_new_object_is_caught_by_the_next_keyframe():
    for appear_at in (1, 2, 3, 4, 6, 7):
        caught = _simulate(KeyframeConfig(policy="interval", interval=5), _world_static, 20, appear_at)
        assert caught is not None and caught - appear_at < 5
        assert caught % 5 == 0  # on a keyframe: the object was outside every ROI until then


def test_new_object_entering_an_roi_is_caught_and_triggers_a_roi_change_keyframe():
    # a pedestrian steps out right beside the tracked car (inside its padded ROI): detected on the ROI frame,
    # its new ROI changes ROI_L enough to trigger a keyframe next frame, long before the interval backstop
    def world(f):
        return [box("car", 15, 0), box("pedestrian", 15, 1.6, size=(0.6, 0.7, 1.7))]

    policy = KeyframeConfig(policy="roi_change", interval=10, roi_change_threshold=0.2)
    caught = _simulate(policy, world, 20, appear_at=3)
    assert caught == 3
    # and the ROI set change that it causes on the next frame is over the threshold
    cache_one = ObjectCache.from_boxes(world(0)[:1], 0)
    cache_two = ObjectCache.from_boxes(world(0), 0)
    one = select_rois(cache_one, np.eye(4), 1, [0, 0, 0], RIG, CRIT, RoiConfig())
    two = select_rois(cache_two, np.eye(4), 1, [0, 0, 0], RIG, CRIT, RoiConfig())
    assert lidar_roi_change(one.lidar_boxes(), two.lidar_boxes()) > 0.2 or camera_roi_change(
        {c: one.camera_boxes(c) for c in one.cameras}, {c: two.camera_boxes(c) for c in two.cameras},
        one.image_sizes) > 0.2


def test_planner_params_are_validated():
    with pytest.raises(ValueError, match="sweeps_min"):
        PlannerConfig(sweeps_min=12)
    with pytest.raises(ValueError, match="slow_sparse_resolution"):
        PlannerConfig(slow_sparse_resolution=0.3)
    with pytest.raises(ValueError):
        BudgetPlanner(PlannerConfig(), SyncGroupConfig()).plan(0, scene_rois(), keyframe=False, ego_speed_mps=-1.0)


def test_smear_cap_is_one_plus_the_sweeps_a_mover_takes_to_streak_the_limit():
    from mmbev.coordinator.planner import SWEEP_PERIOD_S
    planner = BudgetPlanner(PlannerConfig(max_smear_m=1.0), SyncGroupConfig())
    assert SWEEP_PERIOD_S == 0.05
    assert planner.smear_cap(10.0)[0] == 3  # 0.5 m per sweep: 2 more sweeps fit in 1 m
    assert planner.smear_cap(30.0)[0] == 1
    assert planner.smear_cap(20.0)[0] == 2  # exactly 1 m over two sweeps is within the limit
    assert planner.smear_cap(1.0)[0] is None  # ten sweeps streak 0.45 m: no cap
    assert planner.smear_cap(0.0)[0] is None and planner.smear_cap(None)[0] is None
    assert BudgetPlanner(PlannerConfig(max_smear_m=0.0), SyncGroupConfig()).smear_cap(30.0)[0] is None  # 0: off
    with pytest.raises(ValueError, match="max_smear_m"):
        PlannerConfig(max_smear_m=-1.0)


def test_a_stale_coasted_track_forces_a_keyframe():
    from mmbev.config.schema import KeyframeConfig
    from mmbev.coordinator.planner import KeyframeScheduler
    ks = KeyframeScheduler(KeyframeConfig(interval=10, max_coast_age_s=1.0))
    assert ks.decide().keyframe  # the first frame
    assert not ks.decide(coast_age_s=0.4).keyframe
    assert not ks.decide(coast_age_s=None).keyframe
    d = ks.decide(coast_age_s=1.2)
    assert d.keyframe and "coasted" in d.reason
    off = KeyframeScheduler(KeyframeConfig(interval=10, max_coast_age_s=0.0))
    off.decide()
    assert not off.decide(coast_age_s=5.0).keyframe


def test_far_field_keeps_the_most_sweeps_the_smear_cap_allows():
    """planner.far_range_m: a slow, dense scene plans few sweeps near and sweeps_max beyond far_range_m; a fast mover's
    smear cap bounds the far field too; far_range_m 0 (and a non-adaptive sweep count) plans one count everywhere."""
    rois = full_frame_rois(RIG, "test")
    slow = BudgetPlanner(PlannerConfig(), SyncGroupConfig()).plan(0, rois, keyframe=True, ego_speed_mps=1.0,
                                                                  n_objects=40)
    assert slow.sweeps == PlannerConfig().sweeps_min and slow.far_sweeps == 10 and slow.far_range_m == 20.0
    assert "beyond 20 m" in slow.reasons["far_sweeps"]
    assert Plan.from_dict(slow.to_dict()).far_sweeps == 10
    capped = BudgetPlanner(PlannerConfig(), SyncGroupConfig()).plan(0, rois, keyframe=True, ego_speed_mps=1.0,
                                                                    n_objects=40, mover_speed_mps=20.0)
    assert capped.far_sweeps == 1 + int(6.0 / (20.0 * 0.05)) < 10
    off = BudgetPlanner(PlannerConfig(far_range_m=0.0), SyncGroupConfig()).plan(0, rois, keyframe=True,
                                                                               ego_speed_mps=1.0, n_objects=40)
    assert off.far_sweeps == off.sweeps and "far_sweeps" not in off.reasons
    old = slow.to_dict()
    del old["far_sweeps"], old["far_range_m"]  # a plan recorded before range-split sweeps
    assert Plan.from_dict(old).far_sweeps == slow.sweeps
    bad = dict(slow.to_dict(), far_sweeps=1)
    with pytest.raises(ValueError, match="far_sweeps"):
        Plan.from_dict(bad)
