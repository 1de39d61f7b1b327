"""Offline evaluation pieces: ego-frame detections to nuScenes results (global frame), and recall by bucket,
class and range over frames."""
import numpy as np
import pytest

from mmbev.core.classes import CLASS_INDEX
from mmbev.config.schema import load_config
from mmbev.core.geometry import quat_to_yaw, yaw_to_quat
from mmbev.training.evaluate import ego_boxes_to_results, score_frames
from mmbev.core.sensors import EgoPose, EgoState


def pose(x, y, yaw):
    return EgoPose(stamp_ns=0, translation=np.array([x, y, 0.0]), rotation=yaw_to_quat(yaw))


def test_results_are_in_the_global_frame():
    box = np.array([[2.0, 0.0, 1.0, 1.8, 4.5, 1.6, 0.0, 1.0, 0.0]])
    res = ego_boxes_to_results(box, np.array([0.7]), np.array([CLASS_INDEX["car"]]), pose(10, 5, np.pi / 2), "tok")
    (r,) = res
    assert np.allclose(r["translation"], [10, 7, 1])
    assert np.isclose(quat_to_yaw(r["rotation"]), np.pi / 2)
    assert np.allclose(r["velocity"], [0, 1], atol=1e-9)
    assert r["size"] == [1.8, 4.5, 1.6] and r["detection_name"] == "car" and r["sample_token"] == "tok"
    assert r["attribute_name"] == "vehicle.moving"
    still = ego_boxes_to_results(box * [1, 1, 1, 1, 1, 1, 1, 0, 0], np.array([0.7]), np.array([0]), pose(0, 0, 0), "t")
    assert still[0]["attribute_name"] == "vehicle.parked"


def frame(boxes, labels, speed=10.0, scenario="urban"):
    state = EgoState(stamp_ns=0, pose=pose(0, 0, 0), velocity=np.array([speed, 0, 0]), speed=speed, yaw_rate=0.0,
                     acceleration=0.0)
    return {"scenario": scenario, "sample": {"boxes": np.asarray(boxes, float), "labels": np.asarray(labels)},
            "ego_state": state}


def test_recall_by_bucket_class_and_range():
    cfg = load_config()
    car, ped = CLASS_INDEX["car"], CLASS_INDEX["pedestrian"]
    gt = [[10, 0, 1, 1.8, 4.5, 1.6, 0, 0, 0],  # ahead, 10 m: geometry-critical at 10 m/s
          [25, 8, 1, 0.6, 0.7, 1.7, 0, 0, 0],  # pedestrian 26 m to the side
          [-42, 3, 1, 1.8, 4.5, 1.6, 0, 0, 0],  # car behind, 42 m
          [70, 0, 1, 1.8, 4.5, 1.6, 0, 0, 0]]  # beyond 50 m: not scored
    f = frame(gt, [car, ped, car, car])
    dets = (np.array([[10.5, 0.3, 1, 2, 4, 1.5, 0, 0, 0], [25, 8, 1, 1, 1, 1, 0, 0, 0], [-30, 0, 1, 2, 4, 1, 0, 0, 0]]),
            np.array([0.9, 0.5, 0.4]), np.array([car, car, car]))  # the pedestrian is found as a car: a miss
    rep = score_frames([f], [dets], cfg)
    assert rep["buckets"]["all"] == {"recall": 1 / 3, "matched": 1, "objects": 3}
    assert rep["buckets"]["geometry_critical"]["objects"] == 1 and rep["buckets"]["geometry_critical"]["recall"] == 1
    assert rep["per_class"]["pedestrian"]["recall"] == 0 and rep["per_class"]["car"]["recall"] == 0.5
    assert rep["per_range"]["0-20m"]["recall"] == 1 and rep["per_range"]["20-35m"]["recall"] == 0
    assert rep["per_range"]["35-50m"] == {"recall": 0.0, "matched": 0, "objects": 1}
    assert rep["precision"]["precision"] == pytest.approx(1 / 3)
    empty = score_frames([f], [(np.zeros((0, 9)), np.zeros(0), np.zeros(0, np.int64))], cfg)
    assert empty["buckets"]["all"]["recall"] == 0 and empty["precision"]["precision"] is None
