import numpy as np

from mmbev.sensors import Box3D
from mmbev.tracking import Tracker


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
