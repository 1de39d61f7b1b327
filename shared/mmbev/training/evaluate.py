"""Offline accuracy of the trained detectors on held-out synthetic worlds (evaluation seeds, never trained on).

    python -m mmbev.training.evaluate --seeds 0 1 2 --duration 2.0 --out out/model-eval

For each (scenario, seed) world: its nuScenes export (export_for_eval: the writer on world.stream without camera
files, `duration` seconds, so a keyframe every 0.5 s) gives the sample tokens and the devkit ground truth; the model input of each keyframe is
rendered from the same world at the keyframe's LiDAR stamp (data.build_sample: six cameras at the network size,
up to --sweeps (default 10) ego-motion compensated sweeps; the first keyframes of a world have fewer sweeps behind them, as a
service that just started would). Both models see the same inputs.

Reported per model (fusion and LiDAR-only side by side):
- recall of the scored ground truth (the ten classes, BEV range <= 50 m, >= 1 LiDAR point in the keyframe sweep),
  a match = a detection of the same class with its BEV centre within eval.match_distance_m (greedy by score,
  mmbev.evaluation.matching.match_greedy): all / geometry-critical / safety-critical / mandatory / optional
  (mmbev.coordinator.criticality.classify with the ego speed of world.ego_state and the ground truth's object velocities,
  relative velocity = object - ego, ego axes), per class, per range bucket (0-20, 20-35, 35-50 m), per scenario;
  and the precision of the detections at the same score threshold;
- the devkit's mAP / NDS (and its own bucketed recall, a cross-check) from mmbev.evaluation.nuscenes.evaluate on one
  dataset that merges the worlds' exports, the detections written in the nuScenes results format (global frame:
  ego-frame boxes moved with the keyframe's LIDAR_TOP ego pose, velocity rotated to global);
- with --tracking, the devkit's tracking metrics (AMOTA, AMOTP, MOTA, ID switches; mmbev.evaluation.tracking) of
  offline tracks: each world's keyframe detections at the mesh's score threshold (detector.score_threshold) run
  through the fusion head's tracker (mmbev.stages.fusion.tracking.Tracker) in time order, written as nuScenes
  tracking results (tracking-results-<model>.json, tracking_id = the track). Keyframes are 0.5 s apart here, so
  the tracker associates at 2 Hz, not at the mesh's frame rate.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from mmbev.core.classes import CLASSES, default_attribute
from mmbev.core.progress import Progress
from mmbev.config.schema import Config, load_config
from mmbev.coordinator.criticality import classify
from mmbev.core.geometry import quat_to_rotmat, quat_to_yaw, rotmat_to_quat, yaw_to_quat
from mmbev.core.sensors import LIDAR, EgoPose
from mmbev.core.tokens import sample_token
from mmbev.model.bevfusion import NetworkConfig
from mmbev.training.data import EVAL_SEEDS, SampleSpec, build_sample, detect, lidar_stamps, make_world  # noqa: F401

SCENARIOS = ("urban", "highway", "intersection", "parking", "closerange", "crossing")  # crossing: never in training
RANGE_BUCKETS_M = ((0.0, 20.0), (20.0, 35.0), (35.0, 50.0))
MOVING_SPEED_MPS = 0.2  # the exporter's threshold for a "moving" attribute
DEFAULT_EXPORTS = Path("out") / "eval-exports"  # under the working folder
MERGED_TABLES_SKIP = ("splits.json",)
DEVKIT_SCORE_FLOOR = 0.05
OPERATING_POINTS = (0.1, 0.2, 0.3, 0.4, 0.5)


# --------------------------------------------------------------------------------------------- running a model
def ego_boxes_to_results(boxes: np.ndarray, scores: np.ndarray, labels: np.ndarray, ego_pose: EgoPose,
                         token: str) -> list[dict]:
    """Ego-frame detections -> nuScenes results entries (global frame, velocity rotated to global)."""
    rot = quat_to_rotmat(ego_pose.rotation)
    trans = np.asarray(ego_pose.translation, dtype=float)
    out = []
    for b, s, lab in zip(boxes, scores, labels):
        name = CLASSES[int(lab)]
        center = rot @ b[:3] + trans
        box_rot = rot @ quat_to_rotmat(yaw_to_quat(float(b[6])))
        vel = rot[:2, :2] @ np.nan_to_num(b[7:9])
        moving = float(np.hypot(*vel)) > MOVING_SPEED_MPS
        out.append({"sample_token": token, "translation": [float(v) for v in center],
                    "size": [float(v) for v in b[3:6]], "rotation": [float(v) for v in rotmat_to_quat(box_rot)],
                    "velocity": [float(v) for v in vel], "detection_name": name,
                    "detection_score": float(s), "attribute_name": default_attribute(name, moving)})
    return out


# ------------------------------------------------------------------------------------------ held-out frames
def keyframes(world, duration_s: float) -> list[tuple[int, int, int]]:
    """(sample index k, LiDAR stamp, sweep index in the world's LiDAR schedule) of the world's LiDAR keyframes
    within duration_s, in time order."""
    stamps = lidar_stamps(world)
    t_end = stamps[0] + int(duration_s * 1e9) if stamps else 0
    out = []
    for i, t in enumerate(stamps):
        if t > t_end:
            break
        # The world decides which sweeps are keyframes (the nuScenes samples its export writes); ask it.
        k = world._key_lookup.get((LIDAR, int(t)))
        if k is not None:
            out.append((int(k), int(t), i))
    return out


def export_sample_tokens(dataroot: Path, version: str = "v1.0-mmbev") -> set:
    return {row["token"] for row in json.loads((Path(dataroot) / version / "sample.json").read_text())}


def heldout_frames(scenario: str, seed: int, duration_s: float, cfg: NetworkConfig, n_sweeps: int = 5,
                   only_tokens: Optional[set] = None) -> list[dict]:
    """Every keyframe of one evaluation world as {"token", "sample", "ego_state", ...} (model input + GT);
    with only_tokens, just the keyframes whose sample token is in it (the samples of the world's export)."""
    if int(seed) not in EVAL_SEEDS:
        raise ValueError(f"seed {seed} is not an evaluation seed ({EVAL_SEEDS.start}..{EVAL_SEEDS.stop - 1})")
    world = make_world(scenario, seed, cfg)
    frames = []
    for k, stamp, sweep_index in keyframes(world, duration_s):
        if only_tokens is not None and sample_token(world.scene, k) not in only_tokens:
            continue
        spec = SampleSpec(scenario, int(seed), sweep_index, min(n_sweeps, sweep_index + 1))
        sample = build_sample(world, spec, cfg)
        frames.append({"scenario": scenario, "seed": int(seed), "k": k, "token": sample_token(world.scene, k),
                       "stamp_ns": stamp, "n_sweeps": spec.n_sweeps, "sample": sample,
                       "ego_state": world.ego_state(stamp)})
    return frames


# -------------------------------------------------------------------------------------------------- scoring
def frame_ground_truth(frame: dict, cfg: Config) -> dict:
    """The scored GT of a frame (within eval.max_range_m; the sample already holds only boxes with points) and
    its criticality."""
    s = frame["sample"]
    boxes, labels = np.asarray(s["boxes"], float).reshape(-1, 9), np.asarray(s["labels"], np.int64)
    rng = np.hypot(boxes[:, 0], boxes[:, 1])
    keep = rng <= cfg.eval.max_range_m
    boxes, labels, rng = boxes[keep], labels[keep], rng[keep]
    ego = frame["ego_state"]
    yaw = quat_to_yaw(ego.pose.rotation)
    c, sn = np.cos(-yaw), np.sin(-yaw)
    ego_vel = np.array([[c, -sn], [sn, c]]) @ np.asarray(ego.velocity, float)[:2]  # ego axes
    obj_vel = np.nan_to_num(boxes[:, 7:9])  # unknown velocity: treated as standing still
    names = [CLASSES[i] for i in labels]
    crit = classify(boxes[:, :2], obj_vel - ego_vel, names, float(ego.speed), cfg.criticality)
    return {"boxes": boxes, "labels": labels, "names": names, "range_m": rng, "criticality": crit}


def _ratio(found: int, total: int) -> Optional[float]:
    return found / total if total else None


def _summary(matched: np.ndarray, mask: np.ndarray) -> dict:
    total = int(mask.sum())
    found = int((matched & mask).sum())
    return {"recall": _ratio(found, total), "matched": found, "objects": total}


def score_frames(frames: Sequence[dict], detections: Sequence[tuple], cfg: Config) -> dict:
    """Recall per bucket / class / range / scenario and precision, over frames with their detections."""
    from mmbev.evaluation.matching import match_greedy

    rows = {"matched": [], "geometry_critical": [], "safety_critical": [], "range_m": [], "names": [],
            "scenario": []}
    tp = n_det = 0
    for frame, (boxes, scores, labels) in zip(frames, detections):
        gt = frame_ground_truth(frame, cfg)
        pred_names = [CLASSES[i] for i in labels]
        matched = match_greedy(gt["boxes"][:, :2], gt["names"], boxes[:, :2], pred_names, scores,
                               cfg.eval.match_distance_m)
        # Precision at the same threshold: a detection is true when it can take an unmatched GT box of its class
        # within the distance (GT beyond max range or without points counts neither way: those detections are
        # left out of the count when they lie beyond max range).
        in_range = np.hypot(boxes[:, 0], boxes[:, 1]) <= cfg.eval.max_range_m
        n_det += int(in_range.sum())
        tp += int(matched.sum())
        rows["matched"].append(matched)
        rows["geometry_critical"].append(gt["criticality"].geometry_critical)
        rows["safety_critical"].append(gt["criticality"].safety_critical)
        rows["range_m"].append(gt["range_m"])
        rows["names"].extend(gt["names"])
        rows["scenario"].extend([frame["scenario"]] * len(gt["names"]))
    matched = np.concatenate(rows["matched"]) if rows["matched"] else np.zeros(0, bool)
    geo = np.concatenate(rows["geometry_critical"]) if rows["geometry_critical"] else np.zeros(0, bool)
    saf = np.concatenate(rows["safety_critical"]) if rows["safety_critical"] else np.zeros(0, bool)
    rng = np.concatenate(rows["range_m"]) if rows["range_m"] else np.zeros(0)
    names = np.asarray(rows["names"], dtype=object)
    scen = np.asarray(rows["scenario"], dtype=object)
    everything = np.ones(len(matched), bool)
    return {
        "buckets": {"all": _summary(matched, everything), "geometry_critical": _summary(matched, geo),
                    "safety_critical": _summary(matched, saf), "mandatory": _summary(matched, geo | saf),
                    "optional": _summary(matched, ~(geo | saf))},
        "per_class": {c: _summary(matched, names == c) for c in CLASSES if np.any(names == c)},
        "per_range": {f"{lo:g}-{hi:g}m": _summary(matched, (rng >= lo) & (rng < hi) if hi < 50 else
                                                  (rng >= lo) & (rng <= hi)) for lo, hi in RANGE_BUCKETS_M},
        "per_scenario": {s: _summary(matched, scen == s) for s in SCENARIOS if np.any(scen == s)},
        "precision": {"detections_within_range": n_det, "true_positives": tp, "precision": _ratio(tp, n_det)},
        "frames": len(frames),
    }


# --------------------------------------------------------------------------------- devkit on the merged export
def export_for_eval(scenario: str, seed: int, duration_s: float, cache_dir: Path) -> Path:
    """The world's nuScenes export WITHOUT camera files (the devkit's detection eval reads the samples, ego poses
    and annotations only; the model's camera input is rendered separately), cached under cache_dir by scenario,
    seed, duration and the world's code version (nuscenes_io.cache.code_version). Written to a temporary folder
    and renamed into place. Rendering the cameras at 1600x900 as `mmbev export` does costs ~10x more here."""
    import shutil
    import tempfile

    from mmbev.nuscenes_io.cache import code_version
    from mmbev.nuscenes_io.writer import write_nuscenes
    from mmbev.sim import World

    cache_dir = Path(cache_dir)
    final = cache_dir / f"lidaronly-{scenario}-{int(seed)}-{float(duration_s):g}-{code_version(scenario)}"
    if final.is_dir():
        return final
    cache_dir.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=cache_dir))
    try:
        world = World(scenario, seed)
        write_nuscenes(world.stream(duration_s, cameras=False), world.rig, tmp, scene=world.scene,
                       description=f"mmbev synthetic scenario {scenario}, seed {seed}, {duration_s:g} s (no cameras)",
                       overwrite=True)
        try:
            os.rename(tmp, final)
        except OSError:
            if not final.is_dir():
                raise
            shutil.rmtree(tmp)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def merge_exports(roots: Sequence[Path], out_root: Path, version: str = "v1.0-mmbev") -> Path:
    """One nuScenes dataset holding every scene of the given single-scene exports: the tables concatenated
    (shared rows - category, attribute, visibility, sensor, map - once by token; a map's log list merged),
    one custom split naming every scene, the velocity sidecars merged, the sensor files symlinked."""
    out_root = Path(out_root)
    tables: dict[str, dict] = {}
    splits: dict[str, list] = {}
    velocities: dict = {}
    for root in roots:
        root = Path(root)
        for path in sorted((root / version).glob("*.json")):
            if path.name in MERGED_TABLES_SKIP:
                for name, scenes in json.loads(path.read_text()).items():
                    splits.setdefault(name, []).extend(s for s in scenes if s not in splits.get(name, []))
                continue
            rows = tables.setdefault(path.stem, {})
            for row in json.loads(path.read_text()):
                have = rows.get(row["token"])
                if have is None:
                    rows[row["token"]] = row
                elif path.stem == "map":
                    have["log_tokens"] = sorted(set(have["log_tokens"]) | set(row["log_tokens"]))
        sidecar = root / "velocities.json"
        if sidecar.is_file():
            velocities.update(json.loads(sidecar.read_text()))
        for folder in ("samples", "sweeps"):
            for f in (root / folder).rglob("*"):
                if f.is_file():
                    link = out_root / f.relative_to(root)
                    link.parent.mkdir(parents=True, exist_ok=True)
                    if not link.exists():
                        os.symlink(f.resolve(), link)
    (out_root / version).mkdir(parents=True, exist_ok=True)
    for name, rows in tables.items():
        (out_root / version / f"{name}.json").write_text(json.dumps(list(rows.values())))
    (out_root / version / "splits.json").write_text(json.dumps(splits))
    if velocities:
        (out_root / "velocities.json").write_text(json.dumps(velocities))
    return out_root


def offline_tracks(frames: Sequence[dict], results: dict, score_threshold: float) -> dict:
    """{sample_token: [(detection-results box, tracking id), ...]}: each world's keyframe detections (the results
    entries, global frame) at or above score_threshold through the fusion head's tracker, in time order; a box's
    velocity becomes its track's."""
    from mmbev.core.sensors import Box3D
    from mmbev.evaluation.tracking import track_boxes

    by_world: dict = {}
    for f in frames:
        by_world.setdefault((f["scenario"], f["seed"]), []).append(f)
    out = {}
    for world_frames in by_world.values():
        kept = {f["token"]: [r for r in results[f["token"]] if r["detection_score"] >= score_threshold]
                for f in world_frames}
        boxes = [(f["stamp_ns"], [Box3D(r["detection_name"], np.array(r["translation"], float),
                                        np.array(r["size"], float), quat_to_yaw(np.array(r["rotation"], float)),
                                        np.array(r["velocity"], float), score=r["detection_score"])
                                  for r in kept[f["token"]]])
                 for f in world_frames]
        for f, tracked in zip(world_frames, track_boxes(boxes)):
            out[f["token"]] = [(dict(r, velocity=[float(v) for v in np.asarray(b.velocity, float)[:2]]),
                                str(b.track_id)) for r, b in zip(kept[f["token"]], tracked)]
    return out


def devkit_tracking_metrics(dataroot: Path, tracks: dict, use_camera: bool, out_path: Path) -> dict:
    from mmbev.evaluation.tracking import evaluate_tracking, tracking_document

    doc = tracking_document(tracks, {"use_camera": use_camera, "use_lidar": True, "use_radar": False,
                                     "use_map": False, "use_external": False})
    out_path.write_text(json.dumps(doc))
    return evaluate_tracking(dataroot, out_path)


def devkit_metrics(dataroot: Path, results: dict, use_camera: bool, cfg: Config, out_path: Path,
                   eval_set: Optional[str] = None, version: Optional[str] = None) -> dict:
    from mmbev.evaluation.nuscenes import evaluate

    doc = {"meta": {"use_camera": use_camera, "use_lidar": True, "use_radar": False, "use_map": False,
                    "use_external": False}, "results": results}
    out_path.write_text(json.dumps(doc))
    return evaluate(dataroot, out_path, cfg, eval_set=eval_set, version=version)


def real_frames(reader, tokens: Sequence[str], cfg: NetworkConfig, n_sweeps: int) -> list[dict]:
    """The keyframes of a real nuScenes split as heldout_frames' dicts (realdata.sample_from_nuscenes: up to
    n_sweeps LIDAR_TOP sweeps; the ego state from the dataset's ego poses). "scenario" is the scene name."""
    from mmbev.training.realdata import sample_from_nuscenes

    frames = []
    for k, tok in enumerate(tokens):
        sample, _ = sample_from_nuscenes(reader, tok, cfg, n_sweeps)
        frames.append({"scenario": reader._scene[reader._get_sample(tok)["scene_token"]]["name"], "seed": None,
                       "k": k, "token": tok, "stamp_ns": int(sample["stamp_ns"]),
                       "n_sweeps": int(len(np.unique(sample["points"][:, 4]))), "sample": sample,
                       "ego_state": reader.ego_state(tok)})
    return frames


# ------------------------------------------------------------------------------------------------- reporting
def _pct(v) -> str:
    return "-" if v is None else f"{100 * v:.1f}%"


def markdown_report(report: dict) -> str:
    models = list(report["models"])
    if "dataset" in report:
        what = (f"# Detector evaluation on nuScenes {report['version']}, split {report['split']}", "",
                f"{report['frames']} keyframes of {len(report['scenes'])} scenes of {report['dataset']}")
    else:
        what = ("# Detector evaluation on held-out synthetic worlds", "",
                f"{report['frames']} keyframes: scenarios {', '.join(report['scenarios'])}, seeds {report['seeds']}, "
                f"{report['duration_s']:g} s each")
    lines = [*what[:2], f"{what[2]}; score threshold {report['score_threshold']}; match = same class, "
             f"BEV centre within {report['match_distance_m']} m; GT within {report['max_range_m']} m with >= 1 "
             "LiDAR point.", ""]

    def table(title, key):
        keys = list(dict.fromkeys(k for m in models for k in report["models"][m]["recall"][key]))
        lines.extend([f"## {title}", "", "| | " + " | ".join(f"{m} recall" for m in models) + " | objects |",
                      "|---|" + "---|" * (len(models) + 1)])
        for k in keys:
            cells = [report["models"][m]["recall"][key].get(k, {}) for m in models]
            n = next((c["objects"] for c in cells if c), 0)
            lines.append(f"| {k} | " + " | ".join(f"{_pct(c.get('recall'))} ({c.get('matched', 0)})" for c in cells)
                         + f" | {n} |")
        lines.append("")

    table("Recall by criticality bucket", "buckets")
    table("Recall per class", "per_class")
    table("Recall per range bucket", "per_range")
    if "dataset" not in report:
        table("Recall per scenario", "per_scenario")
    lines.extend(["## Precision and devkit metrics", "",
                  "| | " + " | ".join(models) + " |", "|---|" + "---|" * len(models)])
    get = lambda m, *path: _dig(report["models"][m], path)
    for label, path, fmt in (("precision (same threshold)", ("recall", "precision", "precision"), _pct),
                             ("mAP", ("devkit", "nuscenes", "mAP"), _num), ("NDS", ("devkit", "nuscenes", "NDS"), _num),
                             ("mATE", ("devkit", "nuscenes", "tp_errors", "mATE"), _num),
                             ("mASE", ("devkit", "nuscenes", "tp_errors", "mASE"), _num),
                             ("mAOE", ("devkit", "nuscenes", "tp_errors", "mAOE"), _num),
                             ("mAVE", ("devkit", "nuscenes", "tp_errors", "mAVE"), _num),
                             ("devkit-side recall all", ("devkit", "criticality_recall", "buckets", "all", "recall"),
                              _pct),
                             ("AMOTA (offline tracks)", ("tracking", "tracking", "overall", "amota"), _num),
                             ("AMOTP (offline tracks)", ("tracking", "tracking", "overall", "amotp"), _num),
                             ("MOTA (offline tracks)", ("tracking", "tracking", "overall", "mota"), _num),
                             ("ID switches (offline tracks)", ("tracking", "tracking", "overall", "ids"), _count)):
        lines.append(f"| {label} | " + " | ".join(fmt(get(m, *path)) for m in models) + " |")
    lines.extend(["", "## Score threshold trade-off (recall all / geometry-critical / safety-critical, precision)", "",
                  "| threshold | " + " | ".join(models) + " |", "|---|" + "---|" * len(models)])
    for thr in dict.fromkeys(t for m in models for t in report["models"][m].get("operating_points", {})):
        cells = []
        for m in models:
            op = report["models"][m]["operating_points"].get(thr, {})
            cells.append(f"{_pct(op.get('all'))} / {_pct(op.get('geometry_critical'))} / "
                         f"{_pct(op.get('safety_critical'))}, P {_pct(op.get('precision'))}")
        lines.append(f"| {thr} | " + " | ".join(cells) + " |")
    lines.extend(["", "## Per-class AP (devkit)", "", "| class | " + " | ".join(models) + " |",
                  "|---|" + "---|" * len(models)])
    for c in CLASSES:
        lines.append(f"| {c} | " + " | ".join(_num(get(m, "devkit", "nuscenes", "per_class_ap", c)) for m in models)
                     + " |")
    lines.extend(["", f"Time: {report['timing_s']}", ""])
    return "\n".join(lines)


def _file_label(label: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "-" for c in label)


def _num(v) -> str:
    return "-" if v is None else f"{v:.3f}"


def _count(v) -> str:
    return "-" if v is None else f"{v:.0f}"


def _dig(d, path):
    for k in path:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def write_report(out: Path, report: dict, timing: dict) -> int:
    """report.json and report.md (also printed) under `out`, with the timings; exit code 0."""
    report["timing_s"] = timing
    (out / "report.json").write_text(json.dumps(report, indent=1, default=float))
    md = markdown_report(report)
    (out / "report.md").write_text(md)
    print(md)
    return 0


def score_models(report: dict, models: dict, frames: list, args, cfg: Config, timing: dict,
                 dataroot: Optional[Path], eval_set: Optional[str] = None, version: Optional[str] = None) -> None:
    """Run each model on the frames and put its recall, operating points and (with dataroot) devkit metrics into
    report["models"]."""
    cpu = torch.device("cpu")
    from mmbev.model import backends
    for label, (kind, model, precision) in models.items():
        t = time.perf_counter()
        # One pass, decoded down to DEVKIT_SCORE_FLOOR: the devkit ranks the low-score tail too (mAP integrates
        # over precision-recall), the recall figures keep the boxes at or above --score-threshold. Greedy NMS
        # never lets a lower box suppress a higher one, so filtering after it equals decoding at the threshold.
        with Progress(f"{label} inference", total=len(frames), unit="frames") as bar:
            ranked = []
            for f in frames:
                with backends.autocast(cpu, precision):
                    ranked.append(detect(model, f["sample"], min(DEVKIT_SCORE_FLOOR, args.score_threshold)))
                bar.update()
        timing[f"{label}_inference"] = round(time.perf_counter() - t, 1)
        dets = [(b[s >= args.score_threshold], s[s >= args.score_threshold], lab[s >= args.score_threshold])
                for b, s, lab in ranked]
        entry = {"recall": score_frames(frames, dets, cfg), "operating_points": {}}
        for thr in OPERATING_POINTS:  # the recall / precision trade-off of the same detections
            at = [(b[sc >= thr], sc[sc >= thr], lab[sc >= thr]) for b, sc, lab in ranked]
            rep = score_frames(frames, at, cfg)
            entry["operating_points"][f"{thr:g}"] = {
                "all": rep["buckets"]["all"]["recall"], "geometry_critical": rep["buckets"]["geometry_critical"]["recall"],
                "safety_critical": rep["buckets"]["safety_critical"]["recall"],
                "precision": rep["precision"]["precision"]}
        if dataroot is not None:
            t = time.perf_counter()
            results = {f["token"]: ego_boxes_to_results(*d, f["ego_state"].pose, f["token"])
                       for f, d in zip(frames, ranked)}
            entry["devkit"] = devkit_metrics(dataroot, results, kind == "fusion", cfg,
                                             args.out / f"results-{_file_label(label)}.json", eval_set, version)
            entry["devkit"].get("nuscenes", {}).pop("devkit_summary", None)
            timing[f"{label}_devkit"] = round(time.perf_counter() - t, 1)
            if getattr(args, "tracking", False):
                t = time.perf_counter()
                tracks = offline_tracks(frames, results, cfg.detector.score_threshold)
                entry["tracking"] = devkit_tracking_metrics(
                    dataroot, tracks, kind == "fusion", args.out / f"tracking-results-{_file_label(label)}.json")
                entry["tracking"]["tracking"].pop("devkit_summary", None)
                entry["tracking"]["score_threshold"] = cfg.detector.score_threshold
                timing[f"{label}_tracking"] = round(time.perf_counter() - t, 1)
        report["models"][label] = entry


def _evaluate_real(args, cfg: Config, reader, scenes: list, models: dict, model_cfg: NetworkConfig) -> int:
    """evaluate's --dataset path: the split's real keyframes, scored like the held-out worlds; the devkit's
    mAP / NDS when the split is a nuScenes split (the devkit resolves only those), else skipped with a note."""
    from mmbev.training.realdata import split_tokens

    timing: dict = {}
    tokens = split_tokens(reader, scenes)
    t = time.perf_counter()
    with Progress("build real keyframes", total=len(tokens), unit="frames") as bar:
        frames = []
        for tok in tokens:
            frames.extend(real_frames(reader, [tok], model_cfg, args.sweeps))
            bar.update()
    timing["build_inputs"] = round(time.perf_counter() - t, 1)
    from nuscenes.utils.splits import create_splits_scenes

    devkit = not args.no_devkit and args.split in create_splits_scenes()
    if not args.no_devkit and not devkit:
        print(f"note: split {args.split!r} is not a nuScenes split, so the devkit's mAP / NDS is skipped "
              "(recall is scored)")
    report = {"dataset": str(reader.dataroot), "version": reader.version, "split": args.split, "scenes": scenes,
              "frames": len(frames), "score_threshold": args.score_threshold,
              "match_distance_m": cfg.eval.match_distance_m, "max_range_m": cfg.eval.max_range_m,
              "sweeps_per_frame": [f["n_sweeps"] for f in frames], "models": {}}
    score_models(report, models, frames, args, cfg, timing, reader.dataroot if devkit else None,
                 eval_set=args.split, version=reader.version)
    return write_report(args.out, report, timing)


def main(argv=None) -> int:
    from mmbev.config.schema import schema_default
    from mmbev.model.weights import load_weights

    p = argparse.ArgumentParser(prog="python -m mmbev.training.evaluate", description=__doc__.splitlines()[0])
    p.add_argument("--dataset", default=None, metavar="nuscenes:DIR",
                   help="score a real nuScenes-format dataset's split instead of held-out synthetic worlds")
    p.add_argument("--split", default="val", help="with --dataset: a nuScenes split (val, mini_val, ...), 'all' "
                                                  "or a comma-separated scene list")
    p.add_argument("--version", default=None, help="with --dataset: the version folder (default: the only one)")
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="score this training checkpoint (mmbev train's OUT/checkpoint.pt) instead of --models")
    p.add_argument("--scenarios", nargs="+", default=list(SCENARIOS))
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="evaluation seeds (0..99)")
    p.add_argument("--duration", type=float, default=2.0, help="seconds of each world (a keyframe every 0.5 s)")
    p.add_argument("--models", nargs="+", choices=("fusion", "lidar"), default=["fusion", "lidar"])
    p.add_argument("--weights-dir", type=Path, default=None, help="default: the shipped model/weights/")
    p.add_argument("--score-threshold", type=float, default=0.1)
    p.add_argument("--sweeps", type=int, default=schema_default("pipeline.sweeps"),
                   help="LiDAR sweeps per frame (fewer on a world's first frames)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--exports", type=Path, default=DEFAULT_EXPORTS, help="where the worlds' exports are cached")
    p.add_argument("--out", type=Path, default=Path("out/model-eval"))
    p.add_argument("--no-devkit", action="store_true", help="skip the exports and the devkit mAP / NDS")
    p.add_argument("--tracking", action="store_true",
                   help="also track each world's keyframe detections with the fusion head's tracker and report the "
                        "devkit's tracking metrics (AMOTA, AMOTP, ID switches); writes tracking-results-<model>.json")
    p.add_argument("--variants", nargs="+", default=["torch-fp32"],
                   help="how each model runs, side by side on the same frames: torch-fp32, torch-fp16 (autocast, "
                        "the GPU's half precision; ~200x slower on a CPU), torch-fp16emu (autocast's fp16 rounding "
                        "emulated at fp32 speed, backends.emulate_fp16), onnxruntime-fp32 (the exported subgraphs)")
    args = p.parse_args(argv)
    if args.tracking and args.no_devkit:
        p.error("--tracking needs the exports and the devkit (drop --no-devkit)")
    known = ("torch-fp32", "torch-fp16", "torch-fp16emu", "onnxruntime-fp32")
    bad = [v for v in args.variants if v not in known]
    if bad:
        p.error(f"unknown variant(s) {', '.join(bad)}: {', '.join(known)}")
    torch.set_num_threads(args.threads)
    cfg = load_config()
    reader = scenes = None
    if args.dataset is not None:
        from mmbev.training.realdata import open_dataset, split_scenes
        from mmbev.nuscenes_io.reader import DatasetError

        try:
            reader = open_dataset(args.dataset, args.version)
            scenes = split_scenes(reader, args.split)
        except DatasetError as e:
            print(f"python -m mmbev.training.evaluate: {e}", file=sys.stderr)
            return 2
    args.out.mkdir(parents=True, exist_ok=True)
    timing = {}
    from mmbev.model import backends
    models = {}  # label -> (kind, model, precision)
    cpu = torch.device("cpu")
    if args.checkpoint is not None:
        from mmbev.training.train import load_model

        model = load_model(args.checkpoint)
        kind = "fusion" if model.cfg.use_camera else "lidar"
        models[f"{kind} {args.checkpoint}"] = (kind, model, "fp32")
    for k in ([] if args.checkpoint is not None else args.models):
        path = None if args.weights_dir is None else args.weights_dir / f"{k}.pt"
        for variant in args.variants:
            backend, precision = variant.split("-")
            model = load_weights(k, path)[0]
            if precision == "fp16emu":
                model, precision = backends.emulate_fp16(model), "fp32"
            if backend != "torch":
                wid = backends.weights_id(path, k)
                backends.attach(model, backend, cpu, precision, backends.engine_folder("", k, wid) / "eval", k, wid,
                               args.threads)
            models[k if len(args.variants) == 1 else f"{k} {variant}"] = (k, model, precision)
    model_cfg = next(iter(models.values()))[1].cfg
    dataroot, roots = None, {}
    if reader is not None:
        return _evaluate_real(args, cfg, reader, scenes, models, model_cfg)
    if not args.no_devkit:
        t = time.perf_counter()
        with Progress("export held-out scenes (no cameras)", total=len(args.scenarios) * len(args.seeds),
                      unit="scenes") as bar:
            roots = {}
            for sc in args.scenarios:
                for seed in args.seeds:
                    roots[(sc, seed)] = export_for_eval(sc, seed, args.duration, args.exports)
                    bar.update()
        key = hashlib.sha256("|".join(sorted(r.name for r in roots.values())).encode()).hexdigest()[:12]
        dataroot = args.exports / f"merged-{key}"
        if not dataroot.is_dir():
            merge_exports(list(roots.values()), dataroot)
        timing["exports"] = round(time.perf_counter() - t, 1)
    t = time.perf_counter()
    frames = []
    with Progress("render held-out keyframes", total=len(args.scenarios) * len(args.seeds), unit="scenes") as bar:
        for scenario in args.scenarios:
            for seed in args.seeds:
                root = roots.get((scenario, seed))
                frames.extend(heldout_frames(scenario, seed, args.duration, model_cfg,
                                             n_sweeps=args.sweeps,
                                             only_tokens=export_sample_tokens(root) if root is not None else None))
                bar.update()
    timing["render_inputs"] = round(time.perf_counter() - t, 1)
    report = {"scenarios": args.scenarios, "seeds": args.seeds, "duration_s": args.duration,
              "frames": len(frames), "score_threshold": args.score_threshold,
              "match_distance_m": cfg.eval.match_distance_m, "max_range_m": cfg.eval.max_range_m,
              "sweeps_per_frame": [f["n_sweeps"] for f in frames], "models": {}}
    score_models(report, models, frames, args, cfg, timing, dataroot)
    return write_report(args.out, report, timing)


if __name__ == "__main__":
    raise SystemExit(main())
