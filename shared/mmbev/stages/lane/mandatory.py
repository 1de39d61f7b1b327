"""The mandatory lane (DESIGN section 3): the mandatory region decoded on its own, at sensor rate, beside the full
frame — so an optional full frame in progress never delays the objects the ego may hit.

Each step takes the newest LiDAR sweep alone (no multi-sweep aggregation: nothing to wait for, no motion smear) and
its ego pose, and decodes only the mandatory region of that instant:
- the braking cone for the ego's speed (mmbev.coordinator.roi.braking_cone_rois, padded by roi.cone_margin_m), which holds
  whatever is geometry-critical now, cached or not;
- every object of the newest full-frame detections (and of the lane's own tracks) that is mandatory once moved by
  v*dt to this sweep: geometry-critical or under its TTC threshold (mmbev.coordinator.criticality.classify), as its swept BEV box
  padded by roi.lidar_margin_m — so a car closing from 60 m at 25 m/s stays covered.
- the threat corridor (mmbev.coordinator.roi.threat_corridor_rois, criticality.corridor_*): wherever a road user
  at its group's plausible speeds could come within R_coll of the ego within its tau -- from the ego speed and
  the thresholds alone, so a pedestrian stepping out between parked cars or a car cutting in is decoded (and
  tracked, at 10 Hz) before any full frame has seen it.
The LiDAR-only model's branch runs on those windows' spans only (Detector.lidar_features_spans), the fuser + BEV
backbone + heads on the windows (SparseDecoder), and the boxes whose centre lies in the mandatory region leave,
with the lower mandatory score threshold, and so do the corridor's boxes that are mandatory by their own motion
(the lane's tracked velocity; until a track has MOTION_MIN_OBSERVATIONS observations, 0.2 s, its motion is not
known and it counts as standing still -- unless it continues a fresh full-frame track, whose velocity it takes). Velocities come from the lane's own tracker (one sweep carries no motion; two give a
line), seeded with the full frame's tracked velocity of the object a box continues while that full frame is fresh
(PRIOR_MAX_AGE_S). Track ids: a box that continues a
full-frame object (the same gate) carries that object's track id (Box3D.track_id: the fusion head's tracker, so the
mandatory set and the full frame name one object alike); a box the full frame does not hold (yet) carries -1, and its
instance_id is the lane's own track ("track-<n>" of the lane's tracker, a namespace of its own).

Pure: numpy + the detector; the service (services/mandatory_lane) wires it to Zenoh.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Optional, Sequence

import numpy as np

from mmbev.coordinator.criticality import classify
from mmbev.core.geometry import boxes_to_global, make_transform, quat_to_rotmat
from mmbev.coordinator.roi import (ObjectCache, braking_cone_rois, points_in_lidar_rois, roi_windows, swept_bev_rois,
                                   threat_corridor_rois, to_target_ego)
from mmbev.stages.fusion.tracking import Tracker

# Points of a single sweep carry dt = 0 (the model's fifth point feature: time before the frame's newest sweep).
SINGLE_SWEEP_DT = 0.0
# A lane box continues a cached full-frame object (and takes its velocity as the tracker's prior) within this
# distance of the object's extrapolated centre, same class.
PRIOR_GATE_M = 2.5
# A full frame older than this gives no velocity priors (its velocities are of another instant; the lane's own
# 10 Hz history is fresher).
PRIOR_MAX_AGE_S = 0.6
# A lane track's own velocity makes it mandatory (beside the region) from this many observations on: two sweeps 0.1 s
# apart turn the detector's centre jitter (~0.3 m) into ~4 m/s, so a car standing beside the path reads as one
# stepping towards it; three (0.2 s) halve that. A box continuing a fresh full-frame track has its prior at once.
MOTION_MIN_OBSERVATIONS = 3


@dataclass
class LaneResult:
    boxes: list  # Box3D, global frame, tracked velocities, mandatory region only
    rois: np.ndarray  # (M, 5) the mandatory region (ego frame of the sweep): cone pieces, then objects
    windows: list  # BEV cell windows decoded
    fraction: float  # share of the BEV grid the decode computed
    mandatory_objects: int  # cached objects mandatory at this instant (besides the cone)
    stage_s: dict = field(default_factory=dict)  # lane_lidar, lane_decode, lane_total
    corridor: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))  # (K, 5) the threat corridor decoded
    first_seen_ns: dict = field(default_factory=dict)  # {instance_id: the lane's first observation} of the boxes


def sweep_points_ego(points_sensor: np.ndarray, sensor_to_ego: np.ndarray) -> np.ndarray:
    """(N, >=4) sensor-frame sweep (x, y, z, intensity, ...) -> (N, 5) ego-frame model input (x, y, z, intensity,
    dt = 0)."""
    pts = np.asarray(points_sensor, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] < 4:
        raise ValueError(f"sweep points must be (N, >=4), got {pts.shape}")
    rot = np.asarray(sensor_to_ego, dtype=np.float32)
    xyz = pts[:, :3] @ rot[:3, :3].T + rot[:3, 3]
    return np.hstack([xyz, pts[:, 3:4], np.full((len(pts), 1), SINGLE_SWEEP_DT, np.float32)])


class MandatoryLane:
    """One lane: the objects it follows (newest full frame + its own tracks) and its tracker."""

    def __init__(self, detector, tracker: Optional[Tracker] = None):
        if detector.uses_camera:
            raise ValueError("the mandatory lane runs the LiDAR-only model (detector.model lidar)")
        self.det = detector
        self.grid = detector.cfg.grid
        self.cache = ObjectCache.empty()
        # A track seen once is predicted at rest, and the corridor's band it lies in comes round again only after
        # corridor_revisit_steps: its gate widens by the class's whole top speed per second (0.3 s: 12 m), not a
        # quarter -- a motorcycle closing from behind at 37 m/s is 11 m on when it is next decoded.
        self.tracker = tracker or Tracker(unmeasured_gate_fraction=1.0)
        self._own = ObjectCache.empty()  # the lane's last output: followed too while the full frame lags
        self._cache_ids = np.zeros(0, dtype=np.int64)  # the full frame's track ids, row by row of self.cache
        self._phase = 0  # the threat corridor's schedule: steps taken

    def observe(self, boxes_global: Sequence, stamp_ns: int) -> None:
        """The newest full-frame detections (global frame, tracked velocities). Older than what is held: ignored."""
        if stamp_ns <= self.cache.stamp_ns and len(self.cache):
            return
        self.cache = ObjectCache.from_boxes(list(boxes_global), int(stamp_ns))
        self._cache_ids = np.array([int(getattr(b, "track_id", -1)) for b in boxes_global], dtype=np.int64)

    def _followed(self, ego_to_global, stamp_ns: int, v_ego, max_age_s: float):
        """Caches (full frame, own output) young enough to extrapolate to stamp_ns, as target-ego objects."""
        out = []
        for cache in (self.cache, self._own):
            if len(cache) == 0 or cache.stamp_ns > stamp_ns or (stamp_ns - cache.stamp_ns) * 1e-9 > max_age_s:
                continue
            out.append((cache, to_target_ego(cache, ego_to_global, stamp_ns, v_ego)))
        return out

    def corridor(self, speed_mps: float, cfg) -> np.ndarray:
        """(K, 5) the threat corridor of this step (ego frame), clipped to the BEV grid: this step's phase of its
        schedule (lane.corridor_revisit_steps)."""
        self._phase += 1
        return threat_corridor_rois(max(speed_mps, 0.0), cfg.criticality, cfg.roi.cone_margin_m,
                                    reach_m=self.grid.range_m, phase=self._phase - 1,
                                    revisit=cfg.lane.corridor_revisit_steps)

    def region(self, ego_to_global, stamp_ns: int, v_ego_global, speed_mps: float, cfg) -> tuple:
        """(rois (M, 5) in the sweep's ego frame, number of followed objects mandatory now)."""
        rows = [braking_cone_rois(max(speed_mps, 0.0), cfg.criticality, cfg.roi.cone_margin_m)]
        n_mand = 0
        for _, objs in self._followed(ego_to_global, stamp_ns, v_ego_global, cfg.roi.max_extrapolation_s):
            crit = classify(objs.centers_next, objs.velocities_rel, list(objs.class_names), max(speed_mps, 0.0),
                            cfg.criticality)
            if crit.mandatory.any():
                swept = swept_bev_rois(objs.centers_now, objs.centers_next, objs.sizes_wlh, objs.yaws,
                                       cfg.roi.lidar_margin_m)
                rows.append(swept[crit.mandatory])
                n_mand += int(crit.mandatory.sum())
        return np.vstack(rows), n_mand

    def _with_priors(self, boxes_global: list, stamp_ns: int) -> tuple[list, list]:
        """Each box's velocity: the followed object's it continues (same class, within PRIOR_GATE_M of its
        extrapolated centre), else unknown (NaN) — the single sweep's regressed velocity means nothing; and the
        full-frame track id of that object (-1 without one; an object's id goes to its nearest box only)."""
        # only the full frame's tracks: the lane's own velocities are its tracker's already (no feedback loop)
        c = self.cache
        usable = len(c) > 0 and c.stamp_ns <= stamp_ns and (stamp_ns - c.stamp_ns) * 1e-9 <= PRIOR_MAX_AGE_S
        out, nearest = [], []
        for i, b in enumerate(boxes_global):
            prior = np.full(2, np.nan)
            if usable:
                dt = (stamp_ns - c.stamp_ns) * 1e-9
                pred = c.centers[:, :2] + c.velocities * dt
                d = np.hypot(*(pred - np.asarray(b.center[:2])).T)
                same = np.array([n == b.class_name for n in c.class_names])
                d[~same] = np.inf
                if d.min() <= PRIOR_GATE_M:
                    j = int(np.argmin(d))
                    prior = c.velocities[j].copy()
                    nearest.append((float(d[j]), i, j))
            out.append(replace(b, velocity=prior))
        ids, taken = [-1] * len(boxes_global), set()
        for _, i, j in sorted(nearest):
            if j not in taken and j < len(self._cache_ids):
                taken.add(j)
                ids[i] = int(self._cache_ids[j])
        return out, ids

    @staticmethod
    def _mandatory_by_motion(tracked: list, centres_ego: np.ndarray, q, v_ego_global, speed_mps: float, cfg,
                             known: Optional[np.ndarray] = None):
        """Mandatory by criticality (geometry or TTC) at the box's ego-frame position with its tracked velocity;
        standing still where `known` is False (a motion not yet measured)."""
        r = quat_to_rotmat(q)
        v_obj = np.array([np.nan_to_num(np.asarray(b.velocity, dtype=float)[:2]) for b in tracked]).reshape(-1, 2)
        if known is not None:
            v_obj[~np.asarray(known, dtype=bool)] = 0.0
        v_ego = np.asarray(v_ego_global, dtype=float).reshape(-1)[:2]
        v_rel = (np.column_stack([v_obj - v_ego, np.zeros(len(tracked))]) @ r)[:, :2]
        return classify(centres_ego, v_rel, [b.class_name for b in tracked], max(speed_mps, 0.0),
                        cfg.criticality).mandatory

    def step(self, points_ego: np.ndarray, stamp_ns: int, t, q, v_ego_global, speed_mps: float, cfg) -> LaneResult:
        """Decode the mandatory region of one sweep. points_ego: (N, 5) model input (sweep_points_ego); (t, q) the
        ego pose at stamp_ns; cfg: the full mmbev.config.schema.Config (criticality, roi, detector, lane)."""
        from mmbev.model.detector import SparseDecoder, window_span
        t_start = time.perf_counter()
        ego_to_global = make_transform(t, q)
        rois, n_mand = self.region(ego_to_global, stamp_ns, v_ego_global, speed_mps, cfg)
        corridor = self.corridor(speed_mps, cfg)
        ctx = cfg.lane.context_cells
        windows = roi_windows(np.vstack([rois, corridor]), self.grid, pad_cells=1, context_cells=ctx)
        spans = [window_span(w, self.grid.size, ctx) for w in windows]
        bev = self.det.lidar_features_spans(points_ego, spans)
        t_lidar = time.perf_counter()
        dec = SparseDecoder(self.det, bev, None, ctx)
        dec.add(windows)
        thr = min(cfg.detector.mandatory_score_threshold, cfg.detector.score_threshold)
        boxes = dec.boxes(thr, cfg.detector.top_k)
        # every decoded box is tracked (velocities for the next steps); a box leaves when its centre lies in the
        # mandatory region, or when it is mandatory itself by its own motion (tracked velocity, unknown: standing
        # still) — a pedestrian stepping towards the path from beside the cone, seen in the decoded window
        seeded, full_ids = self._with_priors(boxes_to_global(boxes, t, q), stamp_ns)
        # the lane's tracker gives velocities (and the lane's own instance ids); the track id is the full frame's
        own = self.tracker.update(seeded, stamp_ns)
        seen_ns = self.tracker.first_seen_ns(b.track_id for b in own)  # the lane's own track ids, before renaming
        hits = self.tracker.hits(b.track_id for b in own)
        known = np.array([hits.get(o.track_id, 1) >= MOTION_MIN_OBSERVATIONS
                          or bool(np.isfinite(np.asarray(s.velocity, dtype=float)[:2]).all())
                          for o, s in zip(own, seeded)], dtype=bool)
        tracked = [replace(b, track_id=i) for b, i in zip(own, full_ids)]
        first_seen = {}
        if tracked:
            centres = np.array([b.center[:2] for b in boxes], dtype=float)
            keep = points_in_lidar_rois(centres, rois) | self._mandatory_by_motion(tracked, centres, q,
                                                                                   v_ego_global, speed_mps, cfg,
                                                                                   known)
            first_seen = {b.instance_id: int(seen_ns.get(o.track_id, stamp_ns))
                          for b, o, k in zip(tracked, own, keep) if k}
            tracked = [b for b, k in zip(tracked, keep) if k]
        if tracked:
            self._own = ObjectCache.from_boxes(tracked, stamp_ns)
        elif self._own.stamp_ns < stamp_ns:
            self._own = ObjectCache.empty(stamp_ns)
        t_end = time.perf_counter()
        return LaneResult(tracked, rois, windows, dec.fraction, n_mand,
                          {"lane_lidar": t_lidar - t_start, "lane_decode": t_end - t_lidar,
                           "lane_total": t_end - t_start}, corridor, first_seen)

