"""The bench's offline part: every configuration over the same held-out scenes through the in-process chain
(mesh.chain.InProcessChain: the services' own stage steps -- sync, the LiDAR and camera encoders, the fusion head,
the coordinator -- with every message through the wire codec), one frame after another in the sync baseline's order
(each frame's plan made from the frame before, no time pressure), and scored per frame against the world's ground
truth by criticality bucket. There is no second pipeline here: a change to a stage shows in these figures as it
does in the services'.

A scene is the sim source the mesh plays (rendered once into the cache at its live size), from its start to the last
frame; its frames are every `step`-th sweep from `first` (the sweeps between only extend sync's sweep history).
Per-frame inference latency = the stage seconds the steps record themselves (lidar_encoder, camera_encoder, fusion;
one thread, in sequence; the encoders run in parallel in the mesh, so `critical_path_ms` = max(lidar, camera) +
decode), split keyframe vs ROI frame; recall per criticality bucket (evaluation.matching.match_greedy,
criticality.classify on the ground truth: all / geometry-critical / safety-critical / optional), on every frame.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from mmbev.coordinator.criticality import BUCKETS as CRITICALITY_BUCKETS

log = logging.getLogger("mmbev.bench")
BUCKETS = tuple(b for b in CRITICALITY_BUCKETS if b != "mandatory")  # the report's columns
FIRST_SWEEP = 9  # the first sweep with 10 sweeps of history
SERVICES = ("lidar_encoder", "camera_encoder", "fusion_head")


@dataclass
class Scene:
    """One held-out scene as every configuration sees it: the source's messages up to its last frame (stamp
    order), the stamps of its frames and each frame's scored ground truth (evaluate.frame_ground_truth)."""
    name: str  # "urban:3@9"
    rig: object
    messages: list = field(repr=False)  # (message, extra meta)
    frame_stamps: list = field(default_factory=list)
    truth: dict = field(default_factory=dict, repr=False)  # sweep stamp -> ground truth


def load_scene(scenario: str, seed: int, n_frames: int, step: int, first: int, cfg) -> Scene:
    """The scene rendered (or read from the cache, cfg.sim.cache_dir) far enough for its last frame's cameras."""
    from mmbev.sim import World
    from mmbev.stages.ingest import open_source
    from mmbev.training.data import EVAL_SEEDS, boxes_to_ego, lidar_stamps
    from mmbev.training.evaluate import frame_ground_truth
    if int(seed) not in EVAL_SEEDS:
        raise ValueError(f"seed {seed} is not an evaluation seed (0..99): the bench never runs on training scenes")
    live = cfg.sim.live()
    world = World(scenario, int(seed), sim=live)
    stamps = lidar_stamps(world)
    picked = stamps[first:first + n_frames * step:step]
    if not picked:
        raise ValueError(f"scene {scenario}:{seed}@{first}: the scenario has only {len(stamps)} sweeps")
    # to the last frame, plus the slop window its cameras may come from, on the world's own clock
    duration_s = (picked[-1] - stamps[0]) * 1e-9 + cfg.pipeline.slop_s + 1.0 / live.lidar_hz
    source = open_source(f"sim:{scenario}", int(seed), round(duration_s, 2), cfg.sim.cache_dir, sim=cfg.sim)
    try:
        msgs = list(source.messages(decode_images=cfg.pipeline.image_encoding == "raw"))
    finally:
        source.close()
    want = {t // 1000: t for t in picked}  # the export keeps microseconds (nuScenes' timestamps)
    scene = Scene(f"{scenario}:{seed}@{first}", source.rig, msgs)
    for msg, _ in msgs:
        if getattr(msg, "points", None) is not None and msg.stamp_ns // 1000 in want:
            gt = world.ground_truth(want[msg.stamp_ns // 1000], msg.points)
            boxes, labels, npts = boxes_to_ego(gt.boxes, msg.ego_pose)
            keep = npts > 0  # as a nuScenes sample: only boxes with LiDAR points are scored
            scene.frame_stamps.append(msg.stamp_ns)
            scene.truth[msg.stamp_ns] = frame_ground_truth(
                {"sample": {"boxes": boxes[keep], "labels": labels[keep]}, "ego_state": world.ego_state(msg.stamp_ns)},
                cfg)
    if len(scene.frame_stamps) != len(picked):
        raise RuntimeError(f"scene {scene.name}: the source holds {len(scene.frame_stamps)} of its {len(picked)} "
                           f"frames' sweeps")
    return scene


def bench_config(profile: str):
    """A configuration as the offline part runs it: the profile in the sync baseline's order."""
    from mmbev.config.schema import load_config
    return load_config(profile=profile, overrides={"pipeline": {"mode": "sync"}}, environ={})


def run_offline(profile: str, scene: Scene, detectors: dict, step: int) -> list:
    """One configuration over one scene: a record per frame (stage times, the plan, matches per bucket)."""
    from mmbev.coordinator.coordination import fast_points_in_rois, is_roi_frame, pose_matrix
    from mmbev.evaluation.matching import match_greedy
    from mmbev.mesh.chain import InProcessChain, run_chain
    cfg = bench_config(profile)
    det_model = detectors[cfg.detector.model]
    period_ns = int(round(1e9 / cfg.sim.lidar_hz))
    chain = InProcessChain(cfg, scene.rig, {s: det_model for s in SERVICES}, frame_period_ns=step * period_ns)
    wanted = set(scene.frame_stamps)
    out = []
    stream = ((m, m.stamp_ns, extra) for m, extra in scene.messages)
    for k, det in enumerate(run_chain(chain, stream, select=lambda sweep: sweep.stamp_ns in wanted)):
        meta, plan = det.meta, chain.last_plan or {}
        st = meta.get("stage_s") or {}
        lidar_s, camera_s, decode_s = (float(st.get(k_) or 0.0) for k_ in ("lidar_encoder", "camera_encoder", "fusion"))
        mand = chain.last_mandatory
        # the mandatory set is out after the encoders + its own decode when the fusion head publishes it first,
        # else with the whole frame
        mand_s = float(mand.meta["stage_s"]["fusion_mandatory"]) if mand is not None else decode_s
        gt = scene.truth[det.stamp_ns]
        g2e = np.linalg.inv(pose_matrix(meta["t"], meta["q"]))
        boxes = det.boxes  # global: tracked, and (ROI frames) the coasted ones the frame did not look at
        pred_xy = np.array([(g2e[:3, :3] @ np.asarray(b.center, float) + g2e[:3, 3])[:2] for b in boxes],
                           dtype=float).reshape(-1, 2)
        scores = np.array([b.score for b in boxes], dtype=float)
        matched = match_greedy(gt["boxes"][:, :2], gt["names"], pred_xy, [b.class_name for b in boxes], scores,
                               cfg.eval.match_distance_m)
        # class-agnostic too: for the mandatory set, an obstacle found under the wrong class is still found
        matched_any = match_greedy(gt["boxes"][:, :2], ["object"] * len(gt["names"]), pred_xy,
                                   ["object"] * len(boxes), scores, cfg.eval.match_distance_m)
        crit = gt["criticality"]
        # the selector's own guarantee, apart from the detector: is the object inside the frame's LiDAR ROIs?
        in_rois = (fast_points_in_rois(gt["boxes"][:, :2], np.asarray(plan.get("lidar_rois") or [], float)
                                       .reshape(-1, 5)) if is_roi_frame(plan) else np.ones(len(matched), bool))
        masks = {"all": np.ones(len(matched), bool), "geometry_critical": crit.geometry_critical,
                 "safety_critical": crit.safety_critical, "optional": ~crit.mandatory}
        kind = "keyframe" if meta.get("plan_keyframe") else ("full" if meta.get("plan_full_frame", True) else "roi")
        lidar_only = bool(meta.get("lidar_only"))
        out.append({
            "profile": profile, "scene": scene.name, "frame": k, "kind": kind, "sweeps": int(meta.get("sweeps") or 0),
            "resolution": float(plan.get("resolution_scale", 1.0)), "lidar_only": lidar_only,
            "lidar_ms": lidar_s * 1e3, "camera_ms": camera_s * 1e3, "decode_ms": decode_s * 1e3,
            "total_ms": (lidar_s + camera_s + decode_s) * 1e3,
            "critical_path_ms": (max(lidar_s, camera_s) + decode_s) * 1e3,
            "mandatory_path_ms": (max(lidar_s, camera_s) + mand_s) * 1e3, "mandatory_decode_ms": mand_s * 1e3,
            "decode_fraction": float(meta.get("decode_fraction") or 1.0),
            "points_kept": int(meta.get("lidar_points_kept") or 0), "points": int(meta.get("lidar_points") or 0),
            "camera_pixels_fraction": 0.0 if lidar_only else float(meta.get("camera_pixels_fraction", 1.0)),
            "lidar_rois": int(meta.get("lidar_roi_count") or 0), "mandatory_rois": int(meta.get("mandatory_roi_count") or 0),
            "matched": {b: [int(matched[masks[b]].sum()), int(masks[b].sum())] for b in BUCKETS},
            "matched_any_class": {b: int(matched_any[masks[b]].sum()) for b in BUCKETS},
            "in_rois": {b: int(in_rois[masks[b]].sum()) for b in BUCKETS},
            "mandatory_misses": _misses(gt, crit.mandatory & ~matched, boxes, pred_xy),
        })
    if len(out) != len(scene.frame_stamps):
        raise RuntimeError(f"{profile} on {scene.name}: {len(out)} of {len(scene.frame_stamps)} frames came out "
                           f"({dict(chain.counter.counts)})")
    return out


def _misses(gt: dict, missed: np.ndarray, boxes: list, pred_xy: np.ndarray) -> list:
    """Each missed mandatory object with the nearest box the frame output (class, score, distance): a wrong
    class at the right place reads differently from nothing there."""
    out = []
    for j in np.flatnonzero(missed):
        g = gt["boxes"][j]
        rec = {"class": gt["names"][j], "xy": [round(float(g[0]), 1), round(float(g[1]), 1)],
               "speed_mps": round(float(np.hypot(*np.nan_to_num(g[7:9]))), 1), "nearest": None}
        if len(pred_xy):
            d = np.hypot(*(pred_xy - g[:2]).T)
            i = int(np.argmin(d))
            rec["nearest"] = [boxes[i].class_name, round(float(boxes[i].score), 2), round(float(d[i]), 1)]
        out.append(rec)
    return out


def aggregate(records: list) -> dict:
    out = {}
    for prof in dict.fromkeys(r["profile"] for r in records):
        rs = [r for r in records if r["profile"] == prof]
        rec = {}
        for b in BUCKETS:
            m = sum(r["matched"][b][0] for r in rs)
            n = sum(r["matched"][b][1] for r in rs)
            m_any = sum(r["matched_any_class"][b] for r in rs)
            in_rois = sum(r["in_rois"][b] for r in rs)
            rec[b] = {"recall": m / n if n else None, "matched": m, "objects": n,
                      "recall_any_class": m_any / n if n else None, "matched_any_class": m_any,
                      "roi_coverage": in_rois / n if n else None, "in_rois": in_rois}
        kinds = {}
        for kind in ("keyframe", "full", "roi"):
            ks = [r for r in rs if r["kind"] == kind]
            if ks:
                kinds[kind] = {"frames": len(ks), **{f"{k}_mean": float(np.mean([r[k] for r in ks]))
                                                     for k in ("total_ms", "critical_path_ms", "lidar_ms",
                                                               "camera_ms", "decode_ms", "mandatory_path_ms",
                                                               "decode_fraction")}}
        out[prof] = {"frames": len(rs), "recall": rec, "by_kind": kinds,
                     "total_ms_mean": float(np.mean([r["total_ms"] for r in rs])),
                     "total_ms_p95": float(np.percentile([r["total_ms"] for r in rs], 95)),
                     "critical_path_ms_mean": float(np.mean([r["critical_path_ms"] for r in rs])),
                     "mandatory_path_ms_mean": float(np.mean([r["mandatory_path_ms"] for r in rs])),
                     "stage_ms_mean": {k: float(np.mean([r[k] for r in rs])) for k in ("lidar_ms", "camera_ms",
                                                                                        "decode_ms")},
                     "lidar_only_frames": int(sum(r["lidar_only"] for r in rs)),
                     "sweeps_mean": float(np.mean([r["sweeps"] for r in rs]))}
    return out
