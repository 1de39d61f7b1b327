"""Velocity estimation for detections: greedy nearest-neighbour association of boxes between frames (global frame),
velocities by smoothed finite differences. The coordinator keeps the last detections with these velocities and
extrapolates them (v * dt) into the next frame's regions of interest.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .sensors import Box3D


@dataclass
class _Track:
    track_id: int
    box: Box3D
    stamp_ns: int
    velocity: np.ndarray
    hits: int = 1


class Tracker:
    def __init__(self, gate_m: float = 2.5, max_speed_mps: float = 40.0, smoothing: float = 0.5,
                 max_age_s: float = 1.0, measured_weight: float = 0.5):
        """measured_weight: a detector that regresses velocity (the learned model) gives each box a finite
        `velocity`; the track velocity is then this blend of the measured one and the position difference, and a
        new track starts from the measurement. Boxes with NaN velocity (the classical proposer) use differences."""
        self.gate_m = gate_m
        self.measured_weight = measured_weight
        self.max_speed_mps = max_speed_mps
        self.smoothing = smoothing
        self.max_age_ns = int(max_age_s * 1e9)
        self._tracks: list[_Track] = []
        self._next_id = 0

    def update(self, boxes: list[Box3D], stamp_ns: int) -> list[Box3D]:
        """Associate `boxes` (global frame) with live tracks; returns the boxes with velocity and instance_id set."""
        self._tracks = [t for t in self._tracks if stamp_ns - t.stamp_ns <= self.max_age_ns and t.stamp_ns < stamp_ns]
        pairs = []
        for i, b in enumerate(boxes):
            for j, t in enumerate(self._tracks):
                dt = (stamp_ns - t.stamp_ns) * 1e-9
                predicted = t.box.center[:2] + t.velocity * dt
                d = float(np.linalg.norm(b.center[:2] - predicted))
                if d <= self.gate_m + self.max_speed_mps * dt * 0.25 and b.class_name == t.box.class_name:
                    pairs.append((d, i, j))
        pairs.sort()
        used_b, used_t, out = set(), set(), [None] * len(boxes)
        for d, i, j in pairs:
            if i in used_b or j in used_t:
                continue
            used_b.add(i)
            used_t.add(j)
            t = self._tracks[j]
            dt = (stamp_ns - t.stamp_ns) * 1e-9
            raw = (boxes[i].center[:2] - t.box.center[:2]) / dt
            speed = np.linalg.norm(raw)
            if speed > self.max_speed_mps:
                raw = raw * (self.max_speed_mps / speed)
            v = raw if t.hits == 1 else self.smoothing * raw + (1 - self.smoothing) * t.velocity
            measured = _measured(boxes[i])
            if measured is not None:
                v = self.measured_weight * measured + (1 - self.measured_weight) * v
            t.box, t.stamp_ns, t.velocity, t.hits = boxes[i], stamp_ns, v, t.hits + 1
            out[i] = replace(boxes[i], velocity=v.copy(), instance_id=f"track-{t.track_id}")
        for i, b in enumerate(boxes):
            if out[i] is None:
                # an unconfirmed object without a measured velocity: zero is the neutral guess for extrapolation
                measured = _measured(b)
                v0 = measured if measured is not None else np.zeros(2)
                tr = _Track(self._next_id, b, stamp_ns, v0)
                self._next_id += 1
                self._tracks.append(tr)
                out[i] = replace(b, velocity=v0.copy(), instance_id=f"track-{tr.track_id}")
        return out


def _measured(box: Box3D):
    v = None if box.velocity is None else np.asarray(box.velocity, float).reshape(-1)[:2]
    return v if v is not None and len(v) == 2 and np.isfinite(v).all() else None
