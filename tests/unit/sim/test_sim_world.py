"""Synthetic world: scenario files, determinism, motion validity, schedule rates, keyframes, ground truth."""
from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import Polygon

from mmbev.core import tokens
from mmbev.core.classes import CLASSES
from mmbev.config.schema import SimConfig
from mmbev.core.geometry import box_corners
from mmbev.core.sensors import CAMERAS, LIDAR, CameraFrame, EgoState, GroundTruth, LidarSweep
from mmbev.sim import World, list_scenarios, load_scenario
from mmbev.sim.scenario import ScenarioError

SMALL = SimConfig(image_width=160, image_height=90)


@pytest.fixture(scope="module")
def urban():
    return World("urban", 7, sim=SMALL)


def _footprint(b, margin=0.0):
    c = box_corners(b.center, b.size_wlh + 2 * margin, b.yaw)[[0, 1, 5, 4], :2]
    return Polygon(c)


def test_the_scenarios_ship_and_validate():
    names = list_scenarios()
    assert {"urban", "highway", "intersection", "parking", "closerange", "crossing"} <= set(names)
    for name in names:
        assert load_scenario(name).name == name


def test_bad_scenarios_are_refused_with_the_field(tmp_path):
    with pytest.raises(ScenarioError, match="unknown scenario"):
        load_scenario("no-such-scenario")
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: bad\nroads: [{start: [0, 0], length_m: 100}]\nactors: [{class: spaceship, placement: lane}]\n")
    with pytest.raises(ScenarioError, match="spaceship"):
        load_scenario(bad)
    bad.write_text("name: bad\nroads: [{start: [0, 0], length_m: 100, lanes: 3}]\n")
    with pytest.raises(ScenarioError, match="lanes"):
        load_scenario(bad)


def test_all_ten_classes_appear_across_scenarios_with_plausible_sizes():
    seen = set()
    for name in list_scenarios():
        world = World(name, 3, sim=SMALL)
        for b in world.boxes_at(world.start_ns):
            seen.add(b.class_name)
            assert 0.2 < b.size_wlh[2] < 4.5 and 0.2 < b.size_wlh[1] < 14.5
            assert b.center[2] == pytest.approx(b.size_wlh[2] / 2)  # on the ground
    assert seen == set(CLASSES)


@pytest.mark.parametrize("name", ["urban", "highway", "intersection", "parking", "closerange", "crossing"])
@pytest.mark.parametrize("seed", [0, 11])
def test_any_seed_starts_without_overlaps(name, seed):
    world = World(name, seed, sim=SMALL)
    boxes = world.boxes_at(world.start_ns)
    polys = [_footprint(b) for b in boxes]
    for i in range(len(polys)):
        for j in range(i + 1, len(polys)):
            assert not polys[i].intersects(polys[j]), (boxes[i].class_name, boxes[j].class_name)
    ego = world.ego_state(world.start_ns)
    assert ego.pose.translation[2] == 0.0


def test_closerange_keeps_a_queue_ahead_and_people_beside_the_path():
    """The close-range scene is what the geometry-critical bucket is made of: a vehicle a few metres ahead in the
    ego's lane and pedestrians within a few metres of its path, on most seeds, through the scene."""
    from mmbev.core.geometry import quat_to_rotmat
    hits = 0
    for seed in range(4):
        world = World("closerange", seed, sim=SMALL)
        for t_s in (1.0, 8.0):
            t = world.start_ns + int(t_s * 1e9)
            ego = world.ego_state(t)
            boxes = world.boxes_at(t)
            xy = ((np.array([b.center for b in boxes]) - ego.pose.translation) @ quat_to_rotmat(ego.pose.rotation))
            names = np.array([b.class_name for b in boxes])
            ahead = (names == "car") & (xy[:, 0] > 2) & (xy[:, 0] < 16) & (np.abs(xy[:, 1]) < 1.8)
            people = (names == "pedestrian") & (np.hypot(xy[:, 0], xy[:, 1]) < 10)
            hits += bool(ahead.any() and people.any())
    assert hits >= 5  # 6 of 8 today; urban and crossing give 0


def test_same_seed_same_scene_other_seed_other_scene(urban):
    again = World("urban", 7, sim=SMALL)
    other = World("urban", 8, sim=SMALL)
    t = urban.start_ns + 1_000_000_000
    a, b, c = urban.boxes_at(t), again.boxes_at(t), other.boxes_at(t)
    assert [x.instance_id for x in a] == [x.instance_id for x in b]
    assert np.allclose([x.center for x in a], [x.center for x in b])
    assert len(a) != len(c) or not np.allclose([x.center for x in a], [x.center for x in c])
    assert urban.schedule(1.0) == again.schedule(1.0)
    sa, _ = urban.lidar_sweep(urban.start_ns + 50_000_000)
    sb, _ = again.lidar_sweep(again.start_ns + 50_000_000)
    assert np.array_equal(sa.points, sb.points)
    so, _ = other.lidar_sweep(other.start_ns + 50_000_000)
    assert sa.points.shape != so.points.shape or not np.array_equal(sa.points, so.points)
    fa = urban.camera_frame("CAM_FRONT", urban.start_ns + 40_000_000)
    fb = again.camera_frame("CAM_FRONT", again.start_ns + 40_000_000)
    fo = other.camera_frame("CAM_FRONT", other.start_ns + 40_000_000)
    assert np.array_equal(fa.image, fb.image)
    assert not np.array_equal(fa.image, fo.image)


def test_motion_is_smooth_and_on_the_ground():
    world = World("highway", 5, sim=SMALL)
    ts = world.start_ns + np.arange(0, int(8e9), int(2e7))
    centers = np.array([[b.center for b in world.boxes_at(int(t))] for t in ts])  # (T, N, 3)
    step = np.linalg.norm(np.diff(centers[:, :, :2], axis=0), axis=2)
    assert step.max() < 40 * 0.02 + 1e-6  # nothing faster than 40 m/s, no teleports
    accel = np.diff(centers[:, :, :2], n=2, axis=0) / 0.02 ** 2
    assert np.linalg.norm(accel, axis=2).max() < 12.0  # bounded acceleration: C1 paths
    assert np.allclose(centers[:, :, 2], centers[:1, :, 2])
    ego = [world.ego_state(int(t)) for t in ts]
    assert 24 < ego[0].speed < 31
    assert min(e.acceleration for e in ego) < -2.0  # the ego brakes for the hard-braking lead vehicle


def test_ego_turns_at_the_intersection():
    world = World("intersection", 2, sim=SMALL)
    yaw0 = world.ego_state(world.start_ns).pose
    yaw_end = world.ego_state(world.start_ns + int(15e9)).pose
    from mmbev.core.geometry import quat_to_yaw
    assert abs(np.degrees(quat_to_yaw(yaw_end.rotation) - quat_to_yaw(yaw0.rotation)) - 90) < 5


def test_schedule_rates_phases_and_ego_rate(urban):
    dur = 2.0
    sched = urban.schedule(dur)
    assert sched == sorted(sched)
    by = {}
    for t, ch in sched:
        by.setdefault(ch, []).append(t)
    assert len(by[LIDAR]) == pytest.approx(20 * dur, abs=1)
    assert len(by["EGO"]) >= 50 * dur
    phases = []
    for cam in CAMERAS:
        assert len(by[cam]) == pytest.approx(12 * dur, abs=1)
        d = np.diff(by[cam]) / 1e9
        assert np.allclose(d, 1 / 12, atol=0.003)
        phases.append(by[cam][0])
    assert len(set(np.round(np.array(phases) / 1e6))) == 6  # distinct phases (ms)


def test_dropouts_and_jitter_follow_the_config():
    world = World("urban", 1, sim=SimConfig(image_width=160, image_height=90, camera_dropout=0.3,
                                           lidar_dropout=0.2, clock_jitter_ms=0.0))
    sched = world.schedule(5.0)
    n_cam = sum(ch == "CAM_FRONT" for _, ch in sched)
    n_lidar = sum(ch == LIDAR for _, ch in sched)
    assert n_cam < 0.9 * 60 and n_lidar < 0.95 * 100
    lidar = [t for t, ch in sched if ch == LIDAR]
    assert all((t - world.start_ns) % 50_000_000 == 0 for t in lidar)  # no jitter when it is 0


def test_stream_keyframes_and_tokens():
    world = World("urban", 4, sim=SMALL)
    msgs = list(world.stream(1.05, cameras=True))
    kinds = [type(m) for m in msgs]
    assert EgoState in kinds and LidarSweep in kinds and CameraFrame in kinds
    stamps = [m.stamp_ns for m in msgs]
    assert stamps == sorted(stamps)
    sweeps = [m for m in msgs if isinstance(m, LidarSweep)]
    keys = [s for s in sweeps if s.is_key_frame]
    assert [s.sample_index for s in keys] == [0, 1, 2] and sweeps.index(keys[1]) == 10
    for i, m in enumerate(msgs):
        if isinstance(m, LidarSweep):
            gt = msgs[i + 1]
            assert isinstance(gt, GroundTruth) and gt.stamp_ns == m.stamp_ns
            if m.is_key_frame:
                assert gt.sample_token == tokens.sample_token(tokens.scene_name("urban", 4), m.sample_index)
    for cam in CAMERAS:
        frames = [m for m in msgs if isinstance(m, CameraFrame) and m.channel == cam]
        key_frames = [f for f in frames if f.is_key_frame]
        assert [f.sample_index for f in key_frames] == [0, 1, 2]
        for f in key_frames:
            sweep = keys[f.sample_index]
            closest = min(frames, key=lambda x: abs(x.stamp_ns - sweep.stamp_ns))
            assert closest is f
    assert world.boxes_at(world.start_ns)[0].instance_id == tokens.make_token(world.scene, "instance", 0)


@pytest.mark.parametrize("seed", [1, 2])
def test_crossing_scene_puts_safety_critical_objects_in_front_of_the_ego(seed):
    """The scene built for short time-to-collision: pedestrians stepping out and the close cut-in make objects
    safety-critical (mmbev.coordinator.criticality) at some instants, which the other scenes rarely do."""
    from mmbev.config.schema import CriticalityConfig
    from mmbev.coordinator.criticality import classify
    from mmbev.core.geometry import quat_to_yaw
    world = World("crossing", seed, sim=SMALL)
    cfg = CriticalityConfig()
    seen = set()
    for t in range(world.start_ns, world.start_ns + int(15e9), int(2e8)):
        ego = world.ego_state(t)
        yaw = quat_to_yaw(ego.pose.rotation)
        rot = np.array([[np.cos(yaw), np.sin(yaw)], [-np.sin(yaw), np.cos(yaw)]])  # global -> ego
        boxes = world.boxes_at(t)
        pos = (np.array([b.center[:2] for b in boxes]) - ego.pose.translation[:2]) @ rot.T
        vel = (np.array([b.velocity[:2] for b in boxes]) - np.asarray(ego.velocity[:2])) @ rot.T
        crit = classify(pos, vel, [b.class_name for b in boxes], float(ego.speed), cfg)
        seen |= {boxes[i].class_name for i in np.flatnonzero(crit.safety_critical)}
    assert seen, "no safety-critical object in 15 s of the crossing scene"


@pytest.mark.parametrize("name", ["urban", "parking", "crossing", "highway", "intersection"])
def test_the_compiled_ground_appearance_is_the_reference_point_by_point(name):
    world = World(name, 3)
    rng = np.random.default_rng(1)
    ego = world.ego_state(world.start_ns).pose.translation
    x = (ego[0] + rng.uniform(-80, 80, 50000)).astype(np.float32)
    y = (ego[1] + rng.uniform(-80, 80, 50000)).astype(np.float32)
    colour, refl = world.ground.appearance(x, y)
    ref_colour, ref_refl = world.ground.appearance_reference(x, y)
    np.testing.assert_allclose(colour, ref_colour, atol=1e-5)
    np.testing.assert_allclose(refl, ref_refl, atol=1e-6)
    assert len(np.unique(np.round(refl, 2))) > 5  # markings, asphalt, sidewalk and ground all sampled
