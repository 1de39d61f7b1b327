"""nuScenes tracking results and the devkit's tracking metrics (AMOTA, AMOTP, MOTA, ID switches, per class).

Results side: the nuScenes tracking-results JSON (`{"meta": {...}, "results": {sample_token: [box, ...]}}`, each box
with sample_token, translation, size, rotation, velocity, tracking_id, tracking_name, tracking_score), written from
tracked boxes (Box3D.track_id: the fusion head's tracker, mmbev.stages.fusion.tracking) by tracking_entry /
tracking_document, and validated here so a malformed file (a detection-results file above all: no tracking ids) is
refused with what is wrong instead of an assertion deep in the devkit. Only the tracking challenge's seven classes
(the devkit's tracking_nips_2019 config: bicycle, bus, car, motorcycle, pedestrian, trailer, truck) are tracked; a
box of another class is left out of a tracking document.

Metrics: nuscenes.eval.tracking.evaluate.TrackingEval itself (config tracking_nips_2019), run on the split's samples;
it needs motmetrics (pinned in pyproject.toml) and scenes of several samples (a track is a sequence of keyframes:
every sample of a scene must be in the results, and a single-sample scene gives MOTA but no meaningful ID switches).
The numbers reported are the devkit's, not recomputed here. Pure: no transport.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import numpy as np

from mmbev.evaluation.documents import read_results_json, require_split, validate_document
from mmbev.evaluation.dataset import EvaluationError, load_split
from mmbev.evaluation.nuscenes import json_safe, run_devkit_eval
from mmbev.transport.documents import META_KEYS, TrackingDocument, meta_flags

TRACKING_CONFIG = "tracking_nips_2019"
# the per-class figures `mmbev eval --tracking` prints (devkit label_metrics keys)
CLASS_METRICS = ("amota", "amotp", "mota", "motp", "recall", "ids", "frag", "tp", "fp", "fn")


def tracking_config():
    """The devkit's tracking config (constructing it also sets the devkit's TRACKING_NAMES, which TrackingBox
    checks names against)."""
    from nuscenes.eval.common.config import config_factory
    return config_factory(TRACKING_CONFIG)


def tracking_names() -> tuple:
    return tuple(tracking_config().tracking_names)


def tracking_id_of(box) -> Optional[str]:
    """The tracking id of a tracked Box3D: its track_id (the fusion head's track), else, for a mandatory-lane box the
    full frame does not hold, "lane-" + the lane's own instance id; None for a box that was never tracked."""
    track_id = int(getattr(box, "track_id", -1))
    if track_id >= 0:
        return str(track_id)
    return f"lane-{box.instance_id}" if box.instance_id else None


def tracking_entry(sample_token: str, detection_entry: Mapping, tracking_id: str) -> Optional[dict]:
    """A detection-results box (mesh.results.box_to_result, training.evaluate.ego_boxes_to_results) as a
    tracking-results box; None for a class the tracking challenge does not track."""
    name = detection_entry["detection_name"]
    if name not in tracking_names():
        return None
    return {"sample_token": sample_token, "translation": list(detection_entry["translation"]),
            "size": list(detection_entry["size"]), "rotation": list(detection_entry["rotation"]),
            "velocity": list(detection_entry["velocity"]), "tracking_id": str(tracking_id), "tracking_name": name,
            "tracking_score": float(detection_entry["detection_score"])}


def tracking_document(entries: Mapping[str, Sequence[tuple]], meta: Mapping) -> dict:
    """{sample_token: [(detection-results box, tracking id or None), ...]} -> the tracking-results document. Boxes
    without a tracking id or of an untracked class are left out; one box per track per sample (the devkit's
    accumulator takes each id once per frame): the first one listed is kept (the live merge lists the mandatory
    set first)."""
    results = {}
    for token, boxes in entries.items():
        seen, out = set(), []
        for det, tid in boxes:
            if tid is None or tid in seen:
                continue
            entry = tracking_entry(token, det, tid)
            if entry is not None:
                seen.add(tid)
                out.append(entry)
        results[token] = out
    doc = {"meta": dict(meta), "results": results}
    TrackingDocument.model_validate(doc)  # the writer checks what every reader checks
    return doc


def ground_truth_tracking_results(nusc, sample_tokens) -> dict:
    """The ground truth as a tracking-results document (tracking_id = the annotation's instance token, score 1):
    perfect tracks, the self-check of the tracking metrics (AMOTA 1). Boxes without LiDAR or radar points are left
    out, as the devkit drops them from the ground truth."""
    names = set(tracking_names())
    results = {}
    for token in sample_tokens:
        boxes = []
        for ann_token in nusc.get("sample", token)["anns"]:
            ann = nusc.get("sample_annotation", ann_token)
            name = _tracking_class(ann["category_name"])
            if name not in names or ann["num_lidar_pts"] + ann["num_radar_pts"] == 0:
                continue
            velocity = nusc.box_velocity(ann_token)[:2]
            boxes.append({"sample_token": token, "translation": list(ann["translation"]), "size": list(ann["size"]),
                          "rotation": list(ann["rotation"]),
                          "velocity": [0.0, 0.0] if np.isnan(velocity).any() else [float(v) for v in velocity],
                          "tracking_id": ann["instance_token"], "tracking_name": name, "tracking_score": 1.0})
        results[token] = boxes
    return {"meta": meta_flags(False), "results": results}


# ------------------------------------------------------------------------------------------------ validation
def validate_tracking_results(data: Any, dataset_sample_tokens: set, max_boxes_per_sample: int = 500) -> None:
    """Raise EvaluationError naming the first problem in a parsed tracking-results document (the envelope:
    documents.validate_document; 'meta' flags may be left out)."""
    names = set(tracking_names())

    if isinstance(data, dict) and isinstance(data.get("results"), dict):
        for token, boxes in data["results"].items():
            for i, box in enumerate(boxes if isinstance(boxes, list) else []):
                if isinstance(box, dict) and "tracking_id" not in box:
                    raise EvaluationError(f"results[{token!r}][{i}] has no tracking_id: these are not tracking "
                                          "results (write them with mmbev up --tracking-results or python -m "
                                          "mmbev.training.evaluate --tracking)")

    def check_box(where, box, sample):
        ids = sample.setdefault("ids", set())
        if box["tracking_id"] in ids:
            raise EvaluationError(f"{where}: tracking_id {box['tracking_id']!r} appears twice in the sample")
        ids.add(box["tracking_id"])
        if box["tracking_name"] not in names:
            raise EvaluationError(f"{where}: unknown tracking_name {box['tracking_name']!r} "
                                  f"(expected one of {sorted(names)})")

    validate_document(data, dataset_sample_tokens, TrackingDocument, check_box, max_boxes_per_sample)


def read_tracking_results(path) -> dict:
    """Parse a tracking-results file and check it is one (an object whose boxes carry tracking ids) before any
    dataset is loaded: a detection-results file is refused at once. Full validation: validate_tracking_results."""
    p = Path(path)
    data = read_results_json(p)
    if isinstance(data, dict) and isinstance(data.get("results"), dict):
        for token, boxes in data["results"].items():
            for i, box in enumerate(boxes if isinstance(boxes, list) else []):
                if isinstance(box, dict) and "tracking_id" not in box:
                    raise EvaluationError(
                        f"results[{token!r}][{i}] has no tracking_id: {p} holds no tracking results (write them with "
                        "mmbev up --tracking-results or python -m mmbev.training.evaluate --tracking)")
    return data


def load_tracking_results(path, dataset_sample_tokens: set, split_tokens: Sequence[str]) -> dict:
    """Parse and validate a tracking-results file; every split sample must be present (the devkit requires it)."""
    data = read_tracking_results(path)
    validate_tracking_results(data, dataset_sample_tokens)
    return require_split(data, split_tokens, "tracked")


# ------------------------------------------------------------------------------------------------- metrics
def tracking_metrics(nusc, results_doc: Mapping, eval_set: str, split_tokens: Sequence[str]) -> dict:
    """The devkit's TrackingEval (tracking_nips_2019, no curves) on the split's samples of results_doc: its
    metrics summary (label_metrics per class, amota, amotp, mota, ids, ...)."""
    from nuscenes.eval.tracking.evaluate import TrackingEval

    names = tracking_names()
    has_gt = any(_tracking_class(nusc.get("sample_annotation", a)["category_name"]) in names
                 for t in split_tokens for a in nusc.get("sample", t)["anns"])
    if not has_gt:
        raise EvaluationError(f"split {eval_set!r} has no ground-truth boxes of the tracking classes {list(names)}; "
                              "tracking metrics are undefined")
    split_doc = {"meta": {k: bool(results_doc["meta"].get(k, False)) for k in META_KEYS},
                 "results": {t: results_doc["results"][t] for t in split_tokens}}
    return run_devkit_eval(split_doc, "tracking", lambda result_path, out: TrackingEval(
        tracking_config(), result_path, eval_set, out, nusc.version, nusc.dataroot,
        verbose=False).main(render_curves=False))


def _tracking_class(category_name: str) -> Optional[str]:
    from nuscenes.eval.detection.utils import category_to_detection_name
    return category_to_detection_name(category_name)


def summarize_tracking_metrics(summary: Mapping) -> dict:
    """The headline numbers of a devkit tracking summary (overall and per class), NaN -> null."""
    overall = ("amota", "amotp", "recall", "motar", "mota", "motp", "ids", "frag", "tp", "fp", "fn", "mt", "ml",
               "faf", "tid", "lgd", "gt")
    per_class = {}
    labels = summary.get("label_metrics", {})
    for name in tracking_names():
        per_class[name] = {m: labels.get(m, {}).get(name) for m in CLASS_METRICS}
        per_class[name]["gt"] = labels.get("gt", {}).get(name)
    return json_safe({"overall": {k: summary.get(k) for k in overall}, "per_class": per_class,
                       "devkit_summary": dict(summary)})


def evaluate_tracking(dataroot, results_path, eval_set: Optional[str] = None, version: Optional[str] = None,
                      progress=None) -> dict:
    """`mmbev eval --tracking`: the devkit's tracking metrics of a tracking-results file, JSON-ready. Raises
    EvaluationError on bad input (no tracking ids, unknown samples, missing samples, ...)."""
    def phase(k: int, what: str) -> None:
        if progress is not None:
            progress(k, 3, what)
    read_tracking_results(results_path)  # not tracking results at all: said before the dataset loads
    phase(1, f"loading the dataset {dataroot}")
    nusc, eval_set, split_tokens = load_split(dataroot, version, eval_set)
    phase(2, f"reading the tracking results {results_path}")
    doc = load_tracking_results(results_path, {s["token"] for s in nusc.sample}, split_tokens)
    phase(3, f"the devkit's tracking metrics over {len(split_tokens)} samples")
    scenes = {nusc.get("sample", t)["scene_token"] for t in split_tokens}
    metrics = summarize_tracking_metrics(tracking_metrics(nusc, doc, eval_set, split_tokens))
    in_split = set(split_tokens)
    return json_safe({
        "dataset": str(dataroot), "version": nusc.version, "eval_set": eval_set, "samples": len(split_tokens),
        "scenes": len(scenes), "results_samples_outside_split": len([t for t in doc["results"] if t not in in_split]),
        "tracking_config": TRACKING_CONFIG, "tracking": metrics,
    })


def track_boxes(frames: Sequence[tuple], tracker_factory=None) -> list:
    """Offline tracks: frames (stamp_ns, global-frame Box3D list) of one scene, in any order, through the fusion
    head's tracker (mmbev.stages.fusion.tracking.Tracker) in time order; returns the tracked box lists in the
    order given."""
    from mmbev.stages.fusion.tracking import Tracker

    tracker = tracker_factory() if tracker_factory is not None else Tracker()
    order = np.argsort([int(s) for s, _ in frames], kind="stable")
    out: list = [None] * len(frames)
    for i in order:
        stamp, boxes = frames[int(i)]
        out[int(i)] = tracker.update(list(boxes), int(stamp))
    return out
