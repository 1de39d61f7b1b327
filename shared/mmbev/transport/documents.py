"""The results documents, typed once: the nuScenes detection and tracking results JSON
(`{"meta": {...}, "results": {sample_token: [box, ...]}}`) that `mmbev up` and the offline evaluation write
(mesh.results, evaluation.tracking.tracking_document: checked against these models before they are written) and
`mmbev eval` reads (evaluation.documents: these models first, then what needs the dataset -- known sample tokens,
the devkit's class and attribute names, every split sample listed, at most 500 boxes per sample).

A box: its sample token, a finite translation (3) and size (3, none negative), a rotation quaternion (4, not zero)
and a velocity (2, finite; the devkit reads only x and y), and its class and score (detection) or track id, class
and score (tracking). The meta flags are booleans; a detection document lists all five, a tracking one may leave
them out. Fields beyond these pass through (the devkit ignores them).

Pure: pydantic, and the list-shape rule of transport.records.
"""
from __future__ import annotations

import math
from typing import Annotated, Optional

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, StrictBool, StrictStr
from pydantic_core import PydanticCustomError

from mmbev.transport.records import list_of

META_KEYS = ("use_camera", "use_lidar", "use_radar", "use_map", "use_external")
MIN_QUAT_NORM = 1e-6


def _quaternion(q: list) -> list:
    if math.sqrt(sum(v * v for v in q)) < MIN_QUAT_NORM:
        raise PydanticCustomError("shape", "not a quaternion (zero norm)")
    return q


Finite = Annotated[float, Field(strict=True, allow_inf_nan=False)]
Vec3 = Annotated[list[Finite], list_of(3)]
Size = Annotated[list[Annotated[Finite, Field(ge=0)]], list_of(3)]
Quat = Annotated[list[Finite], list_of(4), AfterValidator(_quaternion)]
Velocity = Annotated[list[Finite], list_of(2)]


class _Box(BaseModel):
    model_config = ConfigDict(extra="allow", strict=True)
    sample_token: StrictStr
    translation: Vec3
    size: Size
    rotation: Quat
    velocity: Velocity


class DetectionBox(_Box):
    detection_name: StrictStr
    detection_score: Finite
    attribute_name: StrictStr = Field(description="'' where the class has none")


class TrackingBox(_Box):
    tracking_id: Annotated[str, Field(strict=True, min_length=1)]
    tracking_name: StrictStr
    tracking_score: Finite


class DetectionMeta(BaseModel):
    model_config = ConfigDict(extra="allow", strict=True)
    use_camera: StrictBool
    use_lidar: StrictBool
    use_radar: StrictBool
    use_map: StrictBool
    use_external: StrictBool


class TrackingMeta(BaseModel):
    model_config = ConfigDict(extra="allow", strict=True)
    use_camera: Optional[StrictBool] = None
    use_lidar: Optional[StrictBool] = None
    use_radar: Optional[StrictBool] = None
    use_map: Optional[StrictBool] = None
    use_external: Optional[StrictBool] = None


class DetectionDocument(BaseModel):
    model_config = ConfigDict(extra="allow", strict=True)
    meta: DetectionMeta
    results: dict[StrictStr, list[DetectionBox]]


class TrackingDocument(BaseModel):
    model_config = ConfigDict(extra="allow", strict=True)
    meta: TrackingMeta
    results: dict[StrictStr, list[TrackingBox]]


def meta_flags(use_camera: bool) -> dict:
    """A LiDAR(+camera) run's meta: camera as used, LiDAR on, no radar, map or external data."""
    return {"use_camera": bool(use_camera), "use_lidar": True, "use_radar": False, "use_map": False,
            "use_external": False}


_CONTAINERS = {("meta",): "must be an object of the use_* flags", ("results",): "must map sample tokens to box lists"}


def _path(loc) -> str:
    """('results', 'tok', 3, 'translation', 0) -> "results['tok'][3].translation[0]"; ('meta', 'use_lidar') ->
    "meta.use_lidar"."""
    out = ""
    for k, x in enumerate(loc):
        if isinstance(x, int) or (k == 1 and loc[0] == "results"):
            out += f"[{x!r}]"
        else:
            out += f".{x}" if out else str(x)
    return out


def problem(err) -> str:
    """A ValidationError as one line naming where in the document: "results['tok'][3] lacks 'size'",
    "results['tok'][3].translation: not a list of 3 numbers, got [1.0, 2.0]"."""
    e = err.errors(include_url=False)[0]
    loc = tuple(e["loc"])
    if e["type"] == "missing":
        return f"{_path(loc[:-1]) or 'the document'} lacks '{loc[-1]}'"
    got = repr(e.get("input"))
    if len(got) > 120:
        got = got[:117] + "..."
    why = _CONTAINERS.get(loc) if e["type"] in ("dict_type", "model_type") else None
    return f"{_path(loc) or 'the document'}: {why or e['msg'][0].lower() + e['msg'][1:]}, got {got}"
