"""The per-frame record: the metadata a frame carries through the pipeline (frame id, stamps, ego pose, the plan, stage
timings and wall stamps, what each stage adds), typed once.

FrameRecord is the one definition:
- the producer builds the record with it (sync's bundle: FrameRecord.build);
- each stage carries the fields marked `carried` forward (frame_meta, below);
- every consumer's decoder checks what a record holds against it (mesh.inputs.check_frame_record: check());
- the recorder and the tests read the same fields.

A field a record does not hold is left to the reader's default (`meta.get`); one it holds must have its type (None
only where the type says Optional): ints are counts (>= 0, int64) and never bools, numbers finite and bounded, poses vectors of three and quaternions of four
with a rotation's norm. Fields the model does not name pass through unchecked (extra="allow"): a stage's own
diagnostics. The plan is typed here as a map and checked in full by mesh.inputs.check_plan (it is the planner's).

Pure: pydantic and this package's bounds; no zenoh.
"""
from __future__ import annotations

from typing import Annotated, Optional

from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field, StrictBool, StrictStr, ValidationError
from pydantic_core import PydanticCustomError

from mmbev.transport.messages import MAX_COORD_M, QUAT_NORM, STAMP_MAX_NS, DecodeError, _short, rotation_norm_error

MAX_NUMBER = 1e9  # any other number of a record (seconds, fractions, scales): finite and below this


def _rotation(q: list) -> list:
    if (why := rotation_norm_error(q)) is not None:
        raise ValueError(why)
    return q


def _length(n: int):
    """A list's length before its items: a pose of the wrong shape is garbage, whatever its values."""
    def check(v):
        if isinstance(v, list) and len(v) != n:
            raise PydanticCustomError("shape", "not a list of {n}", {"n": n})
        return v
    return BeforeValidator(check)


Count = Annotated[int, Field(strict=True, ge=0, le=STAMP_MAX_NS)]  # an id, a stamp (ns), a number of things
Number = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-MAX_NUMBER, le=MAX_NUMBER)]
Coord = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-MAX_COORD_M, le=MAX_COORD_M)]
Vec3 = Annotated[list[Coord], _length(3)]
Quat = Annotated[list[Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-QUAT_NORM[1], le=QUAT_NORM[1])]],
                 _length(4), AfterValidator(_rotation)]
Walls = Annotated[list[Count], _length(3)]  # a stage's [arrival, pickup, publish] wall ns
Pair = Annotated[list[Count], _length(2)]
Names = list[StrictStr]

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
    plan: Optional[dict] = Field(None, json_schema_extra=CARRIED, description="the coordinator's plan for the frame "
                                 "(mesh.inputs.check_plan)")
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


def check(meta: dict, where: str) -> dict:
    """meta against FrameRecord: DecodeError(reason, "<where> 'field' = value: what") on the first field that is not
    what the record says (reason: garbage for a wrong type or shape, range for a bound or a norm, non_finite)."""
    try:
        FrameRecord.model_validate(meta)
    except ValidationError as err:
        e = err.errors(include_url=False)[0]
        kind = e["type"]
        reason = "non_finite" if kind == "finite_number" else "range" if kind in _RANGE else "garbage"
        name = ".".join(str(x) for x in e["loc"])
        raise DecodeError(reason, f"{where} {name!r} = {_short(e.get('input'))}: {e['msg']}") from None
    return meta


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
