"""Recall per criticality bucket against ground truth, cheap enough for the coordinator to run on every keyframe.

score_frame scores one set of boxes against the truth of one sweep. LiveScorer is what the coordinator's recall
metrics count: at each ground-truth keyframe's exposure instant, the newest full frame and the newest mandatory set
the mesh had *published by then* (evaluation.publications.live_detections: moved by v*dt to the keyframe's stamp, merged), so
the metric is what a planner had at that instant, whatever frames freshest-wins skipped.

Pure (numpy): the same greedy centre-distance matching (evaluation.matching.match_greedy), the same scored set (the ten
classes within eval.max_range_m of the ego, at least one LiDAR point where the source counts them), and the
criticality of the *true* objects from their true velocities relative to the ego (DESIGN section 1).
"""
from __future__ import annotations

from collections import deque
from typing import Sequence

import numpy as np

from mmbev.config.schema import Config
from mmbev.coordinator.criticality import BUCKETS, classify
from mmbev.evaluation.publications import Publication, live_detections
from mmbev.evaluation.matching import match_greedy
from mmbev.core.geometry import quat_to_rotmat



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


def publication_of(det, arrival_wall_ns: int) -> Publication:
    """A published Detections message as live scoring sees it: its sensor stamp, the wall instant its publisher
    stamped (meta output_wall_ns; else arrival_wall_ns, when it arrived here), its boxes."""
    wall = det.meta.get("output_wall_ns")
    return Publication(int(det.stamp_ns), int(wall) if isinstance(wall, int) else int(arrival_wall_ns),
                       tuple(det.boxes))


class LiveScorer:
    """Scores ground-truth keyframes against what the mesh had published by each one's exposure instant.

    Feed it publications (full frames, mandatory sets: stamp, wall instant out, global boxes), ego states and
    truths with their exposure instant; due(now) scores every truth whose instant is settle_s in the past (so
    what was published just before it has arrived). Keeps history_s of each stream; pure and clock-free.
    """

    def __init__(self, cfg: Config, settle_s: float = 0.3, history_s: float = 4.0, ego_tolerance_s: float = 0.1):
        self.cfg = cfg
        self.settle_ns = int(settle_s * 1e9)
        self.history_ns = int(max(history_s, cfg.eval.live_max_age_s + settle_s + 0.5) * 1e9)
        self.ego_tolerance_ns = int(ego_tolerance_s * 1e9)
        self.pubs = {"full": deque(), "mandatory": deque()}
        self.egos: deque = deque()
        self.truths: list = []  # (instant_wall_ns, GroundTruth)
        self.skipped = {"no_ego": 0}
        self.totals = {b: [0, 0] for b in BUCKETS}  # every truth scored so far: {bucket: [scored, matched]}

    def add_publication(self, kind: str, pub: Publication) -> None:
        q = self.pubs[kind]
        q.append(pub)
        while q and pub.output_wall_ns - q[0].output_wall_ns > self.history_ns:
            q.popleft()

    def add_ego(self, ego) -> None:
        self.egos.append(ego)
        while self.egos and ego.stamp_ns - self.egos[0].stamp_ns > self.history_ns:
            self.egos.popleft()

    def add_truth(self, truth, instant_wall_ns: int) -> None:
        self.truths.append((int(instant_wall_ns), truth))
        if len(self.truths) > 64:  # nothing calls due(): keep the newest only
            del self.truths[0]

    def feed(self, now_wall_ns: int, det, lane_outputs, egos, truths):
        """One turn's arrivals (now_wall_ns: their arrival, for a record without output_wall_ns): the full frame
        just received (or None), the mandatory set outputs, ego states, and (ground truth, exposure wall ns)
        pairs. Returns the newest ego state among them (None: none arrived)."""
        if det is not None:
            self.add_publication("full", publication_of(det, now_wall_ns))
        for m in lane_outputs:
            if m.meta.get("lane") == "mandatory":  # the mandatory lane's outputs (as mmbev up scores them)
                self.add_publication("mandatory", publication_of(m, now_wall_ns))
        newest = None
        for e in egos:
            self.add_ego(e)
            newest = e
        for truth, instant in truths:
            self.add_truth(truth, instant)
        return newest

    def _ego_at(self, stamp_ns: int):
        best = min(self.egos, key=lambda e: abs(e.stamp_ns - stamp_ns), default=None)
        return best if best is not None and abs(best.stamp_ns - stamp_ns) <= self.ego_tolerance_ns else None

    def due(self, now_wall_ns: int) -> list:
        """[(truth, {bucket: scored}, {bucket: matched}, coverage)] for the truths now due, oldest first."""
        ready = [t for t in self.truths if t[0] + self.settle_ns <= now_wall_ns]
        self.truths = [t for t in self.truths if t[0] + self.settle_ns > now_wall_ns]
        out = []
        for instant, truth in sorted(ready, key=lambda t: t[0]):
            ego = self._ego_at(truth.stamp_ns)
            if ego is None:
                self.skipped["no_ego"] += 1
                continue
            key = truth.sample_token or str(truth.stamp_ns)
            boxes, coverage = live_detections([(key, truth.stamp_ns, instant)], list(self.pubs["full"]),
                                              list(self.pubs["mandatory"]), self.cfg.eval.live_max_age_s)
            objects, matched = score_frame(truth.boxes, boxes[key], ego.pose.translation, ego.pose.rotation,
                                           ego.velocity, ego.speed, self.cfg)
            for b in BUCKETS:
                self.totals[b][0] += objects[b]
                self.totals[b][1] += matched[b]
            out.append((truth, objects, matched, coverage))
        return out
