"""What every service (and `mmbev up`) accepts off the wire: one decoder per input topic (DECODERS), each the
message type's own check (transport.messages) plus the schema of the metadata its consumers read — the per-frame
record (transport.records.FrameRecord: frame id, stamps, ego pose, stage timings, wall stamps), the coordinator's
plan, a status record, the rig.

A message that fails raises messages.DecodeError(reason, detail): the subscriber counts it per reason (its
`decode_errors`, on status/<service> and in the metrics), logs the first of each reason once, and drops it. So a
message that decodes is one the stage can use as it is: every field it reads has the type it expects, every
number is finite and within physical bounds (messages.MAX_COORD_M, MAX_SPEED_MPS), a plan parses
(coordinator.planner.Plan.from_dict) with finite values — and no hostile payload, however built, makes a stage
raise. tests/unit/transport/test_hostile.py throws generated hostile payloads at every decoder here.

Fields a record does not carry are left to the stage's defaults (`meta.get`); those it carries are checked.
"""
from __future__ import annotations

import math
from typing import Callable, Optional

import numpy as np

from mmbev.transport import messages, records
from mmbev.transport.messages import (MAX_COORD_M, MAX_SPEED_MPS, QUAT_NORM, STAMP_MAX_NS, DecodeError, Message,
                                      _short)

MAX_ROIS = 4096  # LiDAR ROIs of a plan, camera ROIs of one camera (a plan holds tens)
MAX_PIXELS_COORD = 1e6  # |u|, |v| of a camera ROI (pixels)
MAX_PLAN_NUMBER = 1e9  # any other number of a plan (budget ms, work, scale): finite and below this


# ------------------------------------------------------------------------------------------ field checks
def _fail(reason: str, where: str, name: str, value, what: str):
    raise DecodeError(reason, f"{where} {name!r} = {_short(value)}: {what}")


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _count(where, name, v):  # an int >= 0 that fits int64
    if not _is_int(v):
        _fail("garbage", where, name, v, "not an int")
    if not 0 <= v <= STAMP_MAX_NS:
        _fail("range", where, name, v, "not an int64 >= 0")


def _count_or_none(where, name, v):
    if v is not None:
        _count(where, name, v)


def _frame_ref(where, name, v):  # a frame id, or -1 for none
    if not _is_int(v):
        _fail("garbage", where, name, v, "not an int")
    if not -1 <= v <= STAMP_MAX_NS:
        _fail("range", where, name, v, "not a frame id (>= -1)")


def _bool(where, name, v):
    if not isinstance(v, bool):
        _fail("garbage", where, name, v, "not a bool")


def _str(where, name, v):
    if not isinstance(v, str):
        _fail("garbage", where, name, v, "not a str")


def _number(where, name, v, bound: float = MAX_PLAN_NUMBER):
    if not _is_number(v):
        _fail("garbage", where, name, v, "not a number")
    if not math.isfinite(float(v)):
        _fail("non_finite", where, name, v, "not finite")
    if abs(float(v)) > bound:
        _fail("range", where, name, v, f"beyond +-{bound:g}")


def _number_or_none(where, name, v):
    if v is not None:
        _number(where, name, v)


def _numbers(where, name, v, length=None, bound: float = MAX_PLAN_NUMBER, max_len: int = MAX_ROIS):
    if not isinstance(v, list) or (length is not None and len(v) != length) or len(v) > max_len:
        _fail("garbage", where, name, v, f"not a list of {length or 'some'} numbers")
    for x in v:
        _number(where, name, x, bound)


def _vec3(where, name, v):
    _numbers(where, name, v, 3, MAX_COORD_M)


def _quat(where, name, v):
    _numbers(where, name, v, 4, QUAT_NORM[1])
    if (why := messages.rotation_norm_error(v)) is not None:
        _fail("range", where, name, v, why)


def _strs(where, name, v):
    if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
        _fail("garbage", where, name, v, "not a list of str")


def _str_to(check):
    def run(where, name, v):
        if not isinstance(v, dict):
            _fail("garbage", where, name, v, "not a map")
        for k, x in v.items():
            if not isinstance(k, str):
                _fail("garbage", where, name, k, "a key that is not a str")
            check(where, f"{name}.{k}", x)
    return run


def check_frame_record(msg: Message, required: tuple = ()) -> Message:
    """msg.meta as a per-frame record: the `required` fields present, every field it has as transport.records'
    FrameRecord types it, and its plan (if any) a plan (check_plan)."""
    where = f"{msg.message_type} record"
    meta = msg.meta
    for name in required:
        if name not in meta:
            raise DecodeError("garbage", f"{where} lacks {name!r}")
    records.check(meta, where)
    if meta.get("plan") is not None:
        check_plan(meta["plan"], f"{where} plan")
    return msg


# ----------------------------------------------------------------------------------------------- the plan
_PLAN_EXTRAS: dict = {
    "plan_id": _count, "source_frame": _frame_ref, "target_stamp_ns": _count, "target_t": _vec3,
    "target_q": _quat, "ego_speed_mps": lambda w, n, v: _number(w, n, v, MAX_SPEED_MPS),
    "ego_velocity": lambda w, n, v: _numbers(w, n, v, None, MAX_SPEED_MPS, max_len=3),
    "min_ttc_s": _number_or_none, "cone_margin_m": _number_or_none, "roi_enabled": _bool,
    "cached_objects": _count, "lidar_roi_count": _count, "mandatory_roi_count": _count, "camera_roi_count": _count,
    "resolution": _number, "inputs_valid": _bool, "invalid_inputs": _strs,
}


def check_plan(plan, where: str = "plan", nested: bool = False) -> dict:
    """A plan (the coordinator's, as sync and every later stage read it): Plan.from_dict's rules, every number
    finite and bounded, the extras (plan id, target pose and stamp, ego motion, counts) typed, a keyframe's
    follow-up plan ("then") checked the same way. DecodeError otherwise."""
    from mmbev.coordinator.planner import Plan
    if not isinstance(plan, dict):
        _fail("garbage", where, "plan", plan, "not a map")
    try:
        Plan.from_dict(plan)
    except (ValueError, OverflowError) as err:  # OverflowError: int(inf)
        raise DecodeError("garbage", f"{where}: {str(err)[:200]}") from None
    for name in ("frame", "sweeps"):
        _count(where, name, plan[name])
    for name in ("resolution_scale", "rho_out", "slop_s", "budget_ms"):
        _number(where, name, plan[name])
    if plan["slop_s"] < 0:
        _fail("range", where, "slop_s", plan["slop_s"], "negative")
    _number_or_none(where, "predicted_ms", plan["predicted_ms"])
    _str_to(_number_or_none)(where, "work", plan["work"])
    if len(plan["lidar_rois"]) > MAX_ROIS or len(plan["camera_rois"]) > MAX_ROIS:
        _fail("range", where, "lidar_rois", len(plan["lidar_rois"]), f"more than {MAX_ROIS} ROIs")
    for roi in plan["lidar_rois"]:
        _numbers(where, "lidar_rois", roi, 5, MAX_COORD_M)
    for key in ("camera_rois", "camera_roi_scales"):
        for ch, boxes in plan[key].items():
            if not isinstance(ch, str) or not isinstance(boxes, list) or len(boxes) > MAX_ROIS:
                _fail("garbage", where, key, ch, "not a camera's list of ROIs")
            for b in boxes:
                if key == "camera_rois":
                    _numbers(where, f"{key}.{ch}", b, 4, MAX_PIXELS_COORD)
                else:
                    _number(where, f"{key}.{ch}", b)
    _strs(where, "cameras", plan["cameras"])
    for name, check in _PLAN_EXTRAS.items():
        if name in plan:
            check(where, name, plan[name])
    if "target_t" in plan and "target_q" not in plan:  # sync moves the ROIs by the target pose: both or neither
        _fail("garbage", where, "target_t", plan["target_t"], "without target_q")
    if "then" in plan:
        if nested:
            _fail("garbage", where, "then", "...", "a follow-up plan inside a follow-up plan")
        if plan["then"]:
            check_plan(plan["then"], f"{where} then", nested=True)
    return plan


# ------------------------------------------------------------------------------------------------ decoders
def decode_bundle(header, payload) -> Message:
    """The encoders' bundle: messages.decode_bundle, then its frame record (the plan among it)."""
    return check_frame_record(messages.decode_bundle(header, payload), ("frame", "exposure_wall_ns", "t", "q"))


def _bev(msg: Message) -> np.ndarray:
    a = msg.arrays.get("bev")
    if a is None:
        raise DecodeError("shape", f"{msg.message_type} without its 'bev' array")
    if a.dtype not in (np.float16, np.float32):
        raise DecodeError("dtype", f"{msg.message_type}.bev is {a.dtype}, expected float16 or float32")
    if a.ndim != 3 or not all(a.shape):
        raise DecodeError("shape", f"{msg.message_type}.bev has shape {a.shape}, expected (C, nx, ny)")
    if not np.isfinite(a).all():
        raise DecodeError("non_finite", f"{msg.message_type}.bev holds NaN or inf")
    return a


def decode_lidar_features(header, payload) -> Message:
    """feature/lidar: the frame record the fusion head reads, and either the learned BEV map ("bev", (C, nx, ny)
    finite float) or the classical path's boxes (messages.boxes_from_message) and occupancy grid. Whether the map
    has this fusion head's model's shape is the fusion head's check (it knows the model)."""
    msg = check_frame_record(messages.decode_message(header, payload, "lidar_features"),
                             ("frame", "exposure_wall_ns", "t", "q"))
    if "bev" in msg.arrays:
        _bev(msg)
    else:
        messages.boxes_from_message(msg)
        occ = msg.arrays.get("occupancy")
        if occ is not None and (occ.dtype != np.uint8 or occ.ndim != 2):
            raise DecodeError("shape", f"lidar_features.occupancy is {occ.shape} {occ.dtype}, expected 2-D uint8")
    return msg


def decode_camera_features(header, payload) -> Message:
    """feature/camera: the frame record and the BEV map ((C, nx, ny) finite float; its shape against the model
    or grid is the fusion head's check)."""
    msg = check_frame_record(messages.decode_message(header, payload, "camera_features"), ("frame",))
    _bev(msg)
    return msg


def decode_detections(header, payload) -> messages.Detections:
    """detections, detections/mandatory: the boxes (messages.decode_detections: known classes, bounded values) and
    the frame record every reader needs (the frame, its exposure instant and the ego pose the boxes belong to)."""
    det = messages.decode_detections(header, payload)
    check_frame_record(Message("detections", det.stamp_ns, det.frame_id, meta=det.meta),
                       ("frame", "exposure_wall_ns", "t", "q"))
    return det


def decode_plan(header, payload) -> Message:
    msg = messages.decode_message(header, payload, "plan")
    check_plan(msg.meta)
    return msg


def decode_frame_header(header, payload) -> dict:
    """Only the header (sync's pacer needs a stage's frame ids): its record's frame, when it names one, an int."""
    h = messages.decode_header(header)
    if "frame" in h["m"]:
        _count(f"{h['t'][:40]} record", "frame", h["m"]["frame"])
    return h


def decode_calibration(header, payload) -> Message:
    """calibration: the rig (core.sensors.rig_from_dict) — every stage builds its geometry from it."""
    from mmbev.core.sensors import rig_from_dict
    msg = messages.decode_message(header, payload, "calibration")
    try:
        rig_from_dict(msg.meta.get("rig"))
    except ValueError as err:
        raise DecodeError("garbage", f"calibration: {str(err)[:200]}") from None
    return msg


def _status_counters(where, name, v):
    if not isinstance(v, dict):
        _fail("garbage", where, name, v, "not a map")
    for k, x in v.items():
        if _is_number(x):
            _number(where, f"{name}.{k}", x, float(STAMP_MAX_NS))


def _status_inputs(where, name, v):
    if not isinstance(v, dict):
        _fail("garbage", where, name, v, "not a map")
    for topic, rec in v.items():
        if not isinstance(rec, dict):
            _fail("garbage", where, f"{name}.{topic}", rec, "not a map")
        for k in ("received", "skipped", "pending"):
            if k in rec:
                _count(where, f"{name}.{topic}.{k}", rec[k])
        if "decode_errors" in rec:
            _str_to(_count)(where, f"{name}.{topic}.decode_errors", rec["decode_errors"])


def _map(where, name, v):
    if not isinstance(v, dict):
        _fail("garbage", where, name, v, "not a map")


_STATUS_FIELDS = {"service": _str, "pid": _count, "version": _str, "counters": _status_counters,
                  "inputs": _status_inputs, "config": _map, "loop_age_s": _number_or_none,
                  "query_errors": _str_to(_count)}


def decode_status(header, payload) -> Message:
    """status/<service>: the service it is from, and what the stall watch, `mmbev up` and the control plane read of
    it typed where present (pid, version, counters with finite numbers, inputs; the router's heartbeat carries
    only service, pid and counters)."""
    msg = messages.decode_message(header, payload, "status")
    if "service" not in msg.meta:
        raise DecodeError("garbage", "status record lacks 'service'")
    for name, check in _STATUS_FIELDS.items():
        if name in msg.meta:
            check("status record", name, msg.meta[name])
    return msg


def camera_header(channel: str) -> Callable:
    """sync's decoder of one camera's topic: messages.decode_camera_header, the frame naming that camera."""
    def decode(header, payload):
        return messages.decode_camera_header(header, payload, channel)
    return decode


# topic -> the decoder its subscribers use (sensor/camera/<ch>: camera_header(ch); the pacer's headers:
# decode_frame_header). config/update and config stay generic: LiveConfig.offer and restore_config validate the
# announcement against the config schema and count their own rejections.
DECODERS: dict = {
    "sensor/lidar/LIDAR_TOP": messages.decode_lidar_sweep,
    "sensor/ego": messages.decode_ego_state,
    "truth": messages.decode_ground_truth,
    "bundle": decode_bundle,
    "feature/lidar": decode_lidar_features,
    "feature/camera": decode_camera_features,
    "detections": decode_detections,
    "detections/mandatory": decode_detections,
    "plan": decode_plan,
    "calibration": decode_calibration,
}


def decoder(name: str) -> Optional[Callable]:
    """The decoder of topic `name` (None: the topic's codec, i.e. generic)."""
    if name.startswith("sensor/camera/"):
        return camera_header(name.rsplit("/", 1)[1])
    if name.startswith("status/"):
        return decode_status
    return DECODERS.get(name)


def subscriber(node, name: str, mode: Optional[str] = None, **kwargs):
    """node.subscriber(topic `name`, mode) with the topic's decoder (kwargs: backlog, condition, ...)."""
    from mmbev.transport import topics
    kwargs.setdefault("decoder", decoder(name))
    return node.subscriber(topics.topic(name), mode, **kwargs)
