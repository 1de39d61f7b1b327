"""What a run's detections were at each keyframe: offline (async runs skip frames), a keyframe's own frame or the
latest processed one before it moved by v*dt (keyframe_detections); live, the newest full frame and mandatory set
the mesh had *published by* the keyframe's exposure instant (live_detections)."""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Optional, Sequence

import numpy as np

# ------------------------------------------------------------------------------------------------ async scoring
@dataclass(frozen=True)
class KeyframeCoverage:
    """How each keyframe of a run got its detections (keyframe_detections)."""
    own: int  # the keyframe's own frame was processed
    carried: int  # scored from the latest processed frame before it, moved by v * dt
    none: int  # nothing processed within max_age_s before it: scored as empty

    def as_dict(self) -> dict:
        return {"own": self.own, "carried": self.carried, "none": self.none}


def carry_boxes(boxes: Sequence, dt_s: float) -> list:
    """Boxes (global frame) moved to dt_s later along their velocity (unknown velocity: standing still)."""
    out = []
    for b in boxes:
        v = np.nan_to_num(np.asarray(b.velocity, dtype=float)[:2])
        c = np.asarray(b.center, dtype=float).copy()
        c[:2] += v * dt_s
        out.append(replace(b, center=c))
    return out


def keyframe_detections(keyframes: Sequence[tuple], processed: Sequence[tuple], max_age_s: float
                        ) -> tuple[dict, KeyframeCoverage]:
    """What the system knew at each keyframe instant, for scoring a run where freshest-wins skips frames.

    keyframes: (sample_token, stamp_ns) the source published. processed: (stamp_ns, sample_token, boxes) per frame
    the detector output, boxes in the global frame. A keyframe whose own frame was processed keeps those boxes;
    otherwise the latest processed frame stamped at or before it (never a later one: the system could not have
    known it yet) and at most max_age_s older is carried forward by v * dt; otherwise the keyframe scores empty.
    Returns {sample_token: boxes} and the counts of each case."""
    if not (np.isfinite(max_age_s) and max_age_s >= 0):
        raise ValueError(f"max_age_s must be a finite number >= 0, got {max_age_s!r}")
    own = {tok: boxes for _, tok, boxes in processed if tok}
    frames = sorted(((int(s), boxes) for s, _, boxes in processed), key=lambda f: f[0])
    stamps = np.array([s for s, _ in frames], dtype=np.int64)
    out, n_own, n_carried, n_none = {}, 0, 0, 0
    for tok, stamp in keyframes:
        if tok in own:
            out[tok], n_own = own[tok], n_own + 1
            continue
        i = int(np.searchsorted(stamps, int(stamp), side="right")) - 1
        if i >= 0 and (int(stamp) - stamps[i]) * 1e-9 <= max_age_s:
            out[tok], n_carried = carry_boxes(frames[i][1], (int(stamp) - stamps[i]) * 1e-9), n_carried + 1
        else:
            out[tok], n_none = [], n_none + 1
    return out, KeyframeCoverage(n_own, n_carried, n_none)


# ------------------------------------------------------------------------------------------------ live scoring
@dataclass(frozen=True)
class Publication:
    """One output of the running mesh: the sensor stamp it is of, the wall instant it was published, its boxes
    (global frame, tracked velocities)."""
    stamp_ns: int
    output_wall_ns: int
    boxes: tuple


def newest_published(pubs: Sequence[Publication], walls: np.ndarray, instant_wall_ns: int, stamp_ns: int,
                      max_age_s: float) -> Optional[Publication]:
    """The publication with the newest sensor stamp among those out by instant_wall_ns, stamped at or before
    stamp_ns and at most max_age_s older; None without one."""
    n = int(np.searchsorted(walls, int(instant_wall_ns), side="right"))
    best = None
    for p in pubs[:n]:
        if p.stamp_ns <= stamp_ns and (stamp_ns - p.stamp_ns) * 1e-9 <= max_age_s and \
                (best is None or p.stamp_ns > best.stamp_ns):
            best = p
    return best


def live_detections(keyframes: Sequence[tuple], full: Sequence[Publication], mandatory: Sequence[Publication],
                    max_age_s: float, dedupe_m: float = 1.0) -> tuple[dict, dict]:
    """What a planner had at each keyframe instant of a live run (DESIGN 3, 'Live scoring'): the newest full-frame
    detections and the newest mandatory set published by the keyframe's exposure instant on the wall clock, each
    moved by v*dt from its own sensor stamp to the keyframe's, at most max_age_s old. The two are merged: every
    mandatory box, plus the full frame's boxes that no mandatory box of the same class already holds within
    dedupe_m (the mandatory set is the fresher). keyframes: (sample_token, stamp_ns, instant_wall_ns).
    Returns ({sample_token: boxes}, coverage: counts and the ages (s) of what was used)."""
    if not (np.isfinite(max_age_s) and max_age_s >= 0):
        raise ValueError(f"max_age_s must be a finite number >= 0, got {max_age_s!r}")
    streams = []
    for pubs in (full, mandatory):
        ordered = sorted(pubs, key=lambda p: p.output_wall_ns)
        streams.append((ordered, np.array([p.output_wall_ns for p in ordered], dtype=np.int64)))
    out: dict = {}
    ages = {"full": [], "mandatory": []}
    none = {"full": 0, "mandatory": 0, "both": 0}
    for tok, stamp, instant in keyframes:
        got = []
        for name, (pubs, walls) in zip(("full", "mandatory"), streams):
            p = newest_published(pubs, walls, instant, int(stamp), max_age_s)
            if p is None:
                none[name] += 1
                got.append([])
                continue
            dt = (int(stamp) - p.stamp_ns) * 1e-9
            ages[name].append(dt)
            got.append(carry_boxes(p.boxes, dt))
        full_boxes, mand_boxes = got
        if not full_boxes and not mand_boxes:
            none["both"] += 1
        kept = list(mand_boxes)
        for b in full_boxes:
            if not any(m.class_name == b.class_name and
                       np.hypot(*(np.asarray(m.center[:2]) - np.asarray(b.center[:2]))) <= dedupe_m
                       for m in mand_boxes):
                kept.append(b)
        out[tok] = kept

    def stats(v):
        return {"mean_s": float(np.mean(v)), "p95_s": float(np.percentile(v, 95))} if v else None
    coverage = {"keyframes": len(keyframes), "without_full": none["full"], "without_mandatory": none["mandatory"],
                "without_any": none["both"], "full_age": stats(ages["full"]),
                "mandatory_age": stats(ages["mandatory"])}
    return out, coverage
