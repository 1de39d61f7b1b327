"""Recall per criticality bucket of one frame's detections against the ground truth of the same sweep — the live
counterpart of evaluation.bucketed_recall, cheap enough for the coordinator to run on every truth-bearing frame.

Pure (numpy): the same greedy centre-distance matching (evaluation.match_greedy), the same scored set (the ten
classes within eval.max_range_m of the ego, at least one LiDAR point where the source counts them), and the
criticality of the *true* objects from their true velocities relative to the ego (DESIGN section 1).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from .config import Config
from .criticality import classify
from .evaluation import match_greedy
from .geometry import quat_to_rotmat

BUCKETS = ("all", "geometry_critical", "safety_critical", "mandatory", "optional")


def score_frame(truth_boxes: Sequence, detected_boxes: Sequence, ego_t, ego_q, ego_velocity_global,
                ego_speed_mps: float, cfg: Config) -> tuple[dict, dict]:
    """({bucket: scored truth objects}, {bucket: of those, matched by a detection}); boxes in the global frame."""
    objects = {b: 0 for b in BUCKETS}
    matched = {b: 0 for b in BUCKETS}
    if not truth_boxes:
        return objects, matched
    r = quat_to_rotmat(ego_q)
    centers = np.array([b.center for b in truth_boxes], dtype=float).reshape(-1, 3)
    pos = ((centers - np.asarray(ego_t, dtype=float)) @ r)[:, :2]
    v_obj = np.array([np.nan_to_num(np.asarray(b.velocity, dtype=float)) for b in truth_boxes]).reshape(-1, 2)
    v_ego = np.asarray(ego_velocity_global, dtype=float).reshape(-1)[:2]
    v_rel = (np.column_stack([v_obj - v_ego, np.zeros(len(truth_boxes))]) @ r)[:, :2]
    names = [b.class_name for b in truth_boxes]
    scored = (np.hypot(pos[:, 0], pos[:, 1]) <= cfg.eval.max_range_m) & \
        np.array([b.num_lidar_pts != 0 for b in truth_boxes])  # -1: the source did not count points
    if not scored.any():
        return objects, matched
    crit = classify(pos[scored], v_rel[scored], [n for n, s in zip(names, scored) if s], max(ego_speed_mps, 0.0),
                    cfg.criticality)
    pred_xy = np.array([b.center[:2] for b in detected_boxes], dtype=float).reshape(-1, 2)
    hit = match_greedy(centers[scored, :2], [n for n, s in zip(names, scored) if s], pred_xy,
                       [b.class_name for b in detected_boxes], np.array([b.score for b in detected_boxes]),
                       cfg.eval.match_distance_m)
    masks = {"all": np.ones(hit.shape, dtype=bool), "geometry_critical": crit.geometry_critical,
             "safety_critical": crit.safety_critical, "mandatory": crit.mandatory, "optional": crit.optional}
    for bucket, mask in masks.items():
        objects[bucket] = int(mask.sum())
        matched[bucket] = int((mask & hit).sum())
    return objects, matched
