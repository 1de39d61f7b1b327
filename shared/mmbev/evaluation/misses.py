"""Every mandatory object a live run missed, named: at each keyframe instant, the geometry- or safety-critical truths
that what the mesh had published by then (evaluation.publications.live_detections: the newest full frame and mandatory set,
moved by v*dt, merged) did not match -- each with its class, ego-frame position, TTC and bucket, what the lane and
the full frame had nearest (class, distance, age), and why:

- before_first_output: nothing had been published yet (start-up);
- outside_decoded_region: not inside the region any of the newest lane.corridor_revisit_steps lane outputs decoded
  (their cones, followed objects and threat corridor: the corridor's bands take turns, so a place is decoded once per
  that many steps), and the full frame had no box of its class near it;
- wrong_class: a box of another class lay within the match distance;
- too_far_off: a box of its class lay within OFF_M, beyond the match distance (moved by v*dt with a wrong or
  missing velocity, or a stale position);
- decoded_not_detected: inside the decoded region, and nothing near it.

And, per threat (an object safety-critical at some keyframe), how long the lane took from its first observation
of it to its first publication of it as mandatory (sensor time; the lane's meta first_seen_ns).

Pure (numpy + a loaded nuScenes table set); run_up calls it after a run.
"""
from __future__ import annotations

from typing import Mapping, Optional, Sequence

import numpy as np

from mmbev.config.schema import Config
from mmbev.coordinator.roi import points_in_lidar_rois
from mmbev.core.geometry import make_transform
from mmbev.evaluation.dataset import EgoPoseIndex, sample_objects
from mmbev.evaluation.publications import Publication, newest_published, carry_boxes, live_detections
from mmbev.evaluation.matching import match_greedy

LATE_S = 1.0  # a threat's first publication is looked for up to this long after its first safety-critical keyframe
OFF_M = 5.0  # a same-class box this close (beyond the match distance) is a box too far off, not a missed object
CAUSES = ("before_first_output", "outside_decoded_region", "wrong_class", "too_far_off", "decoded_not_detected")


def _nearest(boxes: Sequence, xy: np.ndarray, cls: Optional[str] = None):
    """(class, distance) of the nearest box (of class cls when given), or None."""
    best = None
    for b in boxes:
        if cls is not None and b.class_name != cls:
            continue
        d = float(np.hypot(*(np.asarray(b.center[:2], float) - xy)))
        if best is None or d < best[1]:
            best = (b.class_name, d)
    return best


def _by_output(pubs: Sequence[Publication]) -> tuple:
    """Publications in output order and their output instants: what newest_published looks through."""
    ordered = sorted(pubs, key=lambda p: p.output_wall_ns)
    return ordered, np.array([p.output_wall_ns for p in ordered], dtype=np.int64)


def _in_recent_regions(stream: tuple, instant_wall_ns: int, stamp_ns: int, max_age_s: float, k: int,
                       lane_regions: Mapping, xy: np.ndarray) -> Optional[bool]:
    """Whether the global point xy lay in the region of any of the k newest lane outputs (sensor stamp at or
    before stamp_ns, at most max_age_s older) published by instant_wall_ns; None when none of them has a region."""
    pubs, walls = stream
    n = int(np.searchsorted(walls, int(instant_wall_ns), side="right"))
    recent = sorted((p for p in pubs[:n] if p.stamp_ns <= stamp_ns and (stamp_ns - p.stamp_ns) * 1e-9 <= max_age_s
                     and p.stamp_ns in lane_regions), key=lambda p: p.stamp_ns)[-k:]
    if not recent:
        return None
    for p in recent:
        reg = lane_regions[p.stamp_ns]
        rows = np.asarray(reg.get("rows") or [], float).reshape(-1, 5)
        if not len(rows):
            continue
        to_ego = np.linalg.inv(make_transform(reg["t"], reg["q"]))
        p_ego = to_ego[:2, :2] @ np.asarray(xy, float) + to_ego[:2, 3]
        if points_in_lidar_rois(p_ego[None], rows)[0]:
            return True
    return False


def live_misses(nusc, keyframes: Sequence[tuple], full: Sequence[Publication], mandatory: Sequence[Publication],
                cfg: Config, lane_regions: Optional[Mapping] = None, velocity_sidecar=None) -> dict:
    """keyframes: (sample_token, stamp_ns, instant_wall_ns); lane_regions: {lane output stamp_ns: {"t", "q",
    "rows": (M, 5) ego-frame region rows, "first_seen_ns": {instance_id: ns}}} from the lane's meta.
    Returns {"misses": [...], "by_cause": {cause: n}, "threat_latency_s": {...}}."""
    lane_regions = lane_regions or {}
    max_age = cfg.eval.live_max_age_s
    merged, _ = live_detections(keyframes, full, mandatory, max_age)
    ego_index = EgoPoseIndex(nusc)
    first_out = min((p.output_wall_ns for p in list(full) + list(mandatory)), default=None)
    t0 = min((s for _, s, _ in keyframes), default=0)
    misses, first_threat = [], {}
    lane_stream, full_stream = _by_output(mandatory), _by_output(full)  # sorted once, not per keyframe
    revisit = max(1, int(cfg.lane.corridor_revisit_steps))
    for tok, stamp, instant in keyframes:
        objs = sample_objects(nusc, tok, ego_index, velocity_sidecar)
        if not objs.class_names:
            continue
        crit = objs.criticality(cfg.criticality)
        scored = (objs.ranges_m <= cfg.eval.max_range_m) & (objs.num_points > 0)
        idx = np.flatnonzero(scored)
        boxes = merged.get(tok, [])
        pred_xy = np.array([b.center[:2] for b in boxes], dtype=float).reshape(-1, 2)
        hit = match_greedy(objs.centers_global[idx, :2], [objs.class_names[i] for i in idx], pred_xy,
                           [b.class_name for b in boxes], np.array([b.score for b in boxes]),
                           cfg.eval.match_distance_m)
        lane_pub = newest_published(*lane_stream, instant, stamp, max_age)
        full_pub = newest_published(*full_stream, instant, stamp, max_age)
        for k, i in enumerate(idx):
            inst = nusc.get("sample_annotation", objs.annotation_tokens[i])["instance_token"]
            if crit.safety_critical[i] and inst not in first_threat:
                first_threat[inst] = (int(stamp), objs.class_names[i])
            if not crit.mandatory[i] or hit[k]:
                continue
            xy = objs.centers_global[i, :2]
            cls = objs.class_names[i]
            near = {}
            for name, pub in (("lane", lane_pub), ("full", full_pub)):
                if pub is None:
                    near[name] = None
                    continue
                moved = carry_boxes(pub.boxes, (int(stamp) - pub.stamp_ns) * 1e-9)
                any_cls, same = _nearest(moved, xy), _nearest(moved, xy, cls)
                near[name] = {"age_s": round((int(stamp) - pub.stamp_ns) * 1e-9, 3),
                              "nearest": None if any_cls is None else [any_cls[0], round(any_cls[1], 2)],
                              "nearest_same_class_m": None if same is None else round(same[1], 2)}
            in_region = _in_recent_regions(lane_stream, instant, stamp, max_age, revisit, lane_regions, xy)
            near_any = min([n["nearest"][1] for n in near.values() if n and n["nearest"]], default=np.inf)
            near_same = min([n["nearest_same_class_m"] for n in near.values()
                             if n and n["nearest_same_class_m"] is not None], default=np.inf)
            if first_out is None or instant < first_out:
                cause = "before_first_output"
            elif near_same <= OFF_M:
                cause = "too_far_off"
            elif near_any <= cfg.eval.match_distance_m:
                cause = "wrong_class"
            elif in_region is False:
                cause = "outside_decoded_region"
            else:
                cause = "decoded_not_detected"
            misses.append({"sample_token": tok, "t_s": round((int(stamp) - t0) * 1e-9, 2), "class": cls,
                           "x_m": round(float(objs.centers_ego[i, 0]), 1),
                           "y_m": round(float(objs.centers_ego[i, 1]), 1),
                           "ttc_s": None if not np.isfinite(crit.ttc_s[i]) else round(float(crit.ttc_s[i]), 2),
                           "bucket": "safety_critical" if crit.safety_critical[i] else "geometry_critical",
                           "geometry_critical": bool(crit.geometry_critical[i]),
                           "in_lane_region": in_region, "lane": near["lane"], "full": near["full"],
                           "cause": cause})
    return {"misses": misses, "by_cause": {c: sum(1 for m in misses if m["cause"] == c) for c in CAUSES},
            "threats": len(first_threat),
            "threat_latency_s": threat_latency(nusc, first_threat, mandatory, lane_regions, cfg)}


def threat_latency(nusc, first_threat: Mapping, mandatory: Sequence[Publication], lane_regions: Mapping,
                   cfg: Config) -> dict:
    """Per threat: the first lane output (sensor stamp up to LATE_S after its first safety-critical keyframe)
    holding a box of its class within the match distance of it, and that box's track's first observation by the
    lane. delays_s: the seconds between the two (0: published on the sweep that first saw it; long for an object
    seen while harmless, a pedestrian waiting at the kerb); leads_s: how long before its first safety-critical
    keyframe it was published (negative: after). Median and max of the delays; how many threats were not
    published by their first safety-critical keyframe."""
    inst_of = {}
    for ann in nusc.sample_annotation:
        inst_of.setdefault(ann["instance_token"], []).append(ann)
    delays, leads, unpublished = [], [], 0
    pubs = sorted(mandatory, key=lambda p: p.stamp_ns)
    for inst, (stamp, cls) in first_threat.items():
        anns = sorted(inst_of.get(inst, []), key=lambda a: nusc.get("sample", a["sample_token"])["timestamp"])
        times = np.array([nusc.get("sample", a["sample_token"])["timestamp"] * 1000 for a in anns], dtype=float)
        xy = np.array([a["translation"][:2] for a in anns], dtype=float)
        found = None  # (publication stamp, the box's first observation or None)
        for p in pubs:
            if p.stamp_ns > stamp + LATE_S * 1e9:
                break
            if p.stamp_ns < times[0] - 0.5e9:
                continue
            pos = np.array([np.interp(p.stamp_ns, times, xy[:, 0]), np.interp(p.stamp_ns, times, xy[:, 1])])
            box = next((b for b in p.boxes if b.class_name == cls and
                        np.hypot(*(np.asarray(b.center[:2]) - pos)) <= cfg.eval.match_distance_m), None)
            if box is not None:
                first = (lane_regions.get(p.stamp_ns) or {}).get("first_seen_ns", {}).get(box.instance_id)
                found = (p.stamp_ns, first if isinstance(first, int) else None)
                break
        if found is None or found[0] > stamp:
            unpublished += 1
        if found is not None:
            leads.append((stamp - found[0]) * 1e-9)
            if found[1] is not None:
                delays.append((found[0] - found[1]) * 1e-9)
    return {"published": len(delays), "not_published_by_first_critical_keyframe": unpublished,
            "delays_s": [round(d, 3) for d in delays], "leads_s": [round(d, 3) for d in leads],
            "median_s": float(np.median(delays)) if delays else None, "max_s": float(np.max(delays)) if delays else None}
