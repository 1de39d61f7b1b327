"""The wire contracts of the metadata, typed once: the per-frame record (what a frame carries through the pipeline:
frame id, stamps, ego pose, the plan, stage timings and wall stamps, what each stage adds), the coordinator's plan
(PlanRecord) and a service's status heartbeat (StatusRecord).

FrameRecord is the one definition:
- the producer builds the record with it (sync's bundle: FrameRecord.build);
- each stage carries the fields marked `carried` forward (frame_meta, below);
- every consumer's decoder checks what a record holds against it (mesh.decoders.check_frame_record: check());
- the recorder and the tests read the same fields.

A field a record does not hold is left to the reader's default (`meta.get`); one it holds must have its type (None
only where the type says Optional): ints are counts (>= 0, int64) and never bools, numbers finite and bounded, poses vectors of three and quaternions of four
with a rotation's norm. Fields the model does not name pass through unchecked (extra="allow"): a stage's own
diagnostics. A record's plan is a PlanRecord: the planner's fields (coordinator.planner.Plan.to_dict) and the
coordinator's extras (plan id, target pose and stamp, ego motion, counts), with the rules across fields (a flag and a
scale per ROI, sweeps >= 1, rho_out in [0, 1], far_sweeps >= sweeps) and a keyframe plan's follow-up ("then").

Pure: pydantic and this package's bounds; no zenoh.
"""
from __future__ import annotations

import math
from typing import Annotated, Any, Optional

from pydantic import (AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field, StrictBool, StrictStr,
                      ValidationError, model_validator)
from pydantic_core import PydanticCustomError

from mmbev.transport.messages import (MAX_COORD_M, MAX_SPEED_MPS, QUAT_NORM, STAMP_MAX_NS, DecodeError, _short,
                                      rotation_norm_error)

MAX_NUMBER = 1e9  # any other number of a record (seconds, fractions, scales, budget ms, work): finite and below this
MAX_ROIS = 4096  # LiDAR ROIs of a plan, camera ROIs of one camera (a plan holds tens)
MAX_PIXELS_COORD = 1e6  # |u|, |v| of a camera ROI (pixels)


def _rotation(q: list) -> list:
    if (why := rotation_norm_error(q)) is not None:
        raise ValueError(why)
    return q


def list_of(n: int):
    """A list's length checked before its items: a pose (or a box) of the wrong shape is garbage, whatever its
    values (transport.documents uses it too)."""
    def check(v):
        if isinstance(v, list) and len(v) != n:
            raise PydanticCustomError("shape", "not a list of {n}", {"n": n})
        return v
    return BeforeValidator(check)


Count = Annotated[int, Field(strict=True, ge=0, le=STAMP_MAX_NS)]  # an id, a stamp (ns), a number of things
Number = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-MAX_NUMBER, le=MAX_NUMBER)]
Coord = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-MAX_COORD_M, le=MAX_COORD_M)]
Vec3 = Annotated[list[Coord], list_of(3)]
Quat = Annotated[list[Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-QUAT_NORM[1], le=QUAT_NORM[1])]],
                 list_of(4), AfterValidator(_rotation)]
Walls = Annotated[list[Count], list_of(3)]  # a stage's [arrival, pickup, publish] wall ns
Pair = Annotated[list[Count], list_of(2)]
Names = list[StrictStr]
FrameRef = Annotated[int, Field(strict=True, ge=-1, le=STAMP_MAX_NS)]  # a frame id, or -1 for none
Speed = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-MAX_SPEED_MPS, le=MAX_SPEED_MPS)]
Pixel = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-MAX_PIXELS_COORD, le=MAX_PIXELS_COORD)]
LidarRoi = Annotated[list[Coord], list_of(5)]  # (cx, cy, length, width, yaw), ego frame
CameraRoi = Annotated[list[Pixel], list_of(4)]  # (u0, v0, u1, v1), full-resolution pixels
PerCamera = Field(max_length=MAX_ROIS)


def _shape(why: str, **ctx):
    return PydanticCustomError("shape", why, ctx)


def _empty_is_none(v):
    return None if isinstance(v, dict) and not v else v


class PlanRecord(BaseModel):
    """The coordinator's plan for the next frame, as sync and every later stage read it (coordinator.planner.Plan
    and the coordinator's extras)."""
    model_config = ConfigDict(extra="allow", strict=True)

    frame: Count
    sweeps: Annotated[int, Field(strict=True, ge=1, le=STAMP_MAX_NS)]
    resolution_scale: Annotated[Number, Field(gt=0)]
    cameras: Names
    camera_rois: dict[StrictStr, Annotated[list[CameraRoi], PerCamera]]
    camera_roi_mandatory: dict[StrictStr, Annotated[list[StrictBool], PerCamera]]
    camera_roi_scales: dict[StrictStr, Annotated[list[Number], PerCamera]]
    lidar_rois: Annotated[list[LidarRoi], Field(max_length=MAX_ROIS)]
    lidar_roi_mandatory: Annotated[list[StrictBool], Field(max_length=MAX_ROIS)]
    rho_out: Annotated[Number, Field(ge=0, le=1)]
    keyframe: StrictBool
    full_frame: StrictBool
    lidar_only: StrictBool
    slop_s: Annotated[Number, Field(ge=0)]
    budget_ms: Number
    predicted_ms: Optional[Number]
    work: dict[StrictStr, Optional[Number]]
    reasons: dict[StrictStr, StrictStr]
    far_sweeps: Count = None
    far_range_m: Annotated[Number, Field(ge=0)] = None
    # the coordinator's extras
    plan_id: Count = None
    source_frame: FrameRef = None
    target_stamp_ns: Count = None
    target_t: Vec3 = None
    target_q: Quat = None
    ego_speed_mps: Speed = None
    ego_velocity: Annotated[list[Speed], Field(max_length=3)] = None
    min_ttc_s: Optional[Number] = None
    cone_margin_m: Optional[Number] = None
    roi_enabled: StrictBool = None
    cached_objects: Count = None
    lidar_roi_count: Count = None
    mandatory_roi_count: Count = None
    camera_roi_count: Count = None
    resolution: Number = None
    inputs_valid: StrictBool = None
    invalid_inputs: Names = None
    then: Annotated[Optional["PlanRecord"], BeforeValidator(_empty_is_none)] = Field(
        None, description="a keyframe plan's follow-up: the ROI plan of the same instant (no follow-up of its own)")

    @model_validator(mode="after")
    def _across_fields(self):
        for ch, boxes in self.camera_rois.items():
            if len(self.camera_roi_mandatory.get(ch, ())) != len(boxes) or \
                    len(self.camera_roi_scales.get(ch, ())) != len(boxes):
                raise _shape("camera {ch} has {n} ROIs but mismatched flag/scale lists", ch=ch, n=len(boxes))
        if len(self.lidar_roi_mandatory) != len(self.lidar_rois):
            raise _shape("lidar_roi_mandatory has {m} flags for {n} LiDAR ROIs", m=len(self.lidar_roi_mandatory),
                         n=len(self.lidar_rois))
        if self.far_sweeps is not None and self.far_sweeps < self.sweeps:
            raise ValueError(f"far_sweeps {self.far_sweeps} below sweeps {self.sweeps}")
        if (self.target_t is None) != (self.target_q is None):  # sync moves the ROIs by the target pose
            raise _shape("target_t and target_q come together")
        if self.then is not None and self.then.then is not None:
            raise _shape("a follow-up plan inside a follow-up plan")
        return self


def _counters(v: dict) -> dict:
    for k, x in v.items():
        if isinstance(x, (int, float)) and not isinstance(x, bool) and \
                not (math.isfinite(float(x)) and abs(float(x)) <= STAMP_MAX_NS):
            raise PydanticCustomError("finite_number" if not math.isfinite(float(x)) else "less_than_equal",
                                      "counter {k} = {x} is not a finite count", {"k": k, "x": repr(x)})
    return v


class InputStatus(BaseModel):
    """One input topic of a service's status: what its subscriber received, skipped, holds, refused by reason."""
    model_config = ConfigDict(extra="allow", strict=True)
    received: Count = None
    skipped: Count = None
    pending: Count = None
    decode_errors: dict[StrictStr, Count] = None


class StatusRecord(BaseModel):
    """status/<service>: the heartbeat the stall watch, `mmbev up` and the control plane read (the router's carries
    only service, pid and counters)."""
    model_config = ConfigDict(extra="allow", strict=True)
    service: StrictStr
    pid: Count = None
    version: StrictStr = None
    counters: Annotated[dict[StrictStr, Any], AfterValidator(_counters)] = None
    inputs: dict[StrictStr, InputStatus] = None
    config: dict = None
    loop_age_s: Optional[Number] = None
    query_errors: dict[StrictStr, Count] = None

CARRIED = {"carried": True}  # a field every stage copies forward (frame_meta)


class FrameRecord(BaseModel):
    """Every field a per-frame record may hold, with the stage that sets it."""
    model_config = ConfigDict(extra="allow", strict=True)

    # sync sets these on the bundle; every later stage carries them forward
    frame: Count = Field(None, json_schema_extra=CARRIED, description="the pipeline's frame id")
    exposure_wall_ns: Count = Field(None, json_schema_extra=CARRIED,
                                              description="when the frame's LiDAR sweep was exposed (wall ns)")
    keyframe: StrictBool = Field(None, json_schema_extra=CARRIED)
    sample_index: Optional[Count] = Field(None, json_schema_extra=CARRIED)
    sample_token: StrictStr = Field(None, json_schema_extra=CARRIED)
    t: Vec3 = Field(None, json_schema_extra=CARRIED, description="ego position at the sweep (global, m)")
    q: Quat = Field(None, json_schema_extra=CARRIED, description="ego rotation at the sweep (w, x, y, z)")
    sweeps: Optional[Count] = Field(None, json_schema_extra=CARRIED)
    far_sweeps: Optional[Count] = Field(None, description="the sweeps beyond the plan's far range (sync)")
    resolution: Optional[Number] = Field(None, json_schema_extra=CARRIED)
    cameras: dict[StrictStr, Count] = Field(None, json_schema_extra=CARRIED,
                                                      description="camera -> its frame's stamp (ns)")
    missing_cameras: Names = Field(None, json_schema_extra=CARRIED)
    stage_s: dict[StrictStr, Optional[Number]] = Field(None, json_schema_extra=CARRIED,
                                                                 description="stage -> its seconds (merged)")
    bundle_wall_ns: Count = Field(None, json_schema_extra=CARRIED)
    plan: Annotated[Optional[PlanRecord], BeforeValidator(_empty_is_none)] = Field(
        None, json_schema_extra=CARRIED, description="the coordinator's plan for the frame, in its ego frame")
    slop_s: Optional[Number] = Field(None, json_schema_extra=CARRIED)
    walls: dict[StrictStr, Walls] = Field(None, json_schema_extra=CARRIED,
                                                    description="stage -> [arrival, pickup, publish] wall ns (merged)")
    ingest_wall_ns: Count = None
    # what the encoders and the fusion head add
    plan_id: Optional[Count] = None
    plan_keyframe: StrictBool = None
    plan_full_frame: StrictBool = None
    lidar_points: Optional[Count] = None
    lidar_points_kept: Optional[Count] = None
    lidar_cell_fraction: Optional[Number] = None
    roi_point_fraction: Optional[Number] = None
    lidar_roi_count: Optional[Count] = None
    mandatory_roi_count: Optional[Count] = None
    camera_roi_count: Optional[Count] = None
    crop_downsample: Optional[Count] = None
    crop_hw: Pair = None
    camera_pixels_fraction: Optional[Number] = None
    cameras_used: Names = None
    roi_cameras: Names = None
    windows: Optional[Count] = None
    decode_fraction: Optional[Number] = None
    coasted: Optional[Count] = None
    coasted_tracks: dict[StrictStr, Optional[Number]] = None
    coasted_age_max_s: Optional[Number] = None
    camera_age_s: Optional[Number] = None
    lidar_only: StrictBool = None
    detector: StrictStr = None
    output_wall_ns: Count = None
    e2e_latency_s: Optional[Number] = None
    # the mandatory set (the lane, or the fusion head's mandatory first)
    mandatory: StrictBool = None
    mandatory_latency_s: Optional[Number] = None
    mandatory_objects_followed: Optional[Count] = None
    lane: StrictStr = None
    full_frame_stamp_ns: Count = None
    # input health (core.health.InputHealth.stamp)
    inputs_valid: StrictBool = None
    invalid_inputs: Names = None

    @classmethod
    def carried(cls) -> tuple:
        """The fields a stage copies forward from its input's record."""
        return tuple(n for n, f in cls.model_fields.items() if (f.json_schema_extra or {}).get("carried"))

    @classmethod
    def build(cls, **fields) -> dict:
        """A new record (the producer's): the fields checked, returned as the dict that travels, as given."""
        check(fields, "new record")
        return fields


_CARRIED_FIELDS = FrameRecord.carried()
_RANGE = {"greater_than", "greater_than_equal", "less_than", "less_than_equal", "value_error"}


def check(meta: dict, where: str, model: type = FrameRecord) -> dict:
    """meta against `model` (FrameRecord, PlanRecord, StatusRecord): DecodeError(reason, "<where> 'field' = value:
    what") on the first field that is not what the record says (reason: garbage for a wrong type or shape, range for
    a bound or a norm, non_finite)."""
    if not isinstance(meta, dict):
        raise DecodeError("garbage", f"{where} = {_short(meta)}: not a map")
    try:
        model.model_validate(meta)
    except ValidationError as err:
        e = err.errors(include_url=False)[0]
        kind = e["type"]
        reason = "non_finite" if kind == "finite_number" else "range" if kind in _RANGE else "garbage"
        name = ".".join(str(x) for x in e["loc"])
        value = e.get("input")
        if isinstance(value, dict):  # a rule across a map's fields: what is wrong, not the whole map
            raise DecodeError(reason, f"{where} {name!r}: {e['msg']}") from None
        raise DecodeError(reason, f"{where} {name!r} = {_short(value)}: {e['msg']}") from None
    return meta


def check_plan(plan, where: str = "plan") -> dict:
    """A plan against PlanRecord (DecodeError as check())."""
    return check(plan, where, PlanRecord)


def check_status(meta, where: str = "status record") -> dict:
    """A status heartbeat against StatusRecord (DecodeError as check())."""
    return check(meta, where, StatusRecord)


def frame_meta(src: dict, **extra) -> dict:
    """Copy the per-frame fields a downstream stage must keep (frame id, stamps, keyframe, sample token, ego pose,
    stage timings so far) and add `extra`; stage timings merge instead of replacing."""
    out = {k: src[k] for k in _CARRIED_FIELDS if k in src}
    stage = dict(out.get("stage_s", {}))
    stage.update(extra.pop("stage_s", {}))
    out["stage_s"] = stage
    walls = dict(out.get("walls", {}))  # stage -> [arrival, pickup, publish] wall ns (timing.breakdown)
    walls.update(extra.pop("walls", {}))
    out["walls"] = walls
    out.update(extra)
    return out
