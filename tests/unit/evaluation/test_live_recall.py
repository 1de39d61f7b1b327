"""Live recall per criticality bucket: the scored set, matching and buckets of one frame."""
import numpy as np

from mmbev.config.schema import load_config
from mmbev.evaluation.live import score_frame
from mmbev.core.sensors import Box3D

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


def _ego(stamp_ns, x=0.0, vx=0.0):
    from mmbev.core.sensors import EgoPose, EgoState
    return EgoState(stamp_ns, EgoPose(stamp_ns, np.array([x, 0.0, 0.0]), np.array(IDENTITY_Q)),
                    np.array([vx, 0.0, 0.0]), vx, 0.0, 0.0)


def test_live_scorer_scores_what_was_published_by_the_keyframe_instant():
    from mmbev.evaluation.publications import Publication
    from mmbev.evaluation.live import LiveScorer
    from mmbev.core.sensors import GroundTruth
    cfg = load_config(environ={})
    scorer = LiveScorer(cfg, settle_s=0.3)
    s = 1_000_000_000  # sensor stamps (ns); wall instants below are their own clock
    for k in range(30):
        scorer.add_ego(_ego(k * 50_000_000))
    # a car 8 m ahead driving away at 5 m/s: the truth at stamp 1.0 s has it at x = 13
    truth = GroundTruth(s, [_box("car", 13.0, 0.0, vx=5.0)], sample_index=0, sample_token="kf0")
    # full frame of stamp 0.0 s (car at x = 8, v = 5): published at wall 1.5 s, after the keyframe instant (1.2 s)
    scorer.add_publication("full", Publication(0, 1_500_000_000, (_box("car", 8.0, 0.0, vx=5.0),)))
    scorer.add_truth(truth, 1_200_000_000)
    assert scorer.due(1_400_000_000) == []  # not settled yet
    [(t, objects, matched, coverage)] = scorer.due(1_600_000_000)
    assert t is truth and objects["all"] == 1 and matched["all"] == 0  # nothing had been published by 1.2 s
    # now an older full frame published in time: carried by v*dt (1 s * 5 m/s) onto the truth, it matches
    scorer.add_publication("full", Publication(0, 1_100_000_000, (_box("car", 8.0, 0.0, vx=5.0),)))
    scorer.add_truth(truth, 1_200_000_000)
    [(_, objects, matched, _)] = scorer.due(2_000_000_000)
    assert matched["all"] == 1
    # without its carry (no velocity) the 5 m gap is beyond the match distance
    scorer2 = LiveScorer(cfg)
    for k in range(30):
        scorer2.add_ego(_ego(k * 50_000_000))
    scorer2.add_publication("full", Publication(0, 1_100_000_000, (_box("car", 8.0, 0.0),)))
    scorer2.add_truth(truth, 1_200_000_000)
    assert scorer2.due(2_000_000_000)[0][2]["all"] == 0


def test_live_scorer_merges_the_mandatory_lane_and_skips_truth_without_ego():
    from mmbev.evaluation.publications import Publication
    from mmbev.evaluation.live import LiveScorer
    from mmbev.core.sensors import GroundTruth
    cfg = load_config(environ={})
    scorer = LiveScorer(cfg)
    truth = GroundTruth(1_000_000_000, [_box("car", 8.0, 0.0), _box("car", 0.0, 25.0)], 0, "kf0")
    scorer.add_truth(truth, 1_000_000_000)
    assert scorer.due(2_000_000_000) == [] and scorer.skipped["no_ego"] == 1
    for k in range(30):
        scorer.add_ego(_ego(k * 50_000_000))
    scorer.add_publication("full", Publication(500_000_000, 900_000_000, (_box("car", 0.0, 25.0),)))
    scorer.add_publication("mandatory", Publication(950_000_000, 990_000_000, (_box("car", 8.0, 0.0),)))
    scorer.add_truth(truth, 1_000_000_000)
    [(_, objects, matched, coverage)] = scorer.due(2_000_000_000)
    assert objects["all"] == 2 and matched["all"] == 2
    assert objects["mandatory"] == matched["mandatory"] == 1
