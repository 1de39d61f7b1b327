"""A world that can make threats (issue 25, part 3): a non-reactive agent keeps its scripted profile, a reaction
time brakes late and hard, a step-out can be timed to the ego; and the threat suite's scenes really hold the
safety-critical instances they claim, by the criticality model on their ground truth (mmbev.sim.threats)."""
import numpy as np
import pytest

from mmbev.config.schema import load_config
from mmbev.sim.motion import AgentSpec, ResolvedManeuver, simulate
from mmbev.sim.scenario import ScenarioError, Scenario, load_scenario
from mmbev.sim.threats import THREAT_SCENARIOS, census
from mmbev.sim.world import World

CAR = np.array([1.9, 4.6, 1.7])


def _ego_and_stopped_car(at_m=60.0, **ego):
    return [AgentSpec("car", CAR, 0.0, 0.0, 0.0, 12.0, "idm", desired_speed=12.0, **ego),
            AgentSpec("car", CAR, at_m, 0.0, 0.0, 0.0, "static")]


def test_a_non_reactive_ego_keeps_its_speed_where_a_reactive_one_brakes():
    reactive = simulate(_ego_and_stopped_car(), 10.0)
    blind = simulate(_ego_and_stopped_car(reactive=False), 6.0)
    assert reactive.speed[-1, 0] < 1.0 and reactive.x[-1, 0] < 60.0 - CAR[1]  # stopped short of it
    np.testing.assert_allclose(blind.speed[:, 0], 12.0, atol=1e-6)  # drove on through it, as a logged ego does
    assert blind.x[-1, 0] > 70.0


def test_a_reaction_time_brakes_later_and_harder():
    def first_brake(tr):
        k = int(np.argmax(tr.accel[:, 0] < -1.0))
        return tr.t_s[k], float(tr.accel[:, 0].min())
    t0, a0 = first_brake(simulate(_ego_and_stopped_car(150.0), 16.0))
    t1, a1 = first_brake(simulate(_ego_and_stopped_car(150.0, reaction_s=1.2), 16.0))
    assert t0 > 3.0  # it saw the car from afar
    assert t1 >= t0 + 0.5 and a1 < a0 - 3.0  # late, and hard (-8.9 against -2.1 m/s^2)


def test_a_step_out_timed_to_the_ego_starts_when_it_comes_close():
    ped = AgentSpec("pedestrian", np.array([0.6, 0.6, 1.7]), 50.0, -6.0, np.pi / 2, 0.0, "free", desired_speed=2.0,
                    stop_after_m=12.0, maneuvers=[ResolvedManeuver("accel", float("inf"), accel_mps2=1.5,
                                                                   until_speed_mps=2.0, ego_within_m=30.0)])
    tr = simulate([AgentSpec("car", CAR, 0.0, 0.0, 0.0, 10.0, "idm", desired_speed=10.0, reactive=False), ped], 6.0)
    k = int(np.argmax(tr.speed[:, 1] > 0.01))
    gap = np.hypot(tr.x[k, 1] - tr.x[k, 0], tr.y[k, 1] - tr.y[k, 0])
    assert 29.0 <= gap <= 30.5 and tr.speed[-1, 1] > 1.5


def test_the_new_scenario_fields_are_validated():
    base = load_scenario("threat-stepout").model_dump(by_alias=True)
    bad = dict(base, ego=dict(base["ego"], reaction_s=9.0))
    with pytest.raises(ValueError, match="reaction_s"):
        Scenario.model_validate(bad)
    with pytest.raises(ValueError):
        Scenario.model_validate(dict(base, ego=dict(base["ego"], reactive="sometimes")))


@pytest.fixture(scope="module")
def suite():
    cfg = load_config(environ={})
    return {name: [census(World(name, seed), cfg) for seed in (0, 1, 2)] for name in THREAT_SCENARIOS}


@pytest.mark.parametrize("name", THREAT_SCENARIOS)
def test_each_threat_scene_holds_the_threats_it_claims(suite, name):
    assert load_scenario(name).ego.reactive is False  # a logged drive's ego: it never reacts to the threats
    for c in suite[name]:
        assert c.safety_total >= 3 and c.threats >= 2, c.as_dict()  # two threats or more, several keyframes


def test_the_threat_suite_holds_enough_threats_across_the_classes(suite):
    total = sum(c.safety_total for cs in suite.values() for c in cs)
    classes = {k for cs in suite.values() for c in cs for k in c.safety}
    assert total >= 90, total  # the suite's bench plays these 12 scenes: well over 60 safety-critical instances
    assert {"pedestrian", "bicycle", "car", "motorcycle"} <= classes
