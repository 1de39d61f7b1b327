"""What every service (and `mmbev up`) accepts off the wire: one decoder per input topic (DECODERS), each the
message type's own check (transport.messages) plus the typed model of the metadata its consumers read
(transport.records: the per-frame record FrameRecord with its PlanRecord, the coordinator's plan, a service's
StatusRecord) — and the rig (core.sensors.rig_from_dict).

A message that fails raises messages.DecodeError(reason, detail): the subscriber counts it per reason (its
`decode_errors`, on status/<service> and in the metrics), logs the first of each reason once, and drops it. So a
message that decodes is one the stage can use as it is: every field it reads has the type it expects, every
number is finite and within physical bounds (messages.MAX_COORD_M, MAX_SPEED_MPS), a plan has the planner's fields
and rules — and no hostile payload, however built, makes a stage raise. tests/unit/transport/test_hostile.py throws generated hostile payloads at every decoder here.

Fields a record does not carry are left to the stage's defaults (`meta.get`); those it carries are checked.
"""
from __future__ import annotations

from typing import Callable, Optional

import numpy as np

from mmbev.transport import messages, records
from mmbev.transport.messages import DecodeError, Message


def check_frame_record(msg: Message, required: tuple = ()) -> Message:
    """msg.meta as a per-frame record: the `required` fields present, every field it has (its plan among them) as
    transport.records' FrameRecord types it."""
    where = f"{msg.message_type} record"
    for name in required:
        if name not in msg.meta:
            raise DecodeError("garbage", f"{where} lacks {name!r}")
    records.check(msg.meta, where)
    return msg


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
    records.check_plan(msg.meta)  # PlanRecord: its fields, the rules across them, its follow-up
    return msg


def decode_frame_header(header, payload) -> dict:
    """Only the header (sync's pacer needs a stage's frame ids): its record's frame, when it names one, an int."""
    h = messages.decode_header(header)
    if "frame" in h["m"]:
        records.check({"frame": h["m"]["frame"]}, f"{h['t'][:40]} record")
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


def decode_status(header, payload) -> Message:
    """status/<service>: transport.records' StatusRecord (the service it is from; pid, version, counters with finite
    numbers, inputs typed where present)."""
    msg = messages.decode_message(header, payload, "status")
    records.check_status(msg.meta)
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
