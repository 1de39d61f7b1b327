"""Criticality model (DESIGN section 1): braking cone, TTC, class thresholds, all read from the config."""
import math

import numpy as np
import pytest

from mmbev.config.schema import CriticalityConfig
from mmbev.coordinator.criticality import (braking_range_m, classify, cone_half_angle_rad, geometry_critical,
                               mandatory_fractions, safety_critical, time_to_collision, ttc_thresholds_s)

CFG = CriticalityConfig()


def test_cone_range_is_d_min_when_slow_and_v2_over_2a_when_fast():
    assert braking_range_m(0.0, CFG) == CFG.d_min_m
    assert braking_range_m(5.0, CFG) == CFG.d_min_m  # 25/12 m < d_min
    for v in (15.0, 20.0, 30.0):
        assert braking_range_m(v, CFG) == pytest.approx(v * v / (2 * CFG.a_brake_mps2))
    ranges = [braking_range_m(v, CFG) for v in np.linspace(12, 40, 8)]
    assert all(b > a for a, b in zip(ranges, ranges[1:]))


def test_cone_half_angle_interpolates_between_its_endpoints():
    assert math.degrees(cone_half_angle_rad(0.0, CFG)) == pytest.approx(CFG.theta_max_deg)
    assert math.degrees(cone_half_angle_rad(CFG.speed_low_mps, CFG)) == pytest.approx(CFG.theta_max_deg)
    assert math.degrees(cone_half_angle_rad(CFG.speed_high_mps, CFG)) == pytest.approx(CFG.theta_min_deg)
    assert math.degrees(cone_half_angle_rad(60.0, CFG)) == pytest.approx(CFG.theta_min_deg)
    mid = 0.5 * (CFG.speed_low_mps + CFG.speed_high_mps)
    assert math.degrees(cone_half_angle_rad(mid, CFG)) == pytest.approx(0.5 * (CFG.theta_min_deg + CFG.theta_max_deg))


def test_negative_or_nan_speed_is_refused():
    with pytest.raises(ValueError, match="ego speed"):
        braking_range_m(-1.0, CFG)
    with pytest.raises(ValueError, match="ego speed"):
        cone_half_angle_rad(float("nan"), CFG)


def test_geometry_cone_edges():
    v = 10.0
    d_max, theta = braking_range_m(v, CFG), cone_half_angle_rad(v, CFG)
    r = 0.9 * d_max
    inside = [r * math.cos(theta - 0.01), r * math.sin(theta - 0.01)]
    outside_angle = [r * math.cos(theta + 0.01), r * math.sin(theta + 0.01)]
    mirrored = [r * math.cos(theta - 0.01), -r * math.sin(theta - 0.01)]
    too_far = [1.01 * d_max, 0.0]
    flags = geometry_critical([inside, outside_angle, mirrored, too_far], v, CFG)
    assert flags.tolist() == [True, False, True, False]


def test_object_behind_ego_is_never_geometry_critical():
    behind = np.array([[-0.1, 0.0], [-1.0, 0.5], [-5.0, -0.1], [-0.01, 0.0]])
    for v in (0.0, 5.0, 15.0, 40.0):
        assert not geometry_critical(behind, v, CFG).any()
    # But the same offsets mirrored in front are.
    assert geometry_critical(-behind, 0.0, CFG).all()


def test_head_on_car_ttc_2s_is_safety_critical_but_pedestrian_is_not():
    p = [[20.0, 0.0], [20.0, 0.0]]
    v_rel = [[-10.0, 0.0], [-10.0, 0.0]]
    ttc = time_to_collision(p, v_rel, CFG.collision_radius_m)
    np.testing.assert_allclose(ttc, [2.0, 2.0])
    critical, _ = safety_critical(p, v_rel, ["car", "pedestrian"], CFG)
    assert critical.tolist() == [True, False]  # 2 s <= 2.5 s motorized, 2 s > 1.5 s vulnerable


def test_passing_object_beyond_collision_radius_has_infinite_ttc():
    r = CFG.collision_radius_m
    p = [[20.0, r + 0.5], [20.0, r - 0.5], [-20.0, 0.0], [5.0, 0.0]]
    v_rel = [[-10.0, 0.0], [-10.0, 0.0], [-10.0, 0.0], [0.0, 0.0]]  # passing, grazing, receding, no motion
    ttc = time_to_collision(p, v_rel, r)
    assert ttc[0] == math.inf
    assert ttc[1] == pytest.approx(2.0)
    assert ttc[2] == math.inf and ttc[3] == math.inf


def test_static_classes_are_never_safety_critical():
    p = [[5.0, 0.0], [5.0, 0.0]]
    v_rel = [[-20.0, 0.0], [-20.0, 0.0]]  # TTC 0.25 s
    critical, ttc = safety_critical(p, v_rel, ["barrier", "traffic_cone"], CFG)
    np.testing.assert_allclose(ttc, [0.25, 0.25])
    assert not critical.any()
    assert np.isnan(ttc_thresholds_s(["barrier", "traffic_cone"], CFG)).all()


def test_mandatory_is_geometry_or_safety():
    positions = [[5.0, 0.0], [-20.0, 0.0], [40.0, 30.0], [5.0, 0.0]]
    v_rel = [[0.0, 0.0], [10.0, 0.0], [0.0, 0.0], [-10.0, 0.0]]
    crit = classify(positions, v_rel, ["car", "truck", "pedestrian", "barrier"], 8.0, CFG)
    assert crit.geometry_critical.tolist() == [True, False, False, True]
    assert crit.safety_critical.tolist() == [False, True, False, False]
    assert crit.mandatory.tolist() == [True, True, False, True]
    assert crit.optional.tolist() == [False, False, True, False]
    assert len(crit) == 4


def test_thresholds_come_from_the_config():
    positions = [[12.0, 0.0], [20.0, 0.0], [20.0, 2.0]]
    v_rel = [[0.0, 0.0], [-10.0, 0.0], [-10.0, 0.0]]
    names = ["car", "pedestrian", "car"]
    base = classify(positions, v_rel, names, 5.0, CFG)
    assert base.mandatory.tolist() == [False, False, True]
    # Each change flips exactly the object it concerns.
    assert classify(positions, v_rel, names, 5.0, CFG.model_copy(update={"d_min_m": 15.0})).mandatory.tolist() \
        == [True, False, True]
    assert classify(positions, v_rel, names, 5.0, CFG.model_copy(update={"tau_vulnerable_s": 2.0})) \
        .mandatory.tolist() == [False, True, True]
    assert classify(positions, v_rel, names, 5.0, CFG.model_copy(update={"collision_radius_m": 1.5})) \
        .mandatory.tolist() == [False, False, False]
    assert classify(positions, v_rel, names, 5.0, CFG.model_copy(update={"tau_motorized_s": 1.9})) \
        .mandatory.tolist() == [False, False, False]
    fast_brake = CFG.model_copy(update={"a_brake_mps2": 1.0})  # 25/2 = 12.5 m >= 12 m
    assert classify(positions, v_rel, names, 5.0, fast_brake).geometry_critical.tolist() == [True, False, False]
    narrow = CFG.model_copy(update={"theta_max_deg": 20.0, "theta_min_deg": 10.0})
    side = [[5.0, 3.0]]  # bearing 31 deg: inside the default 60 deg cone at low speed, outside a 20 deg one
    assert geometry_critical(side, 1.0, CFG).tolist() == [True]
    assert geometry_critical(side, 1.0, narrow).tolist() == [False]


def test_vectorised_over_many_objects_matches_one_at_a_time():
    rng = np.random.default_rng(0)
    n = 500
    positions = rng.uniform(-40, 40, size=(n, 3))
    v_rel = rng.uniform(-15, 15, size=(n, 2))
    names = list(rng.choice(["car", "bus", "pedestrian", "bicycle", "barrier"], size=n))
    crit = classify(positions, v_rel, names, 12.0, CFG)
    for i in range(0, n, 37):
        one = classify(positions[i:i + 1], v_rel[i:i + 1], names[i:i + 1], 12.0, CFG)
        assert one.mandatory[0] == crit.mandatory[i]
        assert one.ttc_s[0] == crit.ttc_s[i]
    assert 0 < crit.mandatory.sum() < n


def test_bad_inputs_are_refused_with_a_reason():
    with pytest.raises(ValueError, match="shape"):
        geometry_critical(np.zeros((3, 4)), 1.0, CFG)
    with pytest.raises(ValueError, match="non-finite"):
        time_to_collision([[1.0, 0.0]], [[np.nan, 0.0]], 2.5)
    with pytest.raises(ValueError, match="rows"):
        time_to_collision([[1.0, 0.0]], [[1.0, 0.0], [0.0, 1.0]], 2.5)
    with pytest.raises(ValueError, match="unknown class"):
        classify([[1.0, 0.0]], [[0.0, 0.0]], ["spaceship"], 1.0, CFG)
    with pytest.raises(ValueError, match="class names"):
        classify([[1.0, 0.0]], [[0.0, 0.0]], ["car", "car"], 1.0, CFG)


def test_empty_input_gives_empty_flags():
    crit = classify(np.zeros((0, 3)), np.zeros((0, 2)), [], 3.0, CFG)
    assert len(crit) == 0 and crit.mandatory.dtype == bool


def test_mandatory_fractions_counts_per_class():
    out = mandatory_fractions(["car", "car", "pedestrian", "car"], np.array([True, False, False, True]))
    assert out["overall"] == {"objects": 4, "mandatory": 2, "fraction": 0.5}
    assert out["per_class"]["car"]["fraction"] == pytest.approx(2 / 3)
    assert out["per_class"]["pedestrian"]["fraction"] == 0.0
    assert "bus" not in out["per_class"]
