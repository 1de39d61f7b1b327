"""The results documents: the nuScenes detection (and tracking) results JSON
(`{"meta": {...}, "results": {sample_token: [box, ...]}}`), read and validated here so a malformed file is refused
with what is wrong instead of an assertion deep in the devkit: first against its typed model (transport.documents,
what the writers check too), then the rules that need the dataset (evaluation.tracking does the same for tracking
documents)."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

from pydantic import ValidationError

from mmbev.evaluation.dataset import EvaluationError
from mmbev.transport.documents import DetectionDocument, problem

# ----------------------------------------------------------------------------------------------------------------
# Results validation
# ----------------------------------------------------------------------------------------------------------------

def validate_document(data: Any, dataset_sample_tokens: set, model, check_box, max_boxes_per_sample: int = 500) -> None:
    """Raise EvaluationError naming the first problem in a parsed results document (detection or tracking): the
    document as its model types it (transport.documents: DetectionDocument, TrackingDocument), every token the
    dataset's, at most max_boxes_per_sample boxes a sample, each box's sample_token its key; then
    check_box(where, box, sample_state) on each box (the names the devkit knows; sample_state: a dict per sample,
    for rules across its boxes)."""
    if not isinstance(data, dict):
        raise EvaluationError(f"results must be a JSON object with 'meta' and 'results', got {type(data).__name__}")
    try:
        model.model_validate(data)
    except ValidationError as err:
        raise EvaluationError(f"results file: {problem(err)}") from None
    results = data["results"]
    unknown = [t for t in results if t not in dataset_sample_tokens]
    if unknown:
        raise EvaluationError(f"{len(unknown)} sample token(s) in results are not in the dataset, e.g. {unknown[0]!r}")
    for token, boxes in results.items():
        if len(boxes) > max_boxes_per_sample:
            raise EvaluationError(f"results[{token!r}] has {len(boxes)} boxes; at most {max_boxes_per_sample} "
                                  "are allowed per sample")
        state: dict = {}
        for i, box in enumerate(boxes):
            where = f"results[{token!r}][{i}]"
            if box["sample_token"] != token:
                raise EvaluationError(f"{where}: sample_token {box['sample_token']!r} differs from its key")
            check_box(where, box, state)


def validate_results(data: Any, dataset_sample_tokens: set, max_boxes_per_sample: int = 500) -> None:
    """Raise EvaluationError naming the first problem in a parsed detection-results document."""
    from nuscenes.eval.detection.constants import ATTRIBUTE_NAMES, DETECTION_NAMES

    def check_box(where, box, _):
        if box["detection_name"] not in DETECTION_NAMES:
            raise EvaluationError(f"{where}: unknown detection_name {box['detection_name']!r} "
                                  f"(expected one of {sorted(DETECTION_NAMES)})")
        attribute = box["attribute_name"]
        if attribute and attribute not in ATTRIBUTE_NAMES:
            raise EvaluationError(f"{where}: unknown attribute_name {attribute!r}")

    validate_document(data, dataset_sample_tokens, DetectionDocument, check_box, max_boxes_per_sample)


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
