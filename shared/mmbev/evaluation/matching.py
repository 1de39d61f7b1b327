"""Bucketed recall: a ground-truth box counts as found when a prediction of the same class has its BEV centre
within eval.match_distance_m; predictions are taken greedily by score, each GT box matched at most once, per
sample. Buckets: all, geometry-critical, safety-critical, mandatory and optional (= not mandatory)."""
from __future__ import annotations

from typing import Mapping, Optional, Sequence

import numpy as np

from mmbev.core.classes import CLASSES
from mmbev.config.schema import Config
from mmbev.coordinator.criticality import BUCKETS
from mmbev.evaluation.dataset import EgoPoseIndex, sample_objects

def match_greedy(gt_xy: np.ndarray, gt_classes: Sequence[str], pred_xy: np.ndarray, pred_classes: Sequence[str],
                 pred_scores: np.ndarray, max_distance_m: float) -> np.ndarray:
    """Bool (N_gt,): matched by some prediction. Predictions in descending score each take the nearest unmatched
    GT box of their class within max_distance_m (BEV centre distance)."""
    return match_greedy_pairs(gt_xy, gt_classes, pred_xy, pred_classes, pred_scores, max_distance_m)[0]


def match_greedy_pairs(gt_xy: np.ndarray, gt_classes: Sequence[str], pred_xy: np.ndarray,
                       pred_classes: Sequence[str], pred_scores: np.ndarray,
                       max_distance_m: float) -> tuple[np.ndarray, np.ndarray]:
    """match_greedy's rule, both sides: (GT matched (N_gt,), prediction matched a GT (N_pred,)); an unmatched
    prediction is a false positive."""
    matched = np.zeros(len(gt_classes), dtype=bool)
    used = np.zeros(len(pred_classes), dtype=bool)
    if len(gt_classes) == 0 or len(pred_classes) == 0:
        return matched, used
    gt_cls = np.asarray(list(gt_classes), dtype=object)
    order = np.argsort(-np.asarray(pred_scores, dtype=float), kind="stable")
    for j in order:
        candidates = (gt_cls == pred_classes[j]) & ~matched
        if not candidates.any():
            continue
        dist = np.hypot(gt_xy[:, 0] - pred_xy[j, 0], gt_xy[:, 1] - pred_xy[j, 1])
        dist[~candidates] = np.inf
        best = int(np.argmin(dist))
        if dist[best] <= max_distance_m:
            matched[best] = used[j] = True
    return matched, used


def _bucket_summary(matched: np.ndarray, in_bucket: np.ndarray) -> dict:
    total = int(in_bucket.sum())
    found = int((matched & in_bucket).sum())
    return {"recall": (found / total) if total else None, "matched": found, "objects": total}


def bucketed_recall(nusc, sample_tokens: Sequence[str], results: Mapping, cfg: Config,
                    velocity_sidecar: Optional[Mapping] = None, ego_index: Optional[EgoPoseIndex] = None) -> dict:
    """Recall of the ground truth per criticality bucket over the given samples.

    Scored GT: the ten classes, BEV range <= eval.max_range_m, and at least one lidar/radar point (boxes the
    devkit would drop as unobservable are not counted against a detector here either)."""
    ego_index = ego_index or EgoPoseIndex(nusc)
    matched_all, masks = [], {b: [] for b in BUCKETS}
    per_class_names: list = []
    excluded = {"beyond_max_range": 0, "no_points": 0}
    no_ego_velocity = 0
    for token in sample_tokens:
        objs = sample_objects(nusc, token, ego_index, velocity_sidecar)
        no_ego_velocity += 0 if objs.ego.velocity_known else 1
        crit = objs.criticality(cfg.criticality)
        in_range = objs.ranges_m <= cfg.eval.max_range_m
        has_points = objs.num_points > 0
        excluded["beyond_max_range"] += int((~in_range).sum())
        excluded["no_points"] += int((in_range & ~has_points).sum())
        scored = in_range & has_points
        boxes = results.get(token, [])
        pred_xy = np.array([b["translation"][:2] for b in boxes], dtype=float).reshape(-1, 2)
        pred_cls = [b["detection_name"] for b in boxes]
        pred_scores = np.array([b["detection_score"] for b in boxes], dtype=float)
        gt_cls = [c for c, keep in zip(objs.class_names, scored) if keep]
        # The global and the ego frame differ by a rigid motion, so BEV distances agree up to the ego pose's
        # small roll/pitch; matching in the global frame is what the results are written in.
        matched = match_greedy(objs.centers_global[scored, :2], gt_cls, pred_xy, pred_cls, pred_scores,
                               cfg.eval.match_distance_m)
        matched_all.append(matched)
        masks["all"].append(np.ones(matched.shape[0], dtype=bool))
        masks["geometry_critical"].append(crit.geometry_critical[scored])
        masks["safety_critical"].append(crit.safety_critical[scored])
        masks["mandatory"].append(crit.mandatory[scored])
        masks["optional"].append(crit.optional[scored])
        per_class_names.extend(gt_cls)
    matched = np.concatenate(matched_all) if matched_all else np.zeros(0, dtype=bool)
    buckets = {b: _bucket_summary(matched, np.concatenate(m) if m else np.zeros(0, dtype=bool))
               for b, m in masks.items()}
    names = np.asarray(per_class_names, dtype=object)
    per_class = {c: _bucket_summary(matched, names == c) for c in CLASSES if np.any(names == c)}
    return {"buckets": buckets, "per_class": per_class, "excluded": excluded,
            "samples": len(sample_tokens), "samples_without_ego_velocity": no_ego_velocity,
            "match_distance_m": cfg.eval.match_distance_m, "max_range_m": cfg.eval.max_range_m}
