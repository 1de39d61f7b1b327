"""The mandatory lane's pure core (mmbev.stages.lane.mandatory): which region it decodes, that its windowed LiDAR branch and
decode give the dense model's boxes there, and that its tracks carry velocities; the live scoring that reads it
(evaluation.publications.live_detections) and the stall watch that guards the mesh (supervisor.StallWatch)."""
from __future__ import annotations

import numpy as np
import pytest

from mmbev.config.schema import load_config
from mmbev.evaluation.publications import Publication, live_detections
from mmbev.core.geometry import yaw_to_quat
from mmbev.coordinator.roi import ObjectCache, points_in_lidar_rois
from mmbev.core.sensors import Box3D
from mmbev.mesh.supervisor import StallWatch

SEC = 1_000_000_000


@pytest.fixture(scope="module")
def lidar_model():
    from mmbev.model.detector import Detector
    return Detector("lidar", threads=1)


def _cfg(context_cells: int = 14):
    cfg = load_config(environ={})
    cfg.lane.context_cells = context_cells
    return cfg


def _box(x, y, vx=0.0, vy=0.0, cls="car", stamp_score=0.9):
    return Box3D(cls, np.array([x, y, 0.8]), np.array([1.9, 4.5, 1.6]), 0.0, velocity=np.array([vx, vy]),
                 score=stamp_score)


def _clusters(centres, seed=0):
    rng = np.random.default_rng(seed)
    return np.vstack([np.hstack([np.asarray(c) + rng.normal(0, 0.8, (150, 2)), rng.uniform(0, 1.8, (150, 1)),
                                 rng.uniform(0, 255, (150, 1)), np.zeros((150, 1))]) for c in centres]
                     ).astype(np.float32)


def test_region_is_the_cone_plus_the_objects_mandatory_now(lidar_model):
    from mmbev.stages.lane.mandatory import MandatoryLane
    cfg = _cfg()
    lane = MandatoryLane(lidar_model)
    pose = np.eye(4)
    rois, n = lane.region(pose, 10 * SEC, np.zeros(3), 0.0, cfg)
    assert n == 0 and len(rois) == 3  # the cone's three pieces, nothing cached
    assert points_in_lidar_rois(np.array([[5.0, 0.0]]), rois).all()
    assert not points_in_lidar_rois(np.array([[-5.0, 0.0], [40.0, 0.0]]), rois).any()
    # cached 0.5 s ago: a car 40 m ahead closing at 20 m/s (TTC ~1.5 s: safety-critical), one 40 m to the side
    # driving away, one behind standing still
    lane.observe([_box(50.0, 0.0, -20.0), _box(0.0, 40.0, 0.0, 5.0), _box(-20.0, 0.0)], int(9.5 * SEC))
    rois, n = lane.region(pose, 10 * SEC, np.zeros(3), 0.0, cfg)
    assert n == 1
    # the closing car's swept box (b and b + v*dt: x 40..50) is covered, the others are not
    assert points_in_lidar_rois(np.array([[40.0, 0.0], [50.0, 0.0]]), rois).all()
    assert not points_in_lidar_rois(np.array([[0.0, 42.5], [-20.0, 0.0]]), rois).any()
    # an older full frame than the one held is ignored; one beyond roi.max_extrapolation_s is not followed
    lane.observe([], int(9.0 * SEC))
    assert len(lane.cache) == 3
    rois, n = lane.region(pose, int(12.0 * SEC), np.zeros(3), 0.0, cfg)
    assert n == 0 and len(rois) == 3


def test_lane_decodes_what_the_dense_model_finds_in_the_region(lidar_model):
    from mmbev.stages.lane.mandatory import MandatoryLane
    cfg = _cfg(context_cells=14)  # the receptive field: exact inside the windows
    lane = MandatoryLane(lidar_model)
    pts = _clusters([(6.0, 0.0), (12.0, 4.0), (30.0, 25.0), (-15.0, 3.0), (0.0, -30.0)])
    res = lane.step(pts, 10 * SEC, [0.0, 0.0, 0.0], yaw_to_quat(0.0), np.zeros(3), 0.0, cfg)
    assert 0 < res.fraction < 0.5 and res.windows
    thr = cfg.detector.mandatory_score_threshold
    assert len(res.corridor)  # decoded too, but standing still beside a standing ego none of its boxes is mandatory
    dense = [b for b in lidar_model.decode(lidar_model.lidar_features(pts), None, thr, cfg.detector.top_k)
             if points_in_lidar_rois(np.array([b.center[:2]]), res.rois)[0]]
    assert dense, "the clusters in the cone should give the model something to find"
    got = sorted((b.class_name, round(float(b.center[0]), 1), round(float(b.center[1]), 1)) for b in res.boxes)
    want = sorted((b.class_name, round(float(b.center[0]), 1), round(float(b.center[1]), 1)) for b in dense)
    assert got == want
    assert all(b.instance_id.startswith("track-") for b in res.boxes)
    assert set(res.stage_s) == {"lane_lidar", "lane_decode", "lane_total"}


def test_lane_tracks_give_velocities_and_take_the_full_frames_as_prior(lidar_model):
    from mmbev.stages.lane.mandatory import MandatoryLane
    cfg = _cfg(context_cells=6)
    lane = MandatoryLane(lidar_model)
    q = yaw_to_quat(0.0)
    first = lane.step(_clusters([(6.0, 0.0)]), 10 * SEC, [0.0, 0.0, 0.0], q, np.zeros(3), 0.0, cfg)
    assert first.boxes
    # the full frame knew this object moving at 2 m/s along x: a box continuing it takes that as its prior
    cached = [b for b in first.boxes]
    assert all(b.track_id == -1 for b in first.boxes)  # nothing from the full frame yet: no fusion-head track
    lane.observe([Box3D(b.class_name, b.center, b.size_wlh, b.yaw, velocity=np.array([2.0, 0.0]), score=b.score,
                        track_id=40 + i) for i, b in enumerate(cached)], 10 * SEC)
    second = lane.step(_clusters([(6.2, 0.0)]), int(10.1 * SEC), [0.0, 0.0, 0.0], q, np.zeros(3), 0.0, cfg)
    moving = [b for b in second.boxes if np.linalg.norm(np.asarray(b.velocity)) > 0.5]
    assert moving, "a tracked object should carry a non-zero velocity"
    assert all(np.all(np.isfinite(b.velocity)) for b in second.boxes)
    # a box continuing a full-frame object carries that object's track id, each id on its nearest box only (a
    # second lane box near the same object keeps -1), the lane's own track stays its instance_id
    ids = [b.track_id for b in moving if b.track_id != -1]
    assert ids and all(i >= 40 for i in ids) and len(set(ids)) == len(ids)
    assert all(b.track_id == -1 or b.track_id >= 40 for b in second.boxes)
    assert all(b.instance_id.startswith("track-") for b in second.boxes)


def test_sweep_points_ego_moves_points_and_zeroes_dt():
    from mmbev.stages.lane.mandatory import sweep_points_ego
    t = np.eye(4)
    t[:3, 3] = [1.0, 0.0, 1.8]
    pts = np.array([[1.0, 2.0, 3.0, 40.0, 7.0]], np.float32)  # x, y, z, intensity, ring
    out = sweep_points_ego(pts, t)
    assert out.shape == (1, 5) and np.allclose(out[0], [2.0, 2.0, 4.8, 40.0, 0.0])
    with pytest.raises(ValueError):
        sweep_points_ego(np.zeros((3, 2), np.float32), t)


def test_live_detections_use_only_what_was_published_by_the_instant():
    kf = [("tok", 10 * SEC, 100 * SEC)]  # keyframe of sensor time 10 s, its exposure at wall 100 s
    car = _box(8.2, 0.0, vx=2.0)  # at 10.2 m by the keyframe
    ped = _box(5.0, 1.0, vx=0.0, cls="pedestrian")
    full = [Publication(int(9.0 * SEC), int(99.5 * SEC), (car,)),  # 1 s old, out before the instant
            Publication(int(9.5 * SEC), int(100.2 * SEC), (_box(99.0, 0.0),))]  # out after it: not known yet
    mand = [Publication(int(9.9 * SEC), int(99.98 * SEC), (ped, _box(10.1, 0.0, vx=2.0)))]
    boxes, cov = live_detections(kf, full, mand, max_age_s=2.0)
    got = boxes["tok"]
    # the mandatory set's car (fresher) stands for the full frame's, which lies within 1 m of it once moved
    assert sorted(b.class_name for b in got) == ["car", "pedestrian"]
    car_out = next(b for b in got if b.class_name == "car")
    assert np.isclose(car_out.center[0], 10.1 + 2.0 * 0.1)
    assert cov["without_full"] == 0 and cov["without_mandatory"] == 0
    assert np.isclose(cov["full_age"]["mean_s"], 1.0) and np.isclose(cov["mandatory_age"]["mean_s"], 0.1)
    # too old: nothing, and the coverage says so
    boxes, cov = live_detections(kf, full, mand, max_age_s=0.05)
    assert boxes["tok"] == [] and cov["without_any"] == 1
    with pytest.raises(ValueError):
        live_detections(kf, full, mand, max_age_s=float("nan"))


def test_stall_watch_sees_a_silent_and_a_stuck_stage_once():
    w = StallWatch(silent_s=5.0, stuck_s=6.0, grace_s=2.0)
    for t in range(0, 12):  # healthy: work and inputs move every second
        w.observe("fusion_head", {"frames": t}, t * 3, float(t))
        w.observe("sync", {"bundles": t}, t * 20, float(t))
    assert w.stalled(11.0) == []
    # sync stops publishing status (SIGSTOP); fusion_head keeps receiving but stops counting
    for t in range(12, 20):
        w.observe("fusion_head", {"frames": 11}, t * 3, float(t))
    stalled = dict(w.stalled(19.5))
    assert set(stalled) == {"sync", "fusion_head"}
    assert "no status" in stalled["sync"] and "no progress" in stalled["fusion_head"]
    assert w.stalled(20.0) == []  # reported once
    w.forget("sync")
    w.observe("sync", {"bundles": 0}, 0, 21.0)  # the restarted process starts a fresh record (and grace)
    assert w.stalled(22.0) == []
    # no inputs at all (the source ended): not stuck
    quiet = StallWatch(silent_s=5.0, stuck_s=6.0, grace_s=0.0)
    for t in range(0, 20):
        quiet.observe("coordinator", {"frames": 3}, 10, float(t))
    assert quiet.stalled(19.0) == []
    # idle until its first input (the first full frame came late): the status that shows the input a beat before
    # the frame is counted is not a stall
    late = StallWatch(silent_s=5.0, stuck_s=6.0, grace_s=2.0)
    for t in range(0, 16):
        late.observe("coordinator", {}, 0, float(t))
    late.observe("coordinator", {}, 1, 16.0)
    assert late.stalled(16.5) == []
    for t in range(17, 30):
        late.observe("coordinator", {"frames": 1}, 1, float(t))
    assert late.stalled(29.5) == []


def test_object_cache_from_lane_boxes_round_trips():
    c = ObjectCache.from_boxes([_box(1.0, 2.0, 0.5, 0.0)], 5)
    assert len(c) == 1 and np.allclose(c.velocities, [[0.5, 0.0]])


def test_stall_watch_sees_a_starved_consumer():
    """The producer keeps publishing but the consumer's input count stands still: a lost subscription or link."""
    w = StallWatch(silent_s=5.0, stuck_s=6.0, grace_s=2.0, edges=[("sync", "bundles", "lidar_encoder")])
    for t in range(0, 20):
        w.observe("sync", {"bundles": t, "paced_sweeps": 2 * t}, 20 * t, float(t))
        w.observe("lidar_encoder", {"frames": min(t, 3)}, min(t, 3), float(t))
    stalled = dict(w.stalled(19.0))
    assert set(stalled) == {"lidar_encoder"} and "sync kept publishing" in stalled["lidar_encoder"]
    # both idle (the source ended): nobody is starved
    w2 = StallWatch(silent_s=5.0, stuck_s=6.0, grace_s=2.0, edges=[("sync", "bundles", "lidar_encoder")])
    for t in range(0, 20):
        w2.observe("sync", {"bundles": 3}, 60, float(t))
        w2.observe("lidar_encoder", {"frames": 3}, 3, float(t))
    assert w2.stalled(19.0) == []


def test_stall_watch_takes_the_source_as_a_producer_only():
    """ingest's heartbeat feeds the ingest -> sync edge, but ingest itself is never reported (it goes quiet when
    the scene ends)."""
    w = StallWatch(silent_s=5.0, stuck_s=6.0, grace_s=2.0, edges=[("ingest", "lidar_sweeps", "sync")])
    for t in range(0, 20):
        if t < 15:
            w.observe_producer("ingest", {"lidar_sweeps": 20 * t}, float(t))
        w.observe("sync", {"bundles": min(t, 2)}, min(t, 2) * 20, float(t))  # its sweeps stopped arriving at t=2
    stalled = dict(w.stalled(16.0))
    assert set(stalled) == {"sync"} and "ingest kept publishing" in stalled["sync"]
    assert "ingest" not in dict(w.stalled(30.0))


def test_latency_breakdown_adds_up_to_the_frames_e2e():
    from mmbev.evaluation.latency import frame_breakdown, summarize_breakdown
    walls = {"sync": [110, 115, 130], "lidar_encoder": [140, 160, 300], "fusion_head": [305, 320, 400],
             "camera_encoder": [135, 150, 250]}
    parts = frame_breakdown(100, walls)
    assert list(parts)[:3] == ["sync.transport", "sync.queue", "sync.compute"]
    assert abs(sum(parts.values()) - 300e-9) < 1e-15  # exposure 100 -> published 400
    assert parts["lidar_encoder.queue"] == 20e-9 and parts["fusion_head.transport"] == 5e-9
    assert frame_breakdown(100, {"sync": [110, 115, 130]}) is None  # a stage's stamps missing
    # ingest's own lateness (published at 104 for exposure 100) is a segment of its own, still adding up
    late = frame_breakdown(100, {**walls, "ingest": [104, 104, 104]})
    assert list(late)[:2] == ["ingest.late", "sync.transport"] and late["ingest.late"] == 4e-9
    assert late["sync.transport"] == pytest.approx(6e-9) and abs(sum(late.values()) - 300e-9) < 1e-15
    s = summarize_breakdown([{"exposure_wall_ns": 100, "walls": walls}, {"exposure_wall_ns": 100, "walls": {}}])
    assert s["camera_encoder.compute"]["frames"] == 1 and s["sync.transport"]["mean_s"] == 10e-9


def test_a_decoded_box_beside_the_cone_leaves_when_its_own_motion_makes_it_mandatory():
    """The lane keeps boxes in its region, and also the ones its decoded windows hold that are mandatory by their
    tracked motion: a car crossing towards the path from beside the cone (TTC), not one driving away."""
    from mmbev.stages.lane.mandatory import MandatoryLane
    from mmbev.coordinator.roi import braking_cone_rois
    cfg = load_config(environ={})
    q, v_ego = [1.0, 0.0, 0.0, 0.0], np.array([8.0, 0.0, 0.0])
    xy = np.array([[12.0, 14.0]])
    assert not points_in_lidar_rois(xy, braking_cone_rois(8.0, cfg.criticality, cfg.roi.cone_margin_m)).any()
    crossing = MandatoryLane._mandatory_by_motion([_box(12, 14, 0.0, -10.0)], xy, q, v_ego, 8.0, cfg)
    leaving = MandatoryLane._mandatory_by_motion([_box(12, 14, 0.0, 10.0)], xy, q, v_ego, 8.0, cfg)
    unknown = MandatoryLane._mandatory_by_motion([_box(12, 14, np.nan, np.nan)], xy, q, v_ego, 8.0, cfg)
    assert crossing.tolist() == [True] and leaving.tolist() == [False] and unknown.tolist() == [False]


def test_a_consumer_that_waited_for_the_pipeline_to_start_is_not_starved():
    """Both stages up and idle for a long start-up (models loading, the source waiting for them): when the producer
    publishes its first output, the consumer's next status may still show nothing. Starved means nothing arrived
    for stuck_s *while the producer published*, not since the consumer came up."""
    w = StallWatch(silent_s=5.0, stuck_s=6.0, grace_s=2.0, edges=[("lidar_encoder", "frames", "fusion_head")])
    for t in range(0, 20):
        w.observe("lidar_encoder", {}, 0, float(t))
        w.observe("fusion_head", {}, 0, float(t))
    for t in range(20, 24):  # the first frames go out; the consumer's status lags
        w.observe("lidar_encoder", {"frames": t - 19}, t - 19, float(t))
        w.observe("fusion_head", {}, 0, float(t))
    assert w.stalled(23.5) == []
    for t in range(24, 30):  # ... but if nothing ever arrives, it is starved after stuck_s of publishing
        w.observe("lidar_encoder", {"frames": t - 19}, t - 19, float(t))
        w.observe("fusion_head", {}, 0, float(t))
    stalled = dict(w.stalled(29.5))
    assert set(stalled) == {"fusion_head"} and "lidar_encoder kept publishing (frames)" in stalled["fusion_head"]


def test_the_threat_corridor_covers_where_a_threat_can_come_from_and_no_more():
    from mmbev.coordinator.roi import threat_corridor_rois
    crit = load_config(environ={}).criticality
    rows = threat_corridor_rois(10.5, crit, 0.0, reach_m=51.2)
    # a child 14 m ahead, 3.3 m right of the path, running out at 2.4 m/s: TTC 1.3 s (threat-stepout), outside
    # the braking cone (10 m at 10.5 m/s) but inside the corridor; a motorcycle 13 m behind, on the lane line
    assert points_in_lidar_rois(np.array([[14.0, -3.3], [-13.0, -1.8], [45.0, 6.0]]), rows).all()
    # 11-12 m to the side: no plausible lateral speed brings it within R_coll in tau (2.5 + 2 m/s x 2.5 s = 7.5 m)
    assert not points_in_lidar_rois(np.array([[10.0, 12.0], [0.0, -11.0]]), rows).any()
    assert (np.abs(rows[:, 0]) + rows[:, 2] / 2 <= 51.2 + 1e-9).all()  # clipped to the grid
    crit.corridor_motorized_lateral_mps = 6.0  # live-tunable: wider
    assert points_in_lidar_rois(np.array([[10.0, 12.0]]), threat_corridor_rois(10.5, crit, 0.0, reach_m=51.2)).all()
    crit.corridor_enabled = False
    assert threat_corridor_rois(10.5, crit, 0.0).shape == (0, 5)


def test_a_corridor_object_no_full_frame_saw_is_published_and_gets_its_own_velocity(lidar_model):
    """The ego at 10 m/s. A car 20 m ahead, 6 m to the left (outside the braking cone, 10 m at this speed; inside
    the corridor), moving towards the path at 4 m/s (TTC ~1.9 s), and one standing 30 m ahead, 7 m to the right:
    at their first observation neither is mandatory (motion unknown: standing still, beside the path); from the
    second on the lane's own sweeps give their velocities, and the one closing in on the ego is published as
    mandatory, with the stamp the lane first saw it. No full frame was ever observed."""
    from mmbev.stages.lane.mandatory import MandatoryLane
    cfg = _cfg(context_cells=14)
    lane = MandatoryLane(lidar_model)
    out = []
    for k in range(4):
        t = k * 0.1
        ego_x = 10.0 * t
        pts = _clusters([(20.0 - ego_x, 6.0 - 4.0 * t), (30.0 - ego_x, -7.0)], seed=k)
        res = lane.step(pts, int((10 + t) * SEC), [ego_x, 0.0, 0.0], yaw_to_quat(0.0), np.array([10.0, 0, 0]),
                        10.0, cfg)
        assert not points_in_lidar_rois(np.array([[20.0 - ego_x, 6.0 - 4 * t], [30.0 - ego_x, -7.0]]),
                                        res.rois).any()  # neither is in the cone
        out.append(res)

    def near(boxes, x, y):
        return [b for b in boxes if np.hypot(b.center[0] - x, b.center[1] - y) < 2.0]
    assert not out[0].boxes
    last = out[-1].boxes
    moving = near(last, 20.0, 6.0 - 1.2)
    assert moving and moving[0].velocity[1] < -1.5  # its own velocity, towards the path
    assert moving[0].track_id == -1  # no full frame holds it
    assert not any(near(r.boxes, 30.0, -7.0) for r in out)  # standing beside the path: never mandatory
    assert min(out[-1].first_seen_ns.values()) == int(10 * SEC)  # first seen on the first sweep


@pytest.mark.parametrize("speed", [0.0, 5.0, 10.5, 27.0])
def test_the_threat_corridor_holds_every_road_user_that_can_reach_the_ego_within_tau(speed):
    """Monte Carlo over the bound itself: road users placed anywhere, each moving straight at a random speed within
    its group's corridor limits (longitudinal either way, lateral towards the path); every one that comes within
    R_coll of the ego (going straight on at `speed`) within its tau started inside the corridor. And the corridor
    is no longer than that: at highway speed it ends where the fastest motorized user from behind can just reach."""
    from mmbev.coordinator.roi import threat_corridor_rois
    crit = load_config(environ={}).criticality
    rows = threat_corridor_rois(speed, crit, 0.0, reach_m=51.2)
    rng = np.random.default_rng(7)
    r = crit.collision_radius_m
    t = np.linspace(0.0, 1.0, 41)
    for tau, lat, lon in ((crit.tau_vulnerable_s, crit.corridor_vulnerable_lateral_mps,
                           crit.corridor_vulnerable_longitudinal_mps),
                          (crit.tau_motorized_s, crit.corridor_motorized_lateral_mps,
                           crit.corridor_motorized_longitudinal_mps)):
        n = 20000
        p0 = rng.uniform([-51.2, -20.0], [51.2, 20.0], (n, 2))
        u = rng.uniform(-lon, lon, n)
        w = -np.sign(p0[:, 1]) * rng.uniform(0.0, lat, n)
        ts = t[None, :] * tau
        rel_x = p0[:, :1] + (u[:, None] - speed) * ts
        rel_y = p0[:, 1:] + w[:, None] * ts
        reaches = (np.hypot(rel_x, np.maximum(np.abs(rel_y) - 0.0, 0.0)) <= r).any(axis=1)
        assert reaches.sum() > 50
        assert points_in_lidar_rois(p0[reaches], rows).all()
    if speed >= 20.0:
        back = (speed - crit.corridor_motorized_longitudinal_mps) * crit.tau_motorized_s - r
        assert not points_in_lidar_rois(np.array([[back - 2.0, 0.0]]), rows).any()
        assert points_in_lidar_rois(np.array([[back + 0.5, 0.0]]), rows).all()


@pytest.mark.parametrize("gate_fraction, published", [(0.25, False), (1.0, True)],
                         ids=["quarter-gate", "lane-gate"])
def test_a_car_closing_from_behind_at_highway_speed_is_published_though_its_band_comes_round_every_third_step(
        lidar_model, gate_fraction, published):
    """The ego at 27 m/s; a car in the next lane (3.5 m to the right, outside the cone) closing from 30 m behind at
    37 m/s (10 m/s relative: TTC 3 s, under the motorized 2.5 s from 25 m). It lies in the corridor's rear band,
    decoded every corridor_revisit_steps (3) steps, and is 11.1 m on (global) at each visit. With the lane's
    tracker (a track seen once gates by its class's whole top speed) the second visit continues the track, the
    third gives its velocity and the lane publishes it; with the default quarter each visit starts a new track
    (no velocity: standing still, beside the path) and it is never published. No full frame was ever observed."""
    from mmbev.stages.fusion.tracking import Tracker
    from mmbev.stages.lane.mandatory import MandatoryLane
    cfg = _cfg(context_cells=4)
    assert cfg.lane.corridor_revisit_steps == 3
    lane = MandatoryLane(lidar_model, tracker=Tracker(unmeasured_gate_fraction=gate_fraction))
    found = []
    for k in range(15):  # five visits of the rear band: steps 2, 5, 8, 11, 14
        t = k * 0.1
        rel = (-30.0 + 10.0 * t, -3.5)
        res = lane.step(_clusters([rel], seed=k), int((10 + t) * SEC), [27.0 * t, 0.0, 0.0], yaw_to_quat(0.0),
                        np.array([27.0, 0, 0]), 27.0, cfg)
        if not any(found):  # not in the cone (once published, the region follows the car itself)
            assert not points_in_lidar_rois(np.array([rel]), res.rois).any()
        found.append([b for b in res.boxes if np.hypot(b.center[0] - 27.0 * t - rel[0], b.center[1] - rel[1]) < 2.5])
    assert any(found) is published
    if published:
        first = next(k for k, f in enumerate(found) if f)
        # the third visit gives its motion (TTC 2.6 s, ~22 m back), the fourth (step 11) publishes it at the latest
        assert first <= 11
        assert found[first][0].velocity[0] > 30.0  # its own velocity, from the visits 0.3 s apart
