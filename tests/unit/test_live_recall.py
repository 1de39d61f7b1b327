"""Live recall per criticality bucket: the scored set, matching and buckets of one frame."""
import numpy as np

from mmbev.config import load_config
from mmbev.live_recall import score_frame
from mmbev.sensors import Box3D

IDENTITY_Q = [1.0, 0.0, 0.0, 0.0]


def _box(cls, x, y, vx=0.0, pts=10, score=0.9):
    return Box3D(cls, np.array([x, y, 0.8]), np.array([2.0, 4.5, 1.6]), 0.0, np.array([vx, 0.0]),
                 num_lidar_pts=pts, score=score)


def test_buckets_count_scored_truth_and_matches():
    cfg = load_config(environ={})
    ego_t = [100.0, 50.0, 0.0]
    truth = [_box("car", 108, 50),            # ahead inside the braking cone: mandatory
             _box("pedestrian", 100, 80),     # 30 m to the left: optional
             _box("car", 100, 200),           # beyond eval.max_range_m: not scored
             _box("truck", 90, 50, pts=0)]    # no LiDAR points: not scored
    detected = [_box("car", 108.5, 50.3), _box("car", 100, 80)]  # the second has the wrong class
    objects, matched = score_frame(truth, detected, ego_t, IDENTITY_Q, [5.0, 0, 0], 5.0, cfg)
    assert objects["all"] == 2 and matched["all"] == 1
    assert objects["mandatory"] == 1 and matched["mandatory"] == 1
    assert objects["optional"] == 1 and matched["optional"] == 0
    assert objects["mandatory"] + objects["optional"] == objects["all"]


def test_no_truth_or_no_detections():
    cfg = load_config(environ={})
    assert score_frame([], [_box("car", 1, 1)], [0, 0, 0], IDENTITY_Q, [0, 0, 0], 0.0, cfg)[0]["all"] == 0
    objects, matched = score_frame([_box("car", 5, 0)], [], [0, 0, 0], IDENTITY_Q, [0, 0, 0], 0.0, cfg)
    assert objects["all"] == 1 and matched["all"] == 0
