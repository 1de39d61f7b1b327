from dataclasses import replace

import numpy as np
import pytest

from mmbev.core.sensors import Box3D
from mmbev.stages.fusion.tracking import MAX_SPEED_MPS, Tracker


def _box(x, y, cls="car"):
    return Box3D(cls, np.array([x, y, 0.8]), np.array([1.9, 4.6, 1.7]), 0.0, np.array([np.nan, np.nan]))


def test_velocity_of_a_moving_and_a_still_object():
    tr = Tracker()
    for k in range(6):
        t = k * 100_000_000
        out = tr.update([_box(10 + 1.0 * k, 0.0), _box(-5.0, 3.0, "pedestrian")], t)
    car = out[0]
    assert np.allclose(car.velocity, [10.0, 0.0], atol=1e-6)
    assert np.allclose(out[1].velocity, [0.0, 0.0])
    assert car.instance_id != out[1].instance_id


def test_new_object_gets_a_new_track_and_zero_velocity():
    tr = Tracker()
    a = tr.update([_box(0, 0)], 0)[0]
    b = tr.update([_box(0.5, 0), _box(30, 30)], 100_000_000)
    assert b[0].instance_id == a.instance_id and b[1].instance_id != a.instance_id
    assert np.allclose(b[1].velocity, 0)


# ------------------------------------------------------------------------------ velocity from the position history
def _noisy_track(tr, rng, v, hz, seconds, noise_m, measured=None, cls="car", p0=(5.0, 2.0)):
    """Feed one object moving at v (m/s) with Gaussian centre noise to the tracker; (t, tracked box) per frame."""
    out = []
    for k in range(int(round(seconds * hz)) + 1):
        t = k / hz
        p = np.asarray(p0) + np.asarray(v) * t + rng.normal(0.0, noise_m, 2)
        b = _box(*p, cls)
        if measured is not None:
            b = replace(b, velocity=measured(rng))
        (tracked,) = tr.update([b], int(round(t * 1e9)))
        out.append((t, tracked))
    return out


@pytest.mark.parametrize("measured", [None, lambda rng: np.array([8.0, -3.0]) + rng.uniform(-3.0, 3.0, 2)],
                         ids=["no-measurement", "noisy-measurement"])
def test_constant_velocity_with_position_noise_converges_within_a_second(measured):
    """0.2 m of centre noise per axis at 5 Hz: one finite difference would be off by ~1.4 m/s per axis; the line
    fit over the history is within ~0.3 m/s once it spans a second."""
    v = np.array([8.0, -3.0])
    frames = _noisy_track(Tracker(), np.random.default_rng(0), v, hz=5.0, seconds=3.0, noise_m=0.2, measured=measured)
    errors = np.array([np.linalg.norm(b.velocity - v) for t, b in frames if t >= 1.0])
    assert errors.mean() <= 0.3 and errors.max() <= 0.75, errors
    assert len({b.instance_id for _, b in frames}) == 1, "one object, one track"


def test_a_new_track_starts_from_its_measurement_and_the_fit_takes_over():
    """The measurement is a prior for young tracks only: a biased measured velocity is followed on the first
    frame and outweighed by the positions' fit after a second."""
    v = np.array([5.0, 0.0])
    frames = _noisy_track(Tracker(), np.random.default_rng(1), v, hz=10.0, seconds=2.0, noise_m=0.1,
                          measured=lambda rng: np.array([8.0, 2.0]))
    assert np.allclose(frames[0][1].velocity, [8.0, 2.0])
    late = [b for t, b in frames if t >= 1.0]
    assert all(np.linalg.norm(b.velocity - v) < 0.6 for b in late), [b.velocity for b in late]


def test_a_still_object_with_a_noisy_measured_velocity_ends_near_zero():
    frames = _noisy_track(Tracker(), np.random.default_rng(2), [0.0, 0.0], hz=10.0, seconds=2.0, noise_m=0.1,
                          measured=lambda rng: rng.uniform(-3.0, 3.0, 2))
    speeds = np.array([np.linalg.norm(b.velocity) for t, b in frames if t >= 1.0])
    assert speeds.max() < 0.4, speeds


def test_static_classes_never_move():
    tr = Tracker()
    for k in range(5):
        moving_cone = replace(_box(10.0 + 0.3 * k, 0.0, "traffic_cone"), velocity=np.array([4.0, 4.0]))
        out = tr.update([moving_cone, _box(0.0, 8.0 + 0.2 * k, "barrier")], k * 100_000_000)
        assert all(np.array_equal(b.velocity, [0.0, 0.0]) for b in out)
    assert len({b.instance_id for b in out}) == 2


def test_implausible_speeds_are_clamped_per_class():
    tr = Tracker()
    out = tr.update([replace(_box(0, 0, "pedestrian"), velocity=np.array([30.0, 0.0])),
                     replace(_box(20, 0, "car"), velocity=np.array([0.0, 100.0]))], 0)
    assert np.allclose(out[0].velocity, [MAX_SPEED_MPS["pedestrian"], 0.0])
    assert np.allclose(out[1].velocity, [0.0, tr.max_speed_mps])


def test_association_survives_a_missed_frame_and_ids_stay_stable():
    """Two cars side by side 3 m apart at 10 m/s; the object detector misses frame 5 entirely and frame 8 one of
    them: both keep their ids (gating on the fitted prediction), and their velocities stay right."""
    tr = Tracker()
    ids = None
    for k in range(12):
        t = k * 0.1
        boxes = [_box(10.0 * t, 0.0), _box(10.0 * t, 3.0)]
        if k == 5:
            boxes = []
        elif k == 8:
            boxes = boxes[1:]
        out = tr.update(boxes, int(round(t * 1e9)))
        if k == 8:
            assert out[0].instance_id == ids[1]
        elif boxes:
            now = [b.instance_id for b in out]
            ids = ids or now
            assert now == ids
            if k >= 3:
                assert all(np.allclose(b.velocity, [10.0, 0.0], atol=1e-6) for b in out)


def test_out_of_order_and_duplicate_stamps_change_no_track():
    tr = Tracker()
    for k in range(4):
        out = tr.update([_box(1.0 * k, 0.0)], k * 100_000_000)
    tid, v = out[0].instance_id, out[0].velocity.copy()
    # the same stamp again, and an older one: labelled from the track, which stays as it was
    for stamp in (300_000_000, 150_000_000):
        late = tr.update([_box(50.0, 0.0), _box(1.5, 0.0)], stamp)
        assert late[1].instance_id == tid and np.allclose(late[1].velocity, v)
        assert late[0].instance_id not in (tid, "") and np.allclose(late[0].velocity, 0.0)
    out = tr.update([_box(4.0, 0.0)], 400_000_000)
    assert out[0].instance_id == tid and np.allclose(out[0].velocity, [10.0, 0.0], atol=1e-6)
    assert len(tr._tracks) == 1, "nothing from the stale frames was kept"


def test_nan_velocities_nan_centres_and_empty_frames_never_crash():
    tr = Tracker()
    assert tr.update([], 0) == []
    weird = [replace(_box(0.0, 0.0), velocity=np.array([np.inf, 1.0])),
             replace(_box(5.0, 5.0), velocity=None),
             replace(_box(9.0, 9.0), velocity=np.array([1.0])),
             Box3D("car", np.array([np.nan, 0.0, 0.8]), np.array([1.9, 4.6, 1.7]), 0.0, np.array([1.0, 1.0]))]
    first = tr.update(weird, 100_000_000)
    assert len(first) == 4 and all(np.isfinite(b.velocity).all() for b in first)
    assert all(np.allclose(b.velocity, 0.0) for b in first[:3]), "no usable measurement: at rest"
    assert np.allclose(first[3].velocity, [1.0, 1.0]) and len(tr._tracks) == 3, "a NaN centre is never tracked"
    assert tr.update([], 200_000_000) == []
    out = tr.update([_box(0.5, 0.0), _box(5.0, 5.0)], 300_000_000)  # an empty frame between: still the tracks
    assert [b.instance_id for b in out] == [first[0].instance_id, first[1].instance_id]
    assert np.allclose(out[0].velocity, [2.5, 0.0])


def test_coasting_keeps_what_a_frame_did_not_look_at_and_drops_what_it_looked_at_and_missed():
    from mmbev.coordinator.coordination import outside_windows
    from mmbev.core.geometry import BevGrid
    tr = Tracker(max_age_s=2.0)
    for k in range(5):  # a car moving +x at 10 m/s, a pedestrian standing, both seen for 0.4 s
        out = tr.update([_box(10 + 1.0 * k, 0.0), _box(-20.0, 5.0, "pedestrian")], k * 100_000_000)
    car_id, ped_id = out[0].instance_id, out[1].instance_id
    grid = BevGrid(cell_m=0.8, range_m=51.2)  # 128 cells, cell (64, 64) at the ego
    # the next frame (t = 1.0 s) decodes one window around the pedestrian only, and finds nothing there
    ix, iy = int((-20.0 + 51.2) / 0.8), int((5.0 + 51.2) / 0.8)
    outside = outside_windows([(ix - 4, ix + 4, iy - 4, iy + 4)], grid, [0, 0, 0], [1, 0, 0, 0])
    t1 = 1_000_000_000
    assert tr.update([], t1) == []
    coasted = tr.coasting(t1, outside, max_age_s=2.0)
    assert [b.instance_id for b in coasted] == [car_id]  # the pedestrian was looked at and missed: gone
    assert coasted[0].center[0] == pytest.approx(20.0, abs=0.2)  # moved along its line: 14 m + 10 m/s x 0.6 s
    assert np.allclose(coasted[0].velocity, [10.0, 0.0], atol=0.1)
    # past the age limit nothing coasts, and an ego pose moves the windows with it
    assert tr.coasting(t1, outside, max_age_s=0.5) == []
    moved = outside_windows([(ix - 4, ix + 4, iy - 4, iy + 4)], grid, [30.0, 0, 0], [1, 0, 0, 0])
    assert moved(np.array([[-20.0, 5.0], [10.0, 5.0]])).tolist() == [True, False]


def test_track_ids_stay_stable_for_a_moving_object_and_survive_the_wire():
    """A car crossing at 8 m/s beside a parked one, 2 Hz (the keyframe rate the offline tracks run at) and 10 Hz
    with noise: each keeps one integer track id from first to last frame, ids differ, instance_id names the same
    track, a coasted box keeps its track's id, and the id travels on the detections topic (box_track_id)."""
    from mmbev.transport import messages
    rng = np.random.default_rng(4)
    for hz in (2.0, 10.0):
        tr = Tracker()
        seen = []
        for k in range(int(4 * hz)):
            t = k / hz
            noise = rng.normal(0, 0.15, size=(2, 2))
            boxes = [_box(-20 + 8.0 * t + noise[0, 0], 5 + noise[0, 1]), _box(3 + noise[1, 0], -6 + noise[1, 1])]
            out = tr.update(boxes, int(round(t * 1e9)))
            assert all(b.instance_id == f"track-{b.track_id}" for b in out)
            seen.append([b.track_id for b in out])
            det = messages.decode_detections(*messages.encode_detections(messages.Detections(int(t * 1e9), out)))
            assert [b.track_id for b in det.boxes] == seen[-1]
        assert all(s == seen[0] for s in seen) and seen[0][0] != seen[0][1] and min(seen[0]) >= 0
        coasted = tr.coasting(int(round(4 * 1e9)), lambda xy: np.ones(len(xy), bool), 1.0)
        assert sorted(b.track_id for b in coasted) == sorted(seen[0])
    # a box nothing tracked is -1 (ground truth, the classical proposer before the head)
    assert _box(0, 0).track_id == -1


def test_a_track_seen_once_is_found_again_where_its_top_speed_can_take_it():
    """The mandatory lane sees the threat corridor's rear band every 0.3 s: a motorcycle at 37 m/s is 11.1 m on. A
    track seen once (no velocity, predicted at rest) gets the class's whole top speed as its gate's widening
    (unmeasured_gate_fraction=1.0) and so a second observation and a velocity; the default quarter starts a new
    track each time. Once a track has a line, its gate is the default's again."""
    for fraction, same in ((0.25, False), (1.0, True)):
        tr = Tracker(unmeasured_gate_fraction=fraction)
        a = tr.update([_box(-30.0, 1.8, "motorcycle")], 0)[0]
        b = tr.update([_box(-18.9, 1.8, "motorcycle")], 300_000_000)[0]
        assert (b.instance_id == a.instance_id) is same
        if same:
            assert np.allclose(b.velocity, [37.0, 0.0], atol=0.5)
            # seen twice: the gate is 2.5 m + a quarter of 40 m/s * 0.3 s around the line's prediction, not 14.5 m
            c = tr.update([_box(-18.9 + 11.1 + 7.0, 1.8, "motorcycle")], 600_000_000)[0]
            assert c.instance_id != a.instance_id
    # a box that carried a measured velocity is not 'unmeasured': the default widening stands
    tr = Tracker(unmeasured_gate_fraction=1.0)
    a = tr.update([replace(_box(-30.0, 1.8, "motorcycle"), velocity=np.array([0.0, 0.0]))], 0)[0]
    assert tr.update([_box(-18.9, 1.8, "motorcycle")], 300_000_000)[0].instance_id != a.instance_id
