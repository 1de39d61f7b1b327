"""Evaluation of nuScenes-format detection results: the devkit's mAP / NDS (its official detection eval, on the
split's samples) beside the criticality-bucketed recall (evaluation.matching), over a dataset (evaluation.dataset)
and a validated results document (evaluation.documents)."""
from __future__ import annotations

import contextlib
import io
import json
import math
import os
import tempfile
from typing import Mapping, Optional, Sequence

import numpy as np

from mmbev.core.classes import detection_class
from mmbev.config.schema import Config
from mmbev.coordinator.criticality import BUCKETS
from mmbev.evaluation.dataset import EgoPoseIndex, EvaluationError, load_split, load_velocity_sidecar
from mmbev.evaluation.documents import load_results
from mmbev.evaluation.matching import bucketed_recall
from mmbev.transport.documents import meta_flags

DETECTION_CONFIG = "detection_cvpr_2019"

# ----------------------------------------------------------------------------------------------------------------
# nuScenes detection metrics (the official devkit)
# ----------------------------------------------------------------------------------------------------------------

def json_safe(value):
    """NaN / inf -> None, recursively, so the written metrics are strict JSON."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.generic):
        return json_safe(value.item())
    return value


def _metrics_without_predictions(detection_cfg) -> dict:
    """The devkit's metrics when no box was predicted at all. DetectionEval itself cannot run then (its box
    filter looks for a first box to learn the class field), so score every class the way its accumulate()
    scores a class without predictions: DetectionMetricData.no_predictions()."""
    from nuscenes.eval.detection.algo import calc_ap, calc_tp
    from nuscenes.eval.detection.constants import TP_METRICS
    from nuscenes.eval.detection.data_classes import DetectionMetricData, DetectionMetrics

    metrics = DetectionMetrics(detection_cfg)
    empty = DetectionMetricData.no_predictions()
    for name in detection_cfg.class_names:
        for dist_th in detection_cfg.dist_ths:
            metrics.add_label_ap(name, dist_th, calc_ap(empty, detection_cfg.min_recall, detection_cfg.min_precision))
        for metric in TP_METRICS:
            skip = (name == "traffic_cone" and metric in ("attr_err", "vel_err", "orient_err")) or \
                   (name == "barrier" and metric in ("attr_err", "vel_err"))
            metrics.add_label_tp(name, metric, math.nan if skip else calc_tp(empty, detection_cfg.min_recall, metric))
    metrics.add_runtime(0.0)
    return metrics.serialize()


def detection_metrics(nusc, results_doc: Mapping, eval_set: str, split_tokens: Sequence[str]) -> dict:
    """The devkit's DetectionEval (detection_cvpr_2019, no curves) on the split's samples of results_doc.
    Only the split's samples are handed over: the devkit demands that the predicted and GT sample sets agree."""
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.detection.evaluate import DetectionEval

    detection_cfg = config_factory(DETECTION_CONFIG)
    split_doc = {"meta": dict(results_doc["meta"]),
                 "results": {t: results_doc["results"][t] for t in split_tokens}}
    if not any(split_doc["results"].values()):
        return _metrics_without_predictions(detection_cfg)
    has_gt = any(detection_class(nusc.get("sample_annotation", a)["category_name"])
                 for t in split_tokens for a in nusc.get("sample", t)["anns"])
    if not has_gt:
        raise EvaluationError(f"split {eval_set!r} has no ground-truth boxes of the ten classes; "
                              "nuScenes metrics are undefined")
    return run_devkit_eval(split_doc, "detection", lambda result_path, out: DetectionEval(
        nusc, config=detection_cfg, result_path=result_path, eval_set=eval_set, output_dir=out,
        verbose=False).main(plot_examples=0, render_curves=False))


def run_devkit_eval(split_doc: Mapping, what: str, evaluate) -> dict:
    """evaluate(result_path, output_dir) -> the devkit's summary, run on split_doc written to a temporary results
    file with the devkit's prints captured (it prints its summary and tqdm bars regardless of verbose). The results
    are validated before, so a failure here is a dataset or a case the devkit cannot score: EvaluationError."""
    with tempfile.TemporaryDirectory(prefix=f"mmbev-{what}-") as tmp:
        result_path = os.path.join(tmp, "results.json")
        with open(result_path, "w") as f:
            json.dump(split_doc, f)
        captured = io.StringIO()
        try:
            with contextlib.redirect_stdout(captured), contextlib.redirect_stderr(captured):
                summary = evaluate(result_path, os.path.join(tmp, "out"))
        except Exception as e:  # noqa: BLE001 - whatever the devkit raises, said with its type
            raise EvaluationError(f"the devkit's {what} eval failed: {type(e).__name__}: {e}") from e
    summary.pop("meta", None)
    return summary


def summarize_detection_metrics(summary: Mapping) -> dict:
    """The headline numbers of a devkit metrics summary, plus the summary itself (NaN -> null)."""
    names = {"trans_err": "mATE", "scale_err": "mASE", "orient_err": "mAOE", "vel_err": "mAVE", "attr_err": "mAAE"}
    return json_safe({
        "mAP": summary["mean_ap"],
        "NDS": summary["nd_score"],
        "tp_errors": {names[k]: v for k, v in summary["tp_errors"].items()},
        "per_class_ap": dict(summary["mean_dist_aps"]),
        "per_class_tp_errors": {c: dict(v) for c, v in summary["label_tp_errors"].items()},
        "devkit_summary": dict(summary),
    })


def evaluate(dataroot, results_path, cfg: Config, eval_set: Optional[str] = None,
             version: Optional[str] = None, progress=None) -> dict:
    """Everything `mmbev eval` reports, as a JSON-ready dict. Raises EvaluationError on bad input. progress: a
    callable(step, of, what) told each phase as it starts (the devkit's own bars are silenced)."""
    def phase(k: int, what: str) -> None:
        if progress is not None:
            progress(k, 4, what)
    phase(1, f"loading the dataset {dataroot}")
    nusc, eval_set, split_tokens = load_split(dataroot, version, eval_set)
    phase(2, f"reading the results {results_path}")
    results_doc = load_results(results_path, {s["token"] for s in nusc.sample}, split_tokens)
    phase(3, f"the devkit's detection metrics over {len(split_tokens)} samples")
    nuscenes_metrics = summarize_detection_metrics(detection_metrics(nusc, results_doc, eval_set, split_tokens))
    phase(4, "recall by criticality bucket")
    recall = bucketed_recall(nusc, split_tokens, results_doc["results"], cfg, load_velocity_sidecar(dataroot))
    in_split = set(split_tokens)
    ignored = len([t for t in results_doc["results"] if t not in in_split])
    return json_safe({
        "dataset": str(dataroot), "version": nusc.version, "eval_set": eval_set, "samples": len(split_tokens),
        "results_samples_outside_split": ignored, "detection_config": DETECTION_CONFIG,
        "nuscenes": nuscenes_metrics, "criticality_recall": recall,
    })


def recall_timeline(dataroot, results_path, cfg: Config, eval_set: Optional[str] = None) -> dict:
    """Recall by criticality bucket keyframe by keyframe, in time order (bucketed_recall of each sample alone), and
    pooled two ways: over every keyframe (strict: a keyframe before the mesh published anything counts as missed)
    and from the first keyframe whose results hold any box on ("from_first_output")."""
    nusc, eval_set, tokens = load_split(dataroot, None, eval_set)
    doc = load_results(results_path, {s["token"] for s in nusc.sample}, tokens)
    results, sidecar, ego_index = doc["results"], load_velocity_sidecar(dataroot), EgoPoseIndex(nusc)
    tokens = sorted(tokens, key=lambda t: nusc.get("sample", t)["timestamp"])
    t0 = nusc.get("sample", tokens[0])["timestamp"] if tokens else 0
    rows = []
    for token in tokens:
        r = bucketed_recall(nusc, [token], results, cfg, sidecar, ego_index)["buckets"]
        rows.append({"token": token, "t_s": (nusc.get("sample", token)["timestamp"] - t0) * 1e-6,
                     "output": bool(results.get(token)),
                     **{b: [int(v.get("matched") or 0), int(v.get("objects") or 0)] for b, v in r.items()}})
    first = next((i for i, row in enumerate(rows) if row["output"]), len(rows))

    def pooled(rs):
        out = {}
        for b in BUCKETS:
            m, n = sum(x[b][0] for x in rs), sum(x[b][1] for x in rs)
            out[b] = {"matched": m, "objects": n, "recall": m / n if n else None}
        return out
    return {"keyframes": rows, "strict": pooled(rows), "from_first_output": pooled(rows[first:]),
            "keyframes_before_first_output": first}


def ground_truth_results(nusc, sample_tokens, keep=None, score: float = 1.0) -> dict:
    """The ground truth written as a detection-results document: the self-check of a dataset and of the scoring.
    Boxes without LiDAR or radar points are left out, as the devkit drops them from the ground truth (kept, they
    would count as false positives); keep(annotation) -> bool leaves out more (tests drop chosen objects)."""
    from nuscenes.eval.detection.utils import category_to_detection_name

    results = {}
    for token in sample_tokens:
        boxes = []
        for ann_token in nusc.get("sample", token)["anns"]:
            ann = nusc.get("sample_annotation", ann_token)
            name = category_to_detection_name(ann["category_name"])
            if name is None or ann["num_lidar_pts"] + ann["num_radar_pts"] == 0 or (keep and not keep(ann)):
                continue
            velocity = nusc.box_velocity(ann_token)[:2]
            attribute = nusc.get("attribute", ann["attribute_tokens"][0])["name"] if ann["attribute_tokens"] else ""
            boxes.append({"sample_token": token, "translation": list(ann["translation"]), "size": list(ann["size"]),
                          "rotation": list(ann["rotation"]),
                          "velocity": [0.0, 0.0] if np.isnan(velocity).any() else [float(v) for v in velocity],
                          "detection_name": name, "detection_score": float(score), "attribute_name": attribute})
        results[token] = boxes
    return {"meta": meta_flags(False), "results": results}
