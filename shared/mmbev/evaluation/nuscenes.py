"""Evaluation of nuScenes-format detection results: the devkit's mAP / NDS plus criticality-bucketed recall.

Dataset side (devkit-loaded `NuScenes`): each sample's ground truth in its ego frame (LIDAR_TOP ego pose), the
ego velocity by least squares over the scene's ego poses near the sample, and the criticality of each box.
Results side: the nuScenes detection-results JSON (`{"meta": {...}, "results": {sample_token: [box, ...]}}`),
validated here so a malformed file is refused with what is wrong instead of an assertion deep in the devkit.

Bucketed recall: a ground-truth box counts as found when a prediction of the same class has its BEV centre
within eval.match_distance_m; predictions are taken greedily by score, each GT box matched at most once, per
sample. Buckets: all, geometry-critical, safety-critical, mandatory and optional (= not mandatory).
"""
from __future__ import annotations

import contextlib
import io
import json
import math
import os
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import numpy as np

from mmbev.core.classes import CLASSES, detection_class
from mmbev.config.schema import Config, CriticalityConfig
from mmbev.coordinator.criticality import BUCKETS, Criticality, classify
from mmbev.core.geometry import quat_to_rotmat

VELOCITY_SIDECAR = "velocities.json"
EGO_POSE_WINDOW_S = 0.6  # half-width of the ego-pose window for the ego velocity fit
META_KEYS = ("use_camera", "use_lidar", "use_radar", "use_map", "use_external")
DETECTION_CONFIG = "detection_cvpr_2019"
# Tables the devkit needs in <dataroot>/<version>/ (NuScenes.__init__ loads each one).
REQUIRED_TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose",
                   "log", "scene", "sample", "sample_data", "sample_annotation", "map")


class EvaluationError(ValueError):
    """A dataset or results file that cannot be evaluated, with what is wrong."""


# ----------------------------------------------------------------------------------------------------------------
# Dataset loading
# ----------------------------------------------------------------------------------------------------------------

def detect_version(dataroot) -> str:
    """The version folder under dataroot (the one folder holding the devkit's tables, e.g. v1.0-mini)."""
    root = Path(dataroot)
    if not root.is_dir():
        raise EvaluationError(f"dataset folder {root} does not exist")
    candidates = sorted(p.name for p in root.iterdir() if p.is_dir() and (p / "sample.json").is_file())
    if not candidates:
        raise EvaluationError(f"no nuScenes version folder (a folder with sample.json) under {root}")
    if len(candidates) > 1:
        raise EvaluationError(f"several version folders under {root}: {candidates}; name one with --nusc-version")
    missing = [t for t in REQUIRED_TABLES if not (root / candidates[0] / f"{t}.json").is_file()]
    if missing:
        raise EvaluationError(f"{root / candidates[0]} lacks the tables {missing}")
    return candidates[0]


def load_nuscenes(dataroot, version: Optional[str] = None):
    """A devkit NuScenes instance for dataroot (version auto-detected when None)."""
    from nuscenes.nuscenes import NuScenes

    version = version or detect_version(dataroot)
    if not (Path(dataroot) / version / "sample.json").is_file():
        raise EvaluationError(f"no nuScenes tables in {Path(dataroot) / version}")
    try:
        return NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    except Exception as e:  # the devkit signals bad tables with asserts, KeyErrors and bare Exceptions alike
        raise EvaluationError(f"the devkit cannot load {dataroot} version {version}: {type(e).__name__}: {e}") from e


def load_velocity_sidecar(dataroot) -> Optional[dict]:
    """{annotation_token: (vx, vy) global m/s, or None} from <dataroot>/velocities.json, or None if absent."""
    path = Path(dataroot) / VELOCITY_SIDECAR
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise EvaluationError(f"cannot read {path}: {e}") from e
    if not isinstance(data, dict):
        raise EvaluationError(f"{path} must map annotation tokens to [vx, vy] or null")
    out: dict = {}
    for token, value in data.items():
        if value is None:
            out[token] = None
            continue
        if (not isinstance(value, list) or len(value) != 2
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
            raise EvaluationError(f"{path}: entry {token!r} must be [vx, vy] or null, got {value!r}")
        out[token] = (float(value[0]), float(value[1]))
    return out


# ----------------------------------------------------------------------------------------------------------------
# Ego motion and ego-frame ground truth
# ----------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class EgoMotion:
    """Ego state at a sample: the LIDAR_TOP ego pose and the least-squares ego velocity around it."""
    translation: np.ndarray  # (3,) global
    rotation: np.ndarray  # (3, 3) ego -> global
    velocity_global: np.ndarray  # (3,) m/s; zeros when fewer than two poses fell in the window
    poses_used: int

    @property
    def velocity_ego(self) -> np.ndarray:
        return self.rotation.T @ self.velocity_global

    @property
    def speed(self) -> float:
        """Planar ego speed (m/s), what the braking cone depends on."""
        return float(np.hypot(self.velocity_global[0], self.velocity_global[1]))

    @property
    def velocity_known(self) -> bool:
        return self.poses_used >= 2


class EgoPoseIndex:
    """Each scene's ego poses (timestamp s, translation), gathered once from every sample_data row of the scene —
    keyframes and sweeps of every sensor, since each carries its own ego pose at its own stamp."""

    def __init__(self, nusc):
        self._nusc = nusc
        scene_of_sample = {s["token"]: s["scene_token"] for s in nusc.sample}
        poses: dict[str, dict[str, tuple[float, np.ndarray]]] = {}
        for sd in nusc.sample_data:
            scene = scene_of_sample.get(sd["sample_token"])
            if scene is None:
                continue
            pose = nusc.get("ego_pose", sd["ego_pose_token"])
            poses.setdefault(scene, {})[pose["token"]] = (pose["timestamp"] * 1e-6,
                                                          np.asarray(pose["translation"], dtype=float))
        self._stamps = {}
        self._translations = {}
        for scene, rows in poses.items():
            ordered = sorted(rows.values(), key=lambda r: r[0])
            self._stamps[scene] = np.array([r[0] for r in ordered])
            self._translations[scene] = np.array([r[1] for r in ordered]).reshape(-1, 3)

    def ego_motion(self, sample_token: str, window_s: float = EGO_POSE_WINDOW_S) -> EgoMotion:
        nusc = self._nusc
        sample = nusc.get("sample", sample_token)
        lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        pose = nusc.get("ego_pose", lidar["ego_pose_token"])
        t0 = sample["timestamp"] * 1e-6
        stamps = self._stamps.get(sample["scene_token"], np.zeros(0))
        translations = self._translations.get(sample["scene_token"], np.zeros((0, 3)))
        near = np.abs(stamps - t0) <= window_s
        velocity, used = fit_velocity(stamps[near] - t0, translations[near])
        return EgoMotion(translation=np.asarray(pose["translation"], dtype=float),
                         rotation=quat_to_rotmat(pose["rotation"]), velocity_global=velocity, poses_used=used)


def fit_velocity(times_s: np.ndarray, positions: np.ndarray) -> tuple[np.ndarray, int]:
    """Least-squares constant velocity through (t, position) rows: (velocity (D,), distinct stamps used).
    With fewer than two distinct stamps the velocity is unknown: zeros, and the count says so."""
    t = np.asarray(times_s, dtype=float)
    p = np.asarray(positions, dtype=float).reshape(t.shape[0], -1)
    distinct = int(np.unique(t).shape[0])
    if distinct < 2:
        return np.zeros(p.shape[1]), distinct
    dt = t - t.mean()
    velocity = (dt[:, None] * (p - p.mean(axis=0))).sum(axis=0) / float(dt @ dt)
    return velocity, distinct


@dataclass(frozen=True)
class SampleObjects:
    """The ten-class ground-truth boxes of one sample, in its ego frame."""
    sample_token: str
    annotation_tokens: list
    class_names: list
    centers_global: np.ndarray  # (N, 3)
    centers_ego: np.ndarray  # (N, 3)
    velocities_ego: np.ndarray  # (N, 2) object velocity in the ego frame (not relative); NaN when unknown
    num_points: np.ndarray  # (N,) lidar + radar points, as the devkit counts them
    ego: EgoMotion

    @property
    def relative_velocities_ego(self) -> np.ndarray:
        """Object velocity minus ego velocity (ego frame); an unknown object velocity counts as static."""
        ego_v = self.ego.velocity_ego[:2]
        obj_v = np.where(np.isnan(self.velocities_ego), 0.0, self.velocities_ego)
        return obj_v - ego_v

    @property
    def ranges_m(self) -> np.ndarray:
        return np.hypot(self.centers_ego[:, 0], self.centers_ego[:, 1])

    def criticality(self, cfg: CriticalityConfig) -> Criticality:
        return classify(self.centers_ego, self.relative_velocities_ego, self.class_names, self.ego.speed, cfg)


def sample_objects(nusc, sample_token: str, ego_index: EgoPoseIndex,
                   velocity_sidecar: Optional[Mapping] = None) -> SampleObjects:
    """Ground truth of one sample in its LIDAR_TOP ego frame. Object velocities come from the sidecar when it
    names the annotation (None there = unknown), else from the devkit's box_velocity (finite differences over
    the instance's annotations; NaN for a lone annotation)."""
    ego = ego_index.ego_motion(sample_token)
    tokens, names, centers, velocities, points = [], [], [], [], []
    for ann_token in nusc.get("sample", sample_token)["anns"]:
        ann = nusc.get("sample_annotation", ann_token)
        name = detection_class(ann["category_name"])
        if name is None:
            continue
        if velocity_sidecar is not None and ann_token in velocity_sidecar:
            v = velocity_sidecar[ann_token]
            vxy = (math.nan, math.nan) if v is None else v
        else:
            vxy = tuple(nusc.box_velocity(ann_token)[:2])
        tokens.append(ann_token)
        names.append(name)
        centers.append(ann["translation"])
        velocities.append(vxy)
        points.append(int(ann["num_lidar_pts"]) + int(ann["num_radar_pts"]))
    centers_global = np.asarray(centers, dtype=float).reshape(-1, 3)
    centers_ego = (centers_global - ego.translation) @ ego.rotation
    vel_global = np.asarray(velocities, dtype=float).reshape(-1, 2)
    # Rotate (vx, vy, 0) into the ego frame; NaN rows stay NaN.
    vel3 = np.concatenate([vel_global, np.zeros((vel_global.shape[0], 1))], axis=1)
    velocities_ego = (vel3 @ ego.rotation)[:, :2]
    return SampleObjects(sample_token=sample_token, annotation_tokens=tokens, class_names=names,
                         centers_global=centers_global, centers_ego=centers_ego, velocities_ego=velocities_ego,
                         num_points=np.asarray(points, dtype=int), ego=ego)


# ----------------------------------------------------------------------------------------------------------------
# Splits
# ----------------------------------------------------------------------------------------------------------------

def default_eval_set(version: str, dataroot=None) -> str:
    """The split a dataset names for itself (<version>/splits.json with one split, as mmbev exports write), else
    the devkit's customary validation split for the version name."""
    if dataroot is not None:
        splits_file = Path(dataroot) / version / "splits.json"
        if splits_file.is_file():
            try:
                splits = json.loads(splits_file.read_text())
            except ValueError as e:
                raise EvaluationError(f"{splits_file} is not valid JSON: {e}") from None
            if isinstance(splits, dict) and len(splits) == 1:
                return next(iter(splits))
    if version.endswith("mini"):
        return "mini_val"
    if version.endswith("trainval"):
        return "val"
    if version.endswith("test"):
        return "test"
    raise EvaluationError(f"no default split for version {version!r}; pass --eval-set (a splits.json split)")


def split_scene_names(nusc, eval_set: str) -> list:
    """Scene names of a split exactly as the devkit resolves them: a predefined split (nuscenes/utils/splits.py,
    which must suit the version, as load_gt asserts) or a custom one from <dataroot>/<version>/splits.json."""
    from nuscenes.utils.splits import create_splits_scenes, is_predefined_split

    if is_predefined_split(eval_set):
        compatible = {"train": "trainval", "val": "trainval", "train_detect": "trainval", "train_track": "trainval",
                      "mini_train": "mini", "mini_val": "mini", "test": "test"}[eval_set]
        if not nusc.version.endswith(compatible):
            raise EvaluationError(f"split {eval_set!r} needs a version ending in {compatible!r}, "
                                  f"the dataset is {nusc.version!r}")
        return list(create_splits_scenes()[eval_set])
    path = Path(nusc.dataroot) / nusc.version / "splits.json"
    if not path.is_file():
        raise EvaluationError(f"split {eval_set!r} is not a predefined nuScenes split and {path} does not exist")
    try:
        custom = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise EvaluationError(f"cannot read {path}: {e}") from e
    if not isinstance(custom, dict) or eval_set not in custom:
        known = sorted(custom) if isinstance(custom, dict) else []
        raise EvaluationError(f"split {eval_set!r} not in {path} (it has {known})")
    if not isinstance(custom[eval_set], list) or not all(isinstance(s, str) for s in custom[eval_set]):
        raise EvaluationError(f"split {eval_set!r} in {path} must be a list of scene names")
    return list(custom[eval_set])


def split_sample_tokens(nusc, eval_set: str) -> list:
    """Sample tokens of the split's scenes, in the dataset's sample order; refuses an empty split."""
    scenes = set(split_scene_names(nusc, eval_set))
    tokens = [s["token"] for s in nusc.sample if nusc.get("scene", s["scene_token"])["name"] in scenes]
    if not tokens:
        from nuscenes.utils.splits import create_splits_scenes

        have = sorted({sc["name"] for sc in nusc.scene})
        holding = [name for name, names in create_splits_scenes().items() if set(names) & set(have)]
        raise EvaluationError(f"split {eval_set!r} holds none of this dataset's scenes {have[:10]}"
                              f"{' ...' if len(have) > 10 else ''}"
                              + (f"; nuScenes splits that do: {holding}" if holding else ""))
    return tokens


# ----------------------------------------------------------------------------------------------------------------
# Results validation
# ----------------------------------------------------------------------------------------------------------------

def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_vector(where: str, key: str, value, length: int) -> None:
    if not isinstance(value, list) or len(value) != length:
        raise EvaluationError(f"{where}: '{key}' must be a list of {length} numbers, got {value!r}")
    if not all(_is_number(v) for v in value):
        raise EvaluationError(f"{where}: '{key}' must hold numbers, got {value!r}")
    if not all(math.isfinite(v) for v in value):
        raise EvaluationError(f"{where}: '{key}' has a NaN or infinite value: {value!r}")


BOX_KEYS = ("sample_token", "translation", "size", "rotation", "velocity", "detection_name", "detection_score",
            "attribute_name")


def validate_document(data: Any, dataset_sample_tokens: set, check_box, max_boxes_per_sample: int = 500,
                      meta_required: bool = True) -> None:
    """Raise EvaluationError naming the first problem in a parsed results document (detection or tracking): an object
    with 'meta' (the META_KEYS flags: true or false; all of them when meta_required) and 'results' (sample token ->
    list of at most max_boxes_per_sample boxes, every token the dataset's); check_box(where, token, box, sample_state)
    checks each box (sample_state: a dict per sample, for checks across its boxes)."""
    if not isinstance(data, dict):
        raise EvaluationError(f"results must be a JSON object with 'meta' and 'results', got {type(data).__name__}")
    for key in ("meta", "results"):
        if key not in data:
            raise EvaluationError(f"results file has no '{key}' key")
    meta = data["meta"]
    if not isinstance(meta, dict):
        raise EvaluationError(f"'meta' must be an object, got {type(meta).__name__}")
    for key in META_KEYS:
        if key not in meta:
            if meta_required:
                raise EvaluationError(f"'meta' lacks '{key}' (it needs {list(META_KEYS)})")
            continue
        if not isinstance(meta[key], bool):
            raise EvaluationError(f"'meta.{key}' must be true or false, got {meta[key]!r}")
    results = data["results"]
    if not isinstance(results, dict):
        raise EvaluationError(f"'results' must map sample tokens to box lists, got {type(results).__name__}")
    unknown = [t for t in results if t not in dataset_sample_tokens]
    if unknown:
        raise EvaluationError(f"{len(unknown)} sample token(s) in results are not in the dataset, e.g. {unknown[0]!r}")
    for token, boxes in results.items():
        if not isinstance(boxes, list):
            raise EvaluationError(f"results[{token!r}] must be a list of boxes, got {type(boxes).__name__}")
        if len(boxes) > max_boxes_per_sample:
            raise EvaluationError(f"results[{token!r}] has {len(boxes)} boxes; at most {max_boxes_per_sample} "
                                  "are allowed per sample")
        state: dict = {}
        for i, box in enumerate(boxes):
            where = f"results[{token!r}][{i}]"
            if not isinstance(box, dict):
                raise EvaluationError(f"{where} must be an object, got {type(box).__name__}")
            check_box(where, token, box, state)


def check_score(where: str, key: str, score) -> None:
    if not _is_number(score) or not math.isfinite(score):
        raise EvaluationError(f"{where}: '{key}' must be a finite number, got {score!r}")


def validate_results(data: Any, dataset_sample_tokens: set, max_boxes_per_sample: int = 500) -> None:
    """Raise EvaluationError naming the first problem in a parsed detection-results document."""
    from nuscenes.eval.detection.constants import ATTRIBUTE_NAMES, DETECTION_NAMES

    def check_box(where, token, box, _):
        check_box_geometry(where, box, token, BOX_KEYS)
        if box["detection_name"] not in DETECTION_NAMES:
            raise EvaluationError(f"{where}: unknown detection_name {box['detection_name']!r} "
                                  f"(expected one of {sorted(DETECTION_NAMES)})")
        check_score(where, "detection_score", box["detection_score"])
        attribute = box["attribute_name"]
        if not isinstance(attribute, str) or (attribute and attribute not in ATTRIBUTE_NAMES):
            raise EvaluationError(f"{where}: unknown attribute_name {attribute!r}")

    validate_document(data, dataset_sample_tokens, check_box, max_boxes_per_sample)


def read_results_json(path) -> Any:
    """A results file parsed (detection or tracking); NaN / Infinity are not JSON and are refused at parse time
    rather than let reach the metrics. EvaluationError when it cannot be read or parsed."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise EvaluationError(f"cannot read results file {p}: {e}") from e
    try:
        return json.loads(text, parse_constant=_refuse_constant)
    except json.JSONDecodeError as e:
        raise EvaluationError(f"results file {p} is not valid JSON: {e}") from e


def require_split(data: dict, split_tokens: Sequence[str], found: str = "detected") -> dict:
    """Every split sample must be in a results document (the devkit requires it), [] where nothing was found."""
    missing = [t for t in split_tokens if t not in data["results"]]
    if missing:
        raise EvaluationError(f"results lack {len(missing)} of the split's {len(split_tokens)} samples, "
                              f"e.g. {missing[0]!r} (list every sample, with [] where nothing was {found})")
    return data


def load_results(path, dataset_sample_tokens: set, split_tokens: Sequence[str]) -> dict:
    """Parse and validate a results file; every split sample must be present (the devkit requires it)."""
    data = read_results_json(path)
    validate_results(data, dataset_sample_tokens)
    return require_split(data, split_tokens)


def _refuse_constant(name: str):
    raise EvaluationError(f"results file holds {name}, which is not a valid number here")


# ----------------------------------------------------------------------------------------------------------------
# Bucketed recall
# ----------------------------------------------------------------------------------------------------------------

def check_box_geometry(where: str, box: dict, token: str, keys) -> None:
    """EvaluationError unless a results box has every key in `keys`, its sample_token is `token`, and its
    translation, size (non-negative), rotation (a non-zero quaternion) and velocity are finite vectors."""
    missing = [k for k in keys if k not in box]
    if missing:
        raise EvaluationError(f"{where} lacks {missing}")
    if box["sample_token"] != token:
        raise EvaluationError(f"{where}: sample_token {box['sample_token']!r} differs from its key")
    _check_vector(where, "translation", box["translation"], 3)
    _check_vector(where, "size", box["size"], 3)
    if min(box["size"]) < 0:
        raise EvaluationError(f"{where}: 'size' must not be negative, got {box['size']!r}")
    _check_vector(where, "rotation", box["rotation"], 4)
    if math.sqrt(sum(v * v for v in box["rotation"])) < 1e-6:
        raise EvaluationError(f"{where}: 'rotation' is not a quaternion (zero norm)")
    _check_vector(where, "velocity", box["velocity"], 2)


def match_greedy(gt_xy: np.ndarray, gt_classes: Sequence[str], pred_xy: np.ndarray, pred_classes: Sequence[str],
                 pred_scores: np.ndarray, max_distance_m: float) -> np.ndarray:
    """Bool (N_gt,): matched by some prediction. Predictions in descending score each take the nearest unmatched
    GT box of their class within max_distance_m (BEV centre distance)."""
    return match_greedy_pairs(gt_xy, gt_classes, pred_xy, pred_classes, pred_scores, max_distance_m)[0]


def match_greedy_pairs(gt_xy: np.ndarray, gt_classes: Sequence[str], pred_xy: np.ndarray,
                       pred_classes: Sequence[str], pred_scores: np.ndarray,
                       max_distance_m: float) -> tuple[np.ndarray, np.ndarray]:
    """match_greedy's rule, both sides: (GT matched (N_gt,), prediction matched a GT (N_pred,)); an unmatched
    prediction is a false positive."""
    matched = np.zeros(len(gt_classes), dtype=bool)
    used = np.zeros(len(pred_classes), dtype=bool)
    if len(gt_classes) == 0 or len(pred_classes) == 0:
        return matched, used
    gt_cls = np.asarray(list(gt_classes), dtype=object)
    order = np.argsort(-np.asarray(pred_scores, dtype=float), kind="stable")
    for j in order:
        candidates = (gt_cls == pred_classes[j]) & ~matched
        if not candidates.any():
            continue
        dist = np.hypot(gt_xy[:, 0] - pred_xy[j, 0], gt_xy[:, 1] - pred_xy[j, 1])
        dist[~candidates] = np.inf
        best = int(np.argmin(dist))
        if dist[best] <= max_distance_m:
            matched[best] = used[j] = True
    return matched, used


def _bucket_summary(matched: np.ndarray, in_bucket: np.ndarray) -> dict:
    total = int(in_bucket.sum())
    found = int((matched & in_bucket).sum())
    return {"recall": (found / total) if total else None, "matched": found, "objects": total}


def bucketed_recall(nusc, sample_tokens: Sequence[str], results: Mapping, cfg: Config,
                    velocity_sidecar: Optional[Mapping] = None, ego_index: Optional[EgoPoseIndex] = None) -> dict:
    """Recall of the ground truth per criticality bucket over the given samples.

    Scored GT: the ten classes, BEV range <= eval.max_range_m, and at least one lidar/radar point (boxes the
    devkit would drop as unobservable are not counted against a detector here either)."""
    ego_index = ego_index or EgoPoseIndex(nusc)
    matched_all, masks = [], {b: [] for b in BUCKETS}
    per_class_names: list = []
    excluded = {"beyond_max_range": 0, "no_points": 0}
    no_ego_velocity = 0
    for token in sample_tokens:
        objs = sample_objects(nusc, token, ego_index, velocity_sidecar)
        no_ego_velocity += 0 if objs.ego.velocity_known else 1
        crit = objs.criticality(cfg.criticality)
        in_range = objs.ranges_m <= cfg.eval.max_range_m
        has_points = objs.num_points > 0
        excluded["beyond_max_range"] += int((~in_range).sum())
        excluded["no_points"] += int((in_range & ~has_points).sum())
        scored = in_range & has_points
        boxes = results.get(token, [])
        pred_xy = np.array([b["translation"][:2] for b in boxes], dtype=float).reshape(-1, 2)
        pred_cls = [b["detection_name"] for b in boxes]
        pred_scores = np.array([b["detection_score"] for b in boxes], dtype=float)
        gt_cls = [c for c, keep in zip(objs.class_names, scored) if keep]
        # The global and the ego frame differ by a rigid motion, so BEV distances agree up to the ego pose's
        # small roll/pitch; matching in the global frame is what the results are written in.
        matched = match_greedy(objs.centers_global[scored, :2], gt_cls, pred_xy, pred_cls, pred_scores,
                               cfg.eval.match_distance_m)
        matched_all.append(matched)
        masks["all"].append(np.ones(matched.shape[0], dtype=bool))
        masks["geometry_critical"].append(crit.geometry_critical[scored])
        masks["safety_critical"].append(crit.safety_critical[scored])
        masks["mandatory"].append(crit.mandatory[scored])
        masks["optional"].append(crit.optional[scored])
        per_class_names.extend(gt_cls)
    matched = np.concatenate(matched_all) if matched_all else np.zeros(0, dtype=bool)
    buckets = {b: _bucket_summary(matched, np.concatenate(m) if m else np.zeros(0, dtype=bool))
               for b, m in masks.items()}
    names = np.asarray(per_class_names, dtype=object)
    per_class = {c: _bucket_summary(matched, names == c) for c in CLASSES if np.any(names == c)}
    return {"buckets": buckets, "per_class": per_class, "excluded": excluded,
            "samples": len(sample_tokens), "samples_without_ego_velocity": no_ego_velocity,
            "match_distance_m": cfg.eval.match_distance_m, "max_range_m": cfg.eval.max_range_m}


# ----------------------------------------------------------------------------------------------------------------
# nuScenes detection metrics (the official devkit)
# ----------------------------------------------------------------------------------------------------------------

def _json_safe(value):
    """NaN / inf -> None, recursively, so the written metrics are strict JSON."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.generic):
        return _json_safe(value.item())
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
    return _json_safe({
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
    nusc = load_nuscenes(dataroot, version)
    eval_set = eval_set or default_eval_set(nusc.version, dataroot)
    split_tokens = split_sample_tokens(nusc, eval_set)
    phase(2, f"reading the results {results_path}")
    results_doc = load_results(results_path, {s["token"] for s in nusc.sample}, split_tokens)
    phase(3, f"the devkit's detection metrics over {len(split_tokens)} samples")
    nuscenes_metrics = summarize_detection_metrics(detection_metrics(nusc, results_doc, eval_set, split_tokens))
    phase(4, "recall by criticality bucket")
    recall = bucketed_recall(nusc, split_tokens, results_doc["results"], cfg, load_velocity_sidecar(dataroot))
    in_split = set(split_tokens)
    ignored = len([t for t in results_doc["results"] if t not in in_split])
    return _json_safe({
        "dataset": str(dataroot), "version": nusc.version, "eval_set": eval_set, "samples": len(split_tokens),
        "results_samples_outside_split": ignored, "detection_config": DETECTION_CONFIG,
        "nuscenes": nuscenes_metrics, "criticality_recall": recall,
    })


def recall_timeline(dataroot, results_path, cfg: Config, eval_set: Optional[str] = None) -> dict:
    """Recall by criticality bucket keyframe by keyframe, in time order (bucketed_recall of each sample alone), and
    pooled two ways: over every keyframe (strict: a keyframe before the mesh published anything counts as missed)
    and from the first keyframe whose results hold any box on ("from_first_output")."""
    nusc = load_nuscenes(dataroot)
    eval_set = eval_set or default_eval_set(nusc.version, dataroot)
    tokens = split_sample_tokens(nusc, eval_set)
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
    return {"meta": {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False,
                     "use_external": False}, "results": results}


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


def _newest_published(pubs: Sequence[Publication], walls: np.ndarray, instant_wall_ns: int, stamp_ns: int,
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
            p = _newest_published(pubs, walls, instant, int(stamp), max_age_s)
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
