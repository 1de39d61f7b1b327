"""The results documents: the nuScenes detection (and tracking) results JSON
(`{"meta": {...}, "results": {sample_token: [box, ...]}}`), read and validated here so a malformed file is refused
with what is wrong instead of an assertion deep in the devkit (evaluation.tracking checks its boxes with the same
document rules)."""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Sequence

from mmbev.evaluation.dataset import EvaluationError

META_KEYS = ("use_camera", "use_lidar", "use_radar", "use_map", "use_external")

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
