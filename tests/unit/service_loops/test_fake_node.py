"""Every service's main takes `node=`: a test runs the real loop on a fake node, no Zenoh, no processes. Here the
LiDAR encoder (classical detector, so no model loads) encodes one bundle the fake serves and publishes it."""
import argparse
import time

import numpy as np

from mmbev.core.sensors import load_rig, rig_to_dict
from mmbev.transport import messages


class FakeSubscriber:
    def __init__(self, topic, items):
        self.topic, self.items = topic, list(items)
        self.received = self.skipped = 0
        self.decode_errors, self.alive, self.valid = {}, True, True
        self.last_header, self.last_arrival_wall_ns = None, None

    def recv(self, timeout=0.0):
        return self.poll()

    def poll(self):
        if not self.items:
            return None
        self.received += 1
        msg = self.items.pop(0)
        self.last_header, self.last_arrival_wall_ns = {"m": getattr(msg, "meta", {})}, time.time_ns()
        return msg


class FakePublisher:
    def __init__(self):
        self.sent, self.published = [], 0

    def put(self, msg):
        self.sent.append(msg)
        self.published += 1


class FakeNode:
    """What the services use of runtime.Node; stops once every input was served and a few turns passed."""

    def __init__(self, service, inputs, latest):
        self.service, self.inputs, self.latest = service, inputs, latest
        self.pubs, self.subs, self.announced, self.turns = {}, [], False, 0

    def subscriber(self, topic, mode=None, **kwargs):
        self.subs.append(FakeSubscriber(topic, self.inputs.get(topic.name, [])))
        return self.subs[-1]

    def publisher(self, topic, mode=None):
        return self.pubs.setdefault(topic.name, FakePublisher())

    def get_latest(self, topic, timeout=1.0, decoder=None):
        return self.latest.get(topic.name)

    def announce(self):
        self.announced = True

    def ok(self):
        self.turns += 1
        return any(s.items for s in self.subs) or self.turns < 30

    def wait(self, timeout):
        return not self.ok()


def test_the_lidar_encoder_loop_runs_on_an_injected_node(monkeypatch):
    from services.lidar_encoder.main import main
    monkeypatch.setenv("MMBEV_DETECTOR__KIND", "classical")
    monkeypatch.setenv("MMBEV_LANE__OPTIONAL_NICE", "0")  # the test process keeps its priority
    rng = np.random.default_rng(0)
    car = rng.uniform([9.0, -1.0, 0.3, 0, 0], [13.0, 1.0, 1.5, 1, 0], (400, 5)).astype(np.float32)
    bundle = messages.Message("bundle", 1_000, "0", {"points": car},
                              {"frame": 0, "exposure_wall_ns": time.time_ns(), "t": [0.0, 0.0, 0.0],
                               "q": [1.0, 0.0, 0.0, 0.0], "stage_s": {}, "walls": {}}, valid=False)
    bundle.meta["invalid_inputs"] = ["sync: the LiDAR sweep was marked invalid"]
    calib = messages.Message("calibration", 1, "ego", meta={"rig": rig_to_dict(load_rig())})
    node = FakeNode("lidar_encoder", {"bundle": [bundle]}, {"calibration": calib})
    args = argparse.Namespace(config=None, profile=None, mode=None, robot=None)
    assert main(args, node=node) == 0
    assert node.announced
    (out,) = node.pubs["feature/lidar"].sent
    assert out.message_type == "lidar_features" and out.meta["frame"] == 0 and out.meta["lidar_points"] == 400
    assert messages.boxes_from_message(out), "the proposer found no box in a dense cluster"
    assert out.valid is False and out.meta["invalid_inputs"] == ["sync: the LiDAR sweep was marked invalid"]


def test_a_stage_waiting_for_the_calibration_asks_about_once_a_second_not_in_a_busy_loop():
    """With no queryable on the key, zenoh answers "no reply" at once: the wait between asks is what keeps every
    stage from spinning on queries (0.2-0.3 of a core each) while the hot spares load."""
    from mmbev.mesh import servicekit

    class Unanswered:
        def __init__(self):
            self.asked, self.waited, self.t_end = 0, 0.0, time.monotonic() + 0.5

        def get_latest(self, topic, timeout=1.0, decoder=None):
            self.asked += 1
            return None  # nobody holds the calibration yet: an immediate empty answer

        def ok(self):
            return time.monotonic() < self.t_end

        def wait(self, timeout):
            self.waited += timeout
            time.sleep(min(timeout, max(0.0, self.t_end - time.monotonic())))
            return not self.ok()

    node = Unanswered()
    assert servicekit.wait_for_rig(node) is None
    assert node.asked <= 2 and node.waited >= 0.9 * servicekit.RIG_RETRY_S


def test_the_coordinator_loop_plans_the_next_frame_from_detections_on_an_injected_node(monkeypatch):
    """ego state and detections in, the frame's criticality and the next frame's plan out: a standing car 8 m ahead of
    an ego at 10 m/s is geometry- and safety-critical, and the plan puts a mandatory LiDAR ROI on it."""
    from mmbev.core.sensors import Box3D, EgoPose, EgoState
    from services.coordinator.main import main
    monkeypatch.setenv("MMBEV_LANE__OPTIONAL_NICE", "0")  # the test process keeps its priority
    now = time.time_ns()
    car = Box3D("car", np.array([8.0, 0.0, 0.8]), np.array([1.9, 4.5, 1.6]), 0.0, np.zeros(2), score=0.9, track_id=1)
    det = messages.Detections(1_000_000_000, [car], "global",
                              {"frame": 0, "exposure_wall_ns": now, "t": [0.0, 0.0, 0.0], "q": [1.0, 0.0, 0.0, 0.0],
                               "stage_s": {}, "walls": {}, "output_wall_ns": now})
    ego = EgoState(990_000_000, EgoPose(990_000_000, np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])),
                   np.array([10.0, 0.0, 0.0]), 10.0, 0.0, 0.0)
    calib = messages.Message("calibration", 1, "ego", meta={"rig": rig_to_dict(load_rig())})
    node = FakeNode("coordinator", {"sensor/ego": [ego], "detections": [det]}, {"calibration": calib})
    args = argparse.Namespace(config=None, profile=None, mode=None, robot=None)
    assert main(args, node=node) == 0
    (crit,) = node.pubs["criticality"].sent
    assert crit.meta["frame"] == 0 and crit.meta["objects"] == 1 and crit.meta["inputs_valid"], crit.meta
    # standing car, ego at 10 m/s: in the braking cone and about 0.6 s from contact
    assert crit.meta["geometry"] == crit.meta["safety"] == crit.meta["mandatory"] == 1, crit.meta
    assert 0 < crit.meta["min_ttc_s"] < 1.0 and crit.meta["ego_speed_mps"] == 10.0
    (plan,) = node.pubs["plan"].sent
    assert plan.meta["source_frame"] == 0
    assert any(plan.meta["lidar_roi_mandatory"]), plan.meta
