"""Velocity estimation for detections: greedy nearest-neighbour association of boxes between frames (global frame)
and per-track velocities from a least-squares line fit over the track's recent positions. The coordinator keeps the
last detections with these velocities and extrapolates them (v * dt) into the next frame's regions of interest, and
the live scoring carries them to the keyframes it scores, so the velocity's error becomes a position error.

Each track keeps the global-frame centres of its last `history_s` seconds (at most `max_history` of them). Its
velocity is the slope of a line fitted to them (weighted towards recent samples with time constant `recency_s`):
over ~1 s at 5-20 Hz that averages the detector's position noise down far below what one finite difference between
consecutive frames gives (0.2 m of noise over 0.1 s alone is ~3 m/s). The model's own regressed velocity (the
box's finite `velocity`, mean of the track's measurements) is only a prior: both are combined by their variances
(the fit's from its sample times and `position_sigma_m`, the prior's `measured_sigma_mps`), so a new track starts
from the measurement and the fit takes over as its history grows. A new track without a measurement (NaN velocity:
the classical proposer) starts at rest. Static classes (mmbev.core.classes.STATIC) are always at rest, other classes'
speeds are clamped to what the class can plausibly do (MAX_SPEED_MPS). Associations are gated around each track's
prediction from its fitted line.

Track ids: every returned box carries its track's id (Box3D.track_id, an int >= 0, and instance_id "track-<id>"),
the same on every frame the track is associated (and coasted) on; a new track takes the next id, never reused. They
travel on the detections topic (messages: box_track_id) and become the tracking_id of nuScenes tracking results.

A frame stamped at or before the last one the tracker took (duplicated or out of order) changes no track: its boxes
are labelled from the tracks as they stand (see Tracker.update).

Coasting (Tracker.coasting): an ROI frame decodes only its windows, so a track it did not observe because it did not
look there (an optional object shed by the ROI budget) is not gone. Its box, moved along its fitted line to the
frame's stamp, stays in the frame's output (and so in the coordinator's cache, which may give it an ROI again) for
up to roi.coast_max_s after it was last seen; a track whose predicted centre lies inside the decoded windows and was
not detected there is not coasted. Pure numpy, no transport.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field, replace
from typing import Optional

import numpy as np

from mmbev.core.classes import STATIC
from mmbev.core.sensors import Box3D

# The most a class plausibly moves, m/s (capped further by Tracker's max_speed_mps). Classes not listed use the cap.
MAX_SPEED_MPS = {"pedestrian": 6.0, "bicycle": 15.0, "construction_vehicle": 20.0}
# The share of a class's top speed a track's gate widens by per second since it was last seen: its fitted
# velocity may be wrong by that much.
GATE_SPEED_FRACTION = 0.25


@dataclass
class _Track:
    track_id: int
    box: Box3D  # the last associated box
    stamp_ns: int  # its stamp
    times_ns: deque = field(default_factory=deque)  # stamps of the position history, oldest first
    xy: deque = field(default_factory=deque)  # global-frame BEV centres at those stamps
    measured: deque = field(default_factory=deque)  # the model's finite measured velocities of the same window
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(2))
    position: np.ndarray = field(default_factory=lambda: np.zeros(2))  # the fitted line at stamp_ns
    hits: int = 1
    first_ns: int = 0  # the stamp of its first observation


class Tracker:
    def __init__(self, gate_m: float = 2.5, max_speed_mps: float = 40.0, max_age_s: float = 1.0,
                 history_s: float = 1.5, max_history: int = 32, recency_s: float = 1.0,
                 position_sigma_m: float = 0.3, measured_sigma_mps: float = 3.0,
                 unmeasured_gate_fraction: float = GATE_SPEED_FRACTION):
        """gate_m: association radius around a track's prediction, widened by a quarter of the class's top speed
        per second since the track was last seen (its velocity may be wrong by that much).
        max_age_s: a track not seen for longer is dropped.
        history_s, max_history: the position history of a track (seconds before its last hit, sample count).
        recency_s: time constant of the fit's weights exp(-age / recency_s); None or inf: uniform weights.
        position_sigma_m: the detector's centre noise the fit's variance assumes.
        measured_sigma_mps: the error of the model's regressed velocity, the prior's standard deviation.
        unmeasured_gate_fraction: the share of the class's top speed the gate widens by, per second, around a track
        seen once and without a measured velocity (it is predicted at rest, so it may have gone anywhere its speed
        takes it): GATE_SPEED_FRACTION like every other track by default; the mandatory lane takes 1.0 -- it sees a track in the
        threat corridor's rear band again 0.3 s later, and a motorcycle at 37 m/s has moved 11 m by then, past the
        5.5 m the default gives."""
        self.gate_m = gate_m
        self.max_speed_mps = max_speed_mps
        self.max_age_ns = int(max_age_s * 1e9)
        self.history_ns = int(history_s * 1e9)
        self.max_history = max(2, int(max_history))
        self.recency_s = recency_s if recency_s is not None and np.isfinite(recency_s) and recency_s > 0 else None
        self.position_var = float(position_sigma_m) ** 2
        self.measured_var = float(measured_sigma_mps) ** 2
        self.unmeasured_gate_fraction = float(unmeasured_gate_fraction)
        self._tracks: list[_Track] = []
        self._next_id = 0
        self._last_stamp_ns: Optional[int] = None

    def update(self, boxes: list[Box3D], stamp_ns: int) -> list[Box3D]:
        """Associate `boxes` (global frame) with live tracks; returns the boxes with velocity and instance_id set.

        A frame stamped at or before the previous update (a duplicate, or out of order) is not taken into the
        tracks: its boxes get the id and velocity of the track they associate with, the others a fresh id and
        their prior velocity (measured, else zero), and no track is changed, created or dropped."""
        stamp_ns = int(stamp_ns)
        fresh = self._last_stamp_ns is None or stamp_ns > self._last_stamp_ns
        if fresh:
            self._last_stamp_ns = stamp_ns
            self._tracks = [t for t in self._tracks if stamp_ns - t.stamp_ns <= self.max_age_ns]
        pairs = []
        # per track, once: seen once without a measured velocity (predicted at rest) or not
        widen = [self.unmeasured_gate_fraction if t.hits == 1 and all(m is None for m in t.measured)
                 else GATE_SPEED_FRACTION for t in self._tracks]
        for i, b in enumerate(boxes):
            xy = np.asarray(b.center, float)[:2]
            if not np.isfinite(xy).all():
                continue  # a box without a usable centre is never associated
            for j, t in enumerate(self._tracks):
                if b.class_name != t.box.class_name:
                    continue
                dt = (stamp_ns - t.stamp_ns) * 1e-9
                d = float(np.linalg.norm(xy - (t.position + t.velocity * dt)))
                if d <= self.gate_m + widen[j] * self._max_speed(b.class_name) * abs(dt):
                    pairs.append((d, i, j))
        pairs.sort()
        used_b, used_t, out = set(), set(), [None] * len(boxes)
        for d, i, j in pairs:
            if i in used_b or j in used_t:
                continue
            used_b.add(i)
            used_t.add(j)
            t = self._tracks[j]
            if fresh:
                self._observe(t, boxes[i], stamp_ns)
            out[i] = replace(boxes[i], velocity=t.velocity.copy(), instance_id=f"track-{t.track_id}",
                             track_id=t.track_id)
        for i, b in enumerate(boxes):
            if out[i] is not None:
                continue
            tr = _Track(self._next_id, b, stamp_ns, first_ns=stamp_ns)
            self._next_id += 1
            xy = np.asarray(b.center, float)[:2]
            if fresh and np.isfinite(xy).all():
                self._observe(tr, b, stamp_ns, new=True)
                self._tracks.append(tr)
            else:  # not taken into the tracks: the prior alone (measured, else zero)
                tr.measured.append(_measured(b))
                tr.velocity = self._velocity(tr, b.class_name)
            out[i] = replace(b, velocity=tr.velocity.copy(), instance_id=f"track-{tr.track_id}",
                             track_id=tr.track_id)
        return out

    def first_seen_ns(self, track_ids) -> dict:
        """{track id: the stamp of its first observation} of the live tracks among track_ids."""
        want = {int(i) for i in track_ids}
        return {t.track_id: t.first_ns for t in self._tracks if t.track_id in want}

    def hits(self, track_ids) -> dict:
        """{track id: how many frames observed it} of the live tracks among track_ids."""
        want = {int(i) for i in track_ids}
        return {t.track_id: t.hits for t in self._tracks if t.track_id in want}

    def ages_s(self, boxes, stamp_ns: int) -> dict:
        """{str(track id): seconds from its track's last observation to stamp_ns} of tracked boxes (a coasted box's
        age; 0 for a track observed at stamp_ns or not known)."""
        seen = {t.track_id: t.stamp_ns for t in self._tracks}
        return {str(b.track_id): round((int(stamp_ns) - seen.get(b.track_id, int(stamp_ns))) * 1e-9, 3)
                for b in boxes}

    def coasting(self, stamp_ns: int, outside, max_age_s: float, miss_age_s: float = 0.0) -> list[Box3D]:
        """Boxes of the tracks the frame at stamp_ns did not observe, moved to stamp_ns along their fitted line,
        last seen at most max_age_s before it, and whose moved centre outside(xy: (N, 2) global) -> (N,) bool says
        the frame did not look at -- or, looked at but missed, last seen at most miss_age_s before it (a track
        survives one missed detection, as trackers keep a track through a few misses). Their velocity and id are
        the track's, their score its last detection's."""
        stamp_ns = int(stamp_ns)
        max_age_ns = int(max_age_s * 1e9)
        cand = [t for t in self._tracks if 0 < stamp_ns - t.stamp_ns <= max_age_ns]
        if not cand:
            return []
        xy = np.array([t.position + t.velocity * ((stamp_ns - t.stamp_ns) * 1e-9) for t in cand])
        keep = np.asarray(outside(xy), dtype=bool).reshape(-1)
        keep |= np.array([stamp_ns - t.stamp_ns <= miss_age_s * 1e9 for t in cand])
        out = []
        for t, p, k in zip(cand, xy, keep):
            if k:
                center = np.array([p[0], p[1], float(np.asarray(t.box.center, float)[2])])
                out.append(replace(t.box, center=center, velocity=t.velocity.copy(),
                                   instance_id=f"track-{t.track_id}", track_id=t.track_id))
        return out

    # ------------------------------------------------------------------------------------------------ internals
    def _max_speed(self, class_name: str) -> float:
        return min(self.max_speed_mps, MAX_SPEED_MPS.get(class_name, self.max_speed_mps))

    def _observe(self, t: _Track, box: Box3D, stamp_ns: int, new: bool = False) -> None:
        """Add a box to a track's history (oldest samples past the window dropped) and refit its velocity."""
        if not new:
            t.hits += 1
        t.box, t.stamp_ns = box, stamp_ns
        t.times_ns.append(stamp_ns)
        t.xy.append(np.asarray(box.center, float)[:2].copy())
        t.measured.append(_measured(box))
        while len(t.times_ns) > self.max_history or stamp_ns - t.times_ns[0] > self.history_ns:
            t.times_ns.popleft()
            t.xy.popleft()
            t.measured.popleft()
        t.velocity = self._velocity(t, box.class_name)
        t.position = self._position(t)

    def _velocity(self, t: _Track, class_name: str) -> np.ndarray:
        """The track's velocity: the line fit of its history combined with the model's measurements as a prior by
        inverse variance; zero for static classes; clamped to the class's top speed."""
        if class_name in STATIC:
            return np.zeros(2)
        measured = [m for m in t.measured if m is not None]
        prior = np.mean(measured, axis=0) if measured else None
        v = prior if prior is not None else np.zeros(2)
        fit = _line_fit(t.times_ns, t.xy, self.recency_s)
        if fit is not None:
            slope, slope_var_per_position_var = fit
            if prior is None:
                v = slope
            else:
                w_fit = 1.0 / (slope_var_per_position_var * self.position_var)
                w_prior = 1.0 / self.measured_var
                v = (w_fit * slope + w_prior * prior) / (w_fit + w_prior)
        speed = float(np.linalg.norm(v))
        top = self._max_speed(class_name)
        if speed > top:
            v = v * (top / speed)
        return np.asarray(v, float).copy()

    def _position(self, t: _Track) -> np.ndarray:
        """Where the track's line (through the weighted mean of its history, with the track's velocity) is at its
        last stamp: the history's positions averaged, so the prediction does not carry one frame's noise."""
        ages, w = _ages_and_weights(t.times_ns, self.recency_s)
        xy = np.asarray(t.xy)
        mean_xy = (w[:, None] * xy).sum(0) / w.sum()
        mean_age = float((w * ages).sum() / w.sum())
        return mean_xy + t.velocity * mean_age  # ages count back from the last stamp


def _ages_and_weights(times_ns, recency_s: Optional[float]) -> tuple[np.ndarray, np.ndarray]:
    """Seconds of each sample before the newest one (>= 0) and its fit weight."""
    times = np.asarray(times_ns, dtype=np.int64)
    ages = (times[-1] - times) * 1e-9
    w = np.exp(-ages / recency_s) if recency_s is not None else np.ones(len(ages))
    return ages, w


def _line_fit(times_ns, xy, recency_s: Optional[float]) -> Optional[tuple[np.ndarray, float]]:
    """Weighted least-squares slope of positions over time, and its variance per unit position variance
    (sum w^2 (t - tw)^2 / (sum w (t - tw)^2)^2, tw the weighted mean time); None with fewer than two distinct
    stamps."""
    if len(times_ns) < 2:
        return None
    ages, w = _ages_and_weights(times_ns, recency_s)
    t = -ages
    tw = (w * t).sum() / w.sum()
    dt = t - tw
    s_tt = float((w * dt * dt).sum())
    if s_tt <= 1e-12:
        return None
    p = np.asarray(xy, float)
    slope = (w[:, None] * dt[:, None] * p).sum(0) / s_tt
    return slope, float((w * w * dt * dt).sum()) / (s_tt * s_tt)


def _measured(box: Box3D) -> Optional[np.ndarray]:
    """The box's measured (model-regressed) BEV velocity, or None when it has none (NaN, missing, malformed)."""
    if box.velocity is None:
        return None
    v = np.asarray(box.velocity, float).reshape(-1)[:2]
    return v.copy() if len(v) == 2 and np.isfinite(v).all() else None
