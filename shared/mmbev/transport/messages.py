"""Wire format of every mm-bev message: a small msgpack header plus raw array bytes. Never pickle.

Layout (documented choice): a message travels as TWO byte strings,
- the **header** (msgpack map) rides in the Zenoh *attachment*, so a subscriber can read stamps and shapes without
  touching the payload, and
- the **payload** is the raw bytes of zero or more numpy arrays concatenated in header order (C order, little
  endian), carried as the Zenoh payload.
`pack_blob` / `unpack_blob` join the two into one self-delimiting blob for files and recordings.

Header keys (short, since they are on every message):
    v  schema version (int, must equal SCHEMA_VERSION)     t  message type (str, a payload type of the topic table)
    s  sensor stamp, ns (int)                               p  publish stamp, ns (int, wall clock at encode)
    f  frame id (str)                                       e  encoding of the image payload: "raw" | "jpeg"
    ok producer's own validity flag (bool)                  a  [[name, dtype, shape], ...] in payload order
    m  small free metadata (msgpack map: str keys, plain values)

Decoding never trusts the header: every failure raises `DecodeError(reason, detail)` with one short reason
category from REASONS, so services count and drop bad messages instead of crashing. Arrays come back as read-only
views on the payload (`np.frombuffer`, no copy); call `.copy()` to own or modify one.

This module is pure: it imports no zenoh (runtime.py does the sending).
"""
from __future__ import annotations

import math
import struct
import time
from dataclasses import dataclass, field
from typing import Callable, NamedTuple, Optional, Union

import cv2
import msgpack
import numpy as np

from mmbev.core.classes import CLASSES
from mmbev.core.sensors import Box3D, CameraFrame, EgoPose, EgoState, GroundTruth, LidarSweep, jpeg_size

# 2: boxes carry box_track_id (int64, the fusion head's track id; -1 none). A reader takes its own version only (a
# header of another one is refused as "schema_version"), so every process of a mesh runs the same build.
SCHEMA_VERSION = 2

# Reason categories a DecodeError carries (a service's drop counters are keyed by these).
REASONS: tuple[str, ...] = (
    "garbage",         # not a msgpack header map / missing or mistyped header fields
    "schema_version",  # header from another schema version
    "message_type",    # a different message type than the topic carries
    "dtype",           # array dtype not allowed, or not the one the message type needs
    "array_size",      # payload length differs from what the header's dtypes and shapes add up to
    "shape",           # an array the message type needs is missing or has the wrong shape
    "non_finite",      # NaN/inf where the message type requires finite values
    "image",           # the JPEG payload does not decode (or declares a size other than its header's)
    "range",           # a number outside what the field allows: a stamp outside int64, a non-unit quaternion,
                       # a coordinate or speed beyond any vehicle's, an unknown class name
)

# Bounds of what a message may carry (a value beyond them is "range"): no sensor, pose or box of a vehicle comes
# near them, and they keep every later product and sum of such values finite in float64.
STAMP_MAX_NS = 2 ** 63 - 1  # stamps are int64 nanoseconds, >= 0
MAX_COORD_M = 1e7  # |x|, |y|, |z| of a pose, a box or a LiDAR point (the global frame of a map is ~1e4 m across)
MAX_SPEED_MPS = 1e3  # |velocity|, |speed|, |acceleration|, |yaw rate| of the ego or a box
QUAT_NORM = (0.5, 2.0)  # a rotation quaternion's norm (quat_to_rotmat normalises; zero or absurd norms are refused)
MAX_IMAGE_SIDE = 16384  # pixels: a camera frame's height and width
MAX_IMAGE_PIXELS = 4096 * 4096  # a JPEG declaring more is not decoded (a decompression bomb, not a camera)
MAX_NDIM = 32  # numpy's own limit on array dimensions
MAX_HEADER_DEPTH = 32  # nesting of the header's maps and lists (a plan is 4 deep)
MAX_ELEMENTS = 2 ** 40  # the product of an array's non-zero dimensions (numpy refuses shapes past int64)

# Little-endian plain numeric dtypes only: no object, string or structured dtypes can come off the wire.
ALLOWED_DTYPES = frozenset({"|b1", "|u1", "|i1", "<u2", "<i2", "<u4", "<i4", "<u8", "<i8", "<f2", "<f4", "<f8"})
IMAGE_ENCODINGS = ("raw", "jpeg")
_CLASS_SET = frozenset(CLASSES)
_HEADER_KEYS = {"v": int, "t": str, "s": int, "p": int, "f": str, "e": str, "ok": bool, "a": list, "m": dict}


class DecodeError(ValueError):
    """A message that cannot be used. `reason` is one of REASONS; `detail` says what was wrong."""

    def __init__(self, reason: str, detail: str):
        if reason not in REASONS:
            raise ValueError(f"unknown decode-error reason {reason!r}")
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


class Encoded(NamedTuple):
    header: bytes  # msgpack header -> Zenoh attachment
    payload: bytearray  # concatenated array bytes -> Zenoh payload


@dataclass
class Message:
    """The generic message every typed codec maps onto."""
    message_type: str
    stamp_ns: int
    frame_id: str = ""
    arrays: dict = field(default_factory=dict)  # name -> np.ndarray, in payload order
    meta: dict = field(default_factory=dict)
    publish_ns: int = 0  # 0: stamped with time.time_ns() at encode
    encoding: str = "raw"
    valid: bool = True


# ---------------------------------------------------------------------------------------------------- generic

def encode_message(msg: Message) -> Encoded:
    if not isinstance(msg.message_type, str) or not msg.message_type:
        raise ValueError(f"message_type must be a non-empty str, got {msg.message_type!r}")
    if msg.encoding not in IMAGE_ENCODINGS:
        raise ValueError(f"encoding must be one of {IMAGE_ENCODINGS}, got {msg.encoding!r}")
    layout, flats, total = [], [], 0
    for name, array in msg.arrays.items():
        if not isinstance(name, str):
            raise ValueError(f"array names must be str, got {name!r}")
        a = np.asarray(array)
        if a.dtype.byteorder == ">":
            a = a.astype(a.dtype.newbyteorder("<"))
        if a.dtype.str not in ALLOWED_DTYPES:
            raise ValueError(f"array {name!r}: dtype {a.dtype} cannot travel; allowed: {sorted(ALLOWED_DTYPES)}")
        flat = np.ascontiguousarray(a).reshape(-1).view(np.uint8)
        layout.append([name, a.dtype.str, list(a.shape)])
        flats.append(flat)
        total += flat.size
    header = {
        "v": SCHEMA_VERSION, "t": msg.message_type, "s": int(msg.stamp_ns),
        "p": int(msg.publish_ns or time.time_ns()), "f": str(msg.frame_id), "e": msg.encoding,
        "ok": bool(msg.valid), "a": layout, "m": msg.meta,
    }
    try:
        header_bytes = msgpack.packb(header, use_bin_type=True)
    except (TypeError, ValueError, OverflowError) as err:
        raise ValueError(f"metadata of a {msg.message_type!r} message is not msgpack-serialisable: {err}") from err
    payload = bytearray(total)  # one copy of the array bytes, straight into the buffer zenoh sends
    offset = 0
    view = np.frombuffer(payload, dtype=np.uint8)
    for flat in flats:
        view[offset:offset + flat.size] = flat
        offset += flat.size
    return Encoded(header_bytes, payload)


def _nesting_within(obj, limit: int) -> bool:
    """Whether the maps and lists of `obj` nest at most `limit` deep (level by level: no recursion, no generator)."""
    level = [obj]
    for _ in range(limit):
        deeper = []
        for o in level:
            for v in (o.values() if type(o) is dict else o):
                if type(v) is dict or type(v) is list:
                    deeper.append(v)
        if not deeper:
            return True
        level = deeper
    return False


def _short(value, limit: int = 120) -> str:
    """repr for an error message: trimmed (a hostile list may hold 10**5 items)."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + f"... ({len(text)} chars)"


def decode_header(header: Union[bytes, bytearray, memoryview, None]) -> dict:
    """Parse and type-check a header; raises DecodeError('garbage' | 'schema_version' | 'range')."""
    if header is None or len(header) == 0:
        raise DecodeError("garbage", "no header (empty attachment)")
    try:
        h = msgpack.unpackb(bytes(header), raw=False, strict_map_key=True)
    except Exception as err:  # msgpack raises several unrelated types for corrupt input
        raise DecodeError("garbage", f"header is not msgpack ({type(err).__name__}: {err})") from None
    if not isinstance(h, dict):
        raise DecodeError("garbage", f"header is a msgpack {type(h).__name__}, not a map")
    if not _nesting_within(h, MAX_HEADER_DEPTH):
        # msgpack unpacks ~1000 levels; repr, json and msgpack's own packer overflow Python's stack on them
        raise DecodeError("garbage", f"header nested deeper than {MAX_HEADER_DEPTH} levels")
    if "v" not in h:
        raise DecodeError("garbage", "header has no schema version 'v'")
    if h["v"] != SCHEMA_VERSION:
        raise DecodeError("schema_version", f"header schema version {h['v']!r}, this build reads {SCHEMA_VERSION}")
    for name, kind in _HEADER_KEYS.items():
        if name not in h:
            raise DecodeError("garbage", f"header field {name!r} missing")
        value = h[name]
        if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
            raise DecodeError("garbage", f"header field {name!r} is {type(value).__name__}, expected {kind.__name__}")
    for name in ("s", "p"):
        if not 0 <= h[name] <= STAMP_MAX_NS:
            raise DecodeError("range", f"header stamp {name!r} = {h[name]} is not an int64 nanosecond count >= 0")
    if h["e"] not in IMAGE_ENCODINGS:
        raise DecodeError("garbage", f"unknown encoding {h['e']!r}")
    return h


def decode_message(header, payload, expected_type: Optional[str] = None) -> Message:
    h = decode_header(header)
    if expected_type is not None and h["t"] != expected_type:
        raise DecodeError("message_type", f"got a {h['t']!r} message where {expected_type!r} was expected")
    if payload is None:
        payload = b""
    if isinstance(payload, memoryview):
        buffer = payload.cast("B") if payload.format != "B" or payload.ndim != 1 else payload
    else:
        buffer = payload if isinstance(payload, (bytes, bytearray)) else bytes(payload)
    # Sizes are checked against the bytes actually present before anything is viewed or allocated: Python ints
    # (no int64 wrap-around of a shape product such as 2**32 x 2**32), and the running total is compared with the
    # payload after every entry, so a header declaring 10**12 elements costs one multiplication.
    layout, arrays, offset, seen, size = [], {}, 0, set(), len(buffer)
    for entry in h["a"]:
        if (not isinstance(entry, list) or len(entry) != 3 or not isinstance(entry[0], str)
                or not isinstance(entry[1], str) or not isinstance(entry[2], list)
                or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in entry[2])):
            raise DecodeError("garbage", f"array entry {str(entry)[:120]} is not [name, dtype, shape]")
        name, dtype_str, shape = entry
        if dtype_str not in ALLOWED_DTYPES:
            raise DecodeError("dtype", f"array {name[:80]!r} has dtype {dtype_str[:40]!r}, not a plain little-endian "
                                       f"number")
        if name in seen:
            raise DecodeError("garbage", f"array {name[:80]!r} listed twice")
        if len(shape) > MAX_NDIM or math.prod(max(d, 1) for d in shape) > MAX_ELEMENTS:
            raise DecodeError("shape", f"array {name[:80]!r} has shape {str(shape)[:120]}: more than {MAX_NDIM} "
                                       f"dimensions or {MAX_ELEMENTS} elements even where one of them is 0")
        seen.add(name)
        dtype = np.dtype(dtype_str)
        count = math.prod(shape)
        nbytes = count * dtype.itemsize
        if offset + nbytes > size:
            raise DecodeError("array_size", f"array {name[:80]!r} declares {nbytes} bytes at offset {offset}; the "
                                            f"payload has {size}")
        layout.append((name, dtype, tuple(shape), count, offset))
        offset += nbytes
    if offset != size:
        raise DecodeError("array_size", f"header describes {offset} array bytes, payload has {size}")
    for name, dtype, shape, count, start in layout:
        try:
            a = np.frombuffer(buffer, dtype=dtype, count=count, offset=start).reshape(shape)
        except ValueError as err:  # not reached with the checks above; a numpy limit they do not know of
            raise DecodeError("shape", f"array {name[:80]!r} of shape {shape}: {err}") from None
        a.flags.writeable = False
        arrays[name] = a
    return Message(message_type=h["t"], stamp_ns=h["s"], frame_id=h["f"], arrays=arrays, meta=h["m"],
                   publish_ns=h["p"], encoding=h["e"], valid=h["ok"])


# ----------------------------------------------------------------------------------------- validation helpers

def _need_array(msg: Message, name: str, dtype, ndim: int, last_dim: Optional[int] = None,
                rows: Optional[int] = None, finite: bool = False) -> np.ndarray:
    if name not in msg.arrays:
        raise DecodeError("shape", f"{msg.message_type} needs array {name!r}; got {sorted(msg.arrays)}")
    a = msg.arrays[name]
    if a.dtype != np.dtype(dtype):
        raise DecodeError("dtype", f"{msg.message_type}.{name} is {a.dtype}, expected {np.dtype(dtype)}")
    if a.ndim != ndim or (last_dim is not None and a.shape[-1] != last_dim) or (rows is not None and a.shape[0] != rows):
        want = f"{ndim}-D" + (f", last dim {last_dim}" if last_dim is not None else "") + (
            f", {rows} rows" if rows is not None else "")
        raise DecodeError("shape", f"{msg.message_type}.{name} has shape {a.shape}, expected {want}")
    if finite and a.dtype.kind == "f" and not np.isfinite(a).all():
        bad = int(a.size - np.count_nonzero(np.isfinite(a)))
        raise DecodeError("non_finite", f"{msg.message_type}.{name} holds {bad} NaN/inf values")
    return a


def _meta(msg: Message, name: str, kind, finite: bool = False, bound: Optional[float] = None):
    """Metadata field `name` of type `kind` ("garbage" when missing or mistyped); numbers: finite ("non_finite")
    and |value| <= bound ("range") when asked."""
    if name not in msg.meta:
        raise DecodeError("garbage", f"{msg.message_type} metadata lacks {name!r}")
    value = msg.meta[name]
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if float in kinds and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if not isinstance(value, kinds) or (int in kinds and bool not in kinds and isinstance(value, bool)):
        raise DecodeError("garbage", f"{msg.message_type} metadata {name!r} is {type(value).__name__}")
    if finite or bound is not None:
        numbers = [float(v) for v in value] if isinstance(value, list) else [float(value)]
        if not all(math.isfinite(v) for v in numbers):
            raise DecodeError("non_finite", f"{msg.message_type} metadata {name!r} = {_short(value)} is not finite")
        if bound is not None and not all(abs(v) <= bound for v in numbers):
            raise DecodeError("range", f"{msg.message_type} metadata {name!r} = {_short(value)} is beyond "
                                       f"+-{bound:g}")
    return value


def _float_list(msg: Message, name: str, length: int, finite: bool = True,
                bound: Optional[float] = None) -> np.ndarray:
    value = _meta(msg, name, list)
    if len(value) != length or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        raise DecodeError("garbage", f"{msg.message_type} metadata {name!r} must be {length} numbers, got "
                                     f"{_short(value)}")
    numbers = [float(v) for v in value]
    if (finite or bound is not None) and not all(math.isfinite(v) for v in numbers):
        raise DecodeError("non_finite", f"{msg.message_type} metadata {name!r} = {_short(value)} is not finite")
    if bound is not None and not all(abs(v) <= bound for v in numbers):
        raise DecodeError("range", f"{msg.message_type} metadata {name!r} = {_short(value)} is beyond +-{bound:g}")
    return np.asarray(numbers, dtype=float)


def _stamp(msg: Message, name: str, value) -> int:
    if not isinstance(value, int) or isinstance(value, bool):
        raise DecodeError("garbage", f"{msg.message_type} metadata {name!r} = {_short(value)} is not an int")
    if not 0 <= value <= STAMP_MAX_NS:
        raise DecodeError("range", f"{msg.message_type} metadata {name!r} = {value} is not an int64 ns stamp >= 0")
    return value


def rotation_norm_error(q) -> Optional[str]:
    """Why four numbers are no rotation quaternion (their norm outside QUAT_NORM), or None when they are one."""
    norm = math.sqrt(sum(float(v) * float(v) for v in q))
    return None if QUAT_NORM[0] <= norm <= QUAT_NORM[1] else f"norm {norm:.3g}, not a rotation quaternion"


def check_quaternion(msg: Message, name: str, q: np.ndarray) -> np.ndarray:
    if (why := rotation_norm_error(q)) is not None:
        raise DecodeError("range", f"{msg.message_type} {name} {_short(list(q))} has {why}")
    return q


def _pose_meta(pose: EgoPose) -> dict:
    return {"pose_stamp_ns": int(pose.stamp_ns), "translation": [float(v) for v in np.asarray(pose.translation)],
            "rotation": [float(v) for v in np.asarray(pose.rotation)]}


def _pose_from_meta(msg: Message) -> EgoPose:
    return EgoPose(stamp_ns=_stamp(msg, "pose_stamp_ns", _meta(msg, "pose_stamp_ns", int)),
                   translation=_float_list(msg, "translation", 3, bound=MAX_COORD_M),
                   rotation=check_quaternion(msg, "rotation", _float_list(msg, "rotation", 4, bound=QUAT_NORM[1])))


def _optional_int(msg: Message, name: str) -> Optional[int]:
    """An optional index of the metadata (None, or an int64 >= 0)."""
    value = msg.meta.get(name)
    if value is not None and (not isinstance(value, int) or isinstance(value, bool)):
        raise DecodeError("garbage", f"{msg.message_type} metadata {name!r} = {_short(value)} is not an int")
    if value is not None and not 0 <= value <= STAMP_MAX_NS:  # an index (a sample's): what the frame record takes
        raise DecodeError("range", f"{msg.message_type} metadata {name!r} = {_short(value)} is not an int64 >= 0")
    return value


def _sensor_extras(msg: Message) -> None:
    """The fields ingest adds to a sensor message (exposure and ingest instants, sample token, upstream reasons),
    checked where present: sync and the mandatory lane copy them into what they publish."""
    meta = msg.meta
    for name in ("exposure_wall_ns", "ingest_wall_ns"):
        if name in meta:
            _stamp(msg, name, meta[name])
    if "sample_token" in meta and not isinstance(meta["sample_token"], str):
        raise DecodeError("garbage", f"{msg.message_type} metadata 'sample_token' is not a str")
    reasons = meta.get("invalid_inputs")
    if reasons is not None and not (isinstance(reasons, list) and all(isinstance(r, str) for r in reasons)):
        raise DecodeError("garbage", f"{msg.message_type} metadata 'invalid_inputs' is not a list of str")


def _bounded_array(msg: Message, name: str, a: np.ndarray, bound: float, columns=None) -> np.ndarray:
    """An array already checked finite: |values| (of `columns`) <= bound, else "range"."""
    part = a if columns is None else a[..., columns]
    if part.size and not float(np.abs(part).max()) <= bound:
        raise DecodeError("range", f"{msg.message_type}.{name} holds values beyond +-{bound:g}")
    return a


# -------------------------------------------------------------------------------------------- LiDAR sweeps

def encode_lidar_sweep(sweep: LidarSweep, meta: Optional[dict] = None) -> Encoded:
    points = np.asarray(sweep.points)
    if points.ndim != 2 or points.shape[1] != 5:
        raise ValueError(f"LidarSweep.points must be (N, 5), got {points.shape}")
    arrays = {"points": points.astype(np.float32, copy=False)}
    if sweep.point_dt_s is not None:
        dt = np.asarray(sweep.point_dt_s, dtype=np.float32)
        if dt.shape != (points.shape[0],):
            raise ValueError(f"LidarSweep.point_dt_s must be ({points.shape[0]},), got {dt.shape}")
        arrays["point_dt_s"] = dt
    m = dict(meta or {})
    m.update(_pose_meta(sweep.ego_pose), channel=sweep.channel, is_key_frame=bool(sweep.is_key_frame),
             sample_index=sweep.sample_index)
    return encode_message(Message("lidar_sweep", sweep.stamp_ns, sweep.channel, arrays, m))


def decode_lidar_sweep(header, payload) -> LidarSweep:
    msg = decode_message(header, payload, "lidar_sweep")
    points = _bounded_array(msg, "points", _need_array(msg, "points", np.float32, 2, last_dim=5, finite=True),
                            MAX_COORD_M, columns=slice(0, 3))
    _sensor_extras(msg)
    dt = None
    if "point_dt_s" in msg.arrays:
        dt = _need_array(msg, "point_dt_s", np.float32, 1, rows=points.shape[0], finite=True)
    return LidarSweep(channel=_meta(msg, "channel", str), stamp_ns=msg.stamp_ns, points=points,
                      ego_pose=_pose_from_meta(msg), is_key_frame=_meta(msg, "is_key_frame", bool),
                      sample_index=_optional_int(msg, "sample_index"), point_dt_s=dt)


# ------------------------------------------------------------------------------------------- camera frames

def encode_camera_frame(frame: CameraFrame, encoding: str = "raw", jpeg_quality: int = 90,
                        meta: Optional[dict] = None) -> Encoded:
    """`encoding="jpeg"` sends frame.jpeg when the source kept the file, else encodes the image (OpenCV).
    A frame that holds only its JPEG file (image None, as a replay reads it) travels without being decoded."""
    if frame.image is None and frame.jpeg is not None and encoding == "jpeg":
        height, width = jpeg_size(frame.jpeg)
        arrays = {"jpeg": np.frombuffer(frame.jpeg, dtype=np.uint8)}
        m = dict(meta or {})
        m.update(_pose_meta(frame.ego_pose), channel=frame.channel, is_key_frame=bool(frame.is_key_frame),
                 sample_index=frame.sample_index, height=height, width=width)
        return encode_message(Message("camera_frame", frame.stamp_ns, frame.channel, arrays, m, encoding=encoding))
    image = np.asarray(frame.image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"CameraFrame.image must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
    if encoding == "raw":
        arrays = {"image": image}
    elif encoding == "jpeg":
        data = frame.jpeg
        if data is None:
            ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
            if not ok:
                raise ValueError(f"OpenCV could not JPEG-encode the {frame.channel} image")
            data = buf.tobytes()
        arrays = {"jpeg": np.frombuffer(data, dtype=np.uint8)}
    else:
        raise ValueError(f"encoding must be one of {IMAGE_ENCODINGS}, got {encoding!r}")
    if frame.depth is not None:
        depth = np.asarray(frame.depth, dtype=np.float32)
        if depth.shape != image.shape[:2]:
            raise ValueError(f"CameraFrame.depth must be {image.shape[:2]}, got {depth.shape}")
        arrays["depth"] = depth
    m = dict(meta or {})
    m.update(_pose_meta(frame.ego_pose), channel=frame.channel, is_key_frame=bool(frame.is_key_frame),
             sample_index=frame.sample_index, height=int(image.shape[0]), width=int(image.shape[1]))
    return encode_message(Message("camera_frame", frame.stamp_ns, frame.channel, arrays, m, encoding=encoding))


_REDUCED_READ = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
                 8: cv2.IMREAD_REDUCED_COLOR_8}


def jpeg_dimensions(msg: Message, data: np.ndarray, height: Optional[int] = None,
                    width: Optional[int] = None) -> tuple:
    """(height, width) a JPEG's start-of-frame declares, read without decoding; DecodeError("image") when there is
    none, when it differs from the header's (height, width) or when it exceeds MAX_IMAGE_PIXELS — so a hostile
    file declaring 60000 x 60000 pixels is refused before libjpeg allocates anything for it."""
    try:
        h, w = jpeg_size(memoryview(data))
    except (ValueError, struct.error) as err:
        raise DecodeError("image", f"{data.size}-byte JPEG from {msg.frame_id[:40]!r}: {err}") from None
    if height is not None and (h, w) != (height, width):
        raise DecodeError("image", f"JPEG from {msg.frame_id[:40]!r} declares {h}x{w}, the header {height}x{width}")
    if h < 1 or w < 1 or h * w > MAX_IMAGE_PIXELS:
        raise DecodeError("image", f"JPEG from {msg.frame_id[:40]!r} declares {h}x{w} pixels (at most "
                                   f"{MAX_IMAGE_PIXELS})")
    return h, w


def _camera_message(header, payload, channel: Optional[str] = None) -> tuple:
    """A camera frame checked up to (not including) decoding its JPEG: (msg, height, width, image-or-JPEG array,
    pose). `channel`: the topic's camera, which the frame must name."""
    msg = decode_message(header, payload, "camera_frame")
    name = _meta(msg, "channel", str)
    if name != msg.frame_id or (channel is not None and name != channel):
        raise DecodeError("garbage", f"camera frame of {name[:40]!r} (frame id {msg.frame_id[:40]!r}) on the "
                                     f"{channel or name} topic")
    height, width = _meta(msg, "height", int), _meta(msg, "width", int)
    if not (1 <= height <= MAX_IMAGE_SIDE and 1 <= width <= MAX_IMAGE_SIDE):
        raise DecodeError("range", f"camera frame of {height}x{width} pixels (sides 1..{MAX_IMAGE_SIDE})")
    pose = _pose_from_meta(msg)
    _meta(msg, "is_key_frame", bool)
    _optional_int(msg, "sample_index")
    _sensor_extras(msg)
    if msg.encoding == "raw":
        data = _need_array(msg, "image", np.uint8, 3, last_dim=3)
        if data.shape[:2] != (height, width):
            raise DecodeError("shape", f"image is {data.shape[:2]}, header says {(height, width)}")
    else:
        data = _need_array(msg, "jpeg", np.uint8, 1)
        jpeg_dimensions(msg, data, height, width)
    if "depth" in msg.arrays:
        depth = _need_array(msg, "depth", np.float32, 2, finite=True)
        if depth.shape != (height, width):
            raise DecodeError("shape", f"depth is {depth.shape}, image is {(height, width)}")
    return msg, height, width, data, pose


def decode_camera_frame(header, payload, reduce: int = 1) -> CameraFrame:
    """JPEG payloads are decoded to BGR here and the file bytes kept in CameraFrame.jpeg.

    reduce (1, 2, 4, 8) decodes a JPEG straight at 1/reduce scale (libjpeg's DCT scaling: several times cheaper
    than decoding in full and resizing); a raw image is returned as sent. Everything else is checked before the
    JPEG is decoded (its declared size among it)."""
    if reduce not in _REDUCED_READ:
        raise ValueError(f"reduce must be one of {sorted(_REDUCED_READ)}, got {reduce}")
    msg, height, width, data, pose = _camera_message(header, payload)
    jpeg = None
    if msg.encoding == "raw":
        image = data
    else:
        image = cv2.imdecode(data, _REDUCED_READ[reduce])
        if image is None:
            raise DecodeError("image", f"{data.size}-byte JPEG from {msg.frame_id[:40]} does not decode")
        jpeg = data.tobytes()
        expect = (-(-height // reduce), -(-width // reduce))
        if image.shape[:2] != expect:
            raise DecodeError("shape", f"image is {image.shape[:2]}, header says {(height, width)} at 1/{reduce}")
    depth = msg.arrays.get("depth")
    return CameraFrame(channel=msg.frame_id, stamp_ns=msg.stamp_ns, image=image, ego_pose=pose,
                       is_key_frame=msg.meta["is_key_frame"], sample_index=msg.meta.get("sample_index"),
                       depth=depth, jpeg=jpeg)


# ----------------------------------------------------------------------------------------------- ego state

def encode_ego_state(state: EgoState, meta: Optional[dict] = None) -> Encoded:
    m = dict(meta or {})
    m.update(_pose_meta(state.pose), velocity=[float(v) for v in np.asarray(state.velocity)],
             speed=float(state.speed), yaw_rate=float(state.yaw_rate), acceleration=float(state.acceleration))
    return encode_message(Message("ego_state", state.stamp_ns, "global", {}, m))


def decode_ego_state(header, payload) -> EgoState:
    msg = decode_message(header, payload, "ego_state")
    if msg.arrays:
        raise DecodeError("shape", f"ego_state carries no arrays, got {sorted(msg.arrays)}")
    return EgoState(stamp_ns=msg.stamp_ns, pose=_pose_from_meta(msg),
                    velocity=_float_list(msg, "velocity", 3, bound=MAX_SPEED_MPS),
                    speed=_meta(msg, "speed", float, bound=MAX_SPEED_MPS),
                    yaw_rate=_meta(msg, "yaw_rate", float, bound=MAX_SPEED_MPS),
                    acceleration=_meta(msg, "acceleration", float, bound=MAX_SPEED_MPS))


# ------------------------------------------------------------------------------ boxes (truth, detections)

_BOX_ARRAYS = (  # name, dtype, trailing shape, must be finite
    ("box_center", np.float64, (3,), True),
    ("box_size_wlh", np.float64, (3,), True),
    ("box_yaw", np.float64, (), True),
    ("box_velocity", np.float64, (2,), False),  # NaN = unknown velocity (nuScenes convention)
    ("box_num_lidar_pts", np.int32, (), False),
    ("box_visibility", np.float32, (), True),
    ("box_score", np.float32, (), True),
    ("box_track_id", np.int64, (), True),  # the fusion head's track id (Box3D.track_id, >= 0); -1: not tracked
)


def _boxes_to_arrays(boxes: list) -> tuple[dict, dict]:
    n = len(boxes)
    arrays = {name: np.empty((n,) + trail, dtype=dtype) for name, dtype, trail, _ in _BOX_ARRAYS}
    for i, b in enumerate(boxes):
        arrays["box_center"][i] = b.center
        arrays["box_size_wlh"][i] = b.size_wlh
        arrays["box_yaw"][i] = b.yaw
        arrays["box_velocity"][i] = b.velocity
        arrays["box_num_lidar_pts"][i] = b.num_lidar_pts
        arrays["box_visibility"][i] = b.visibility
        arrays["box_score"][i] = b.score
        arrays["box_track_id"][i] = b.track_id
    strings = {"class_name": [b.class_name for b in boxes], "instance_id": [b.instance_id for b in boxes],
               "attribute": [b.attribute for b in boxes]}
    return arrays, strings


def _boxes_from_message(msg: Message) -> list:
    names = _meta(msg, "class_name", list)
    n = len(names)
    cols = {name: _need_array(msg, name, dtype, 1 + len(trail), last_dim=trail[0] if trail else None, rows=n,
                              finite=finite) for name, dtype, trail, finite in _BOX_ARRAYS}
    ids, attrs = _meta(msg, "instance_id", list), _meta(msg, "attribute", list)
    for label, values in (("class_name", names), ("instance_id", ids), ("attribute", attrs)):
        if len(values) != n or not all(isinstance(v, str) for v in values):
            raise DecodeError("shape", f"{msg.message_type} metadata {label!r} must be {n} strings")
    unknown = sorted(set(names) - _CLASS_SET)
    if unknown:
        raise DecodeError("range", f"{msg.message_type} boxes of unknown classes {_short(unknown)}")
    for name in ("box_center", "box_size_wlh"):
        _bounded_array(msg, name, cols[name], MAX_COORD_M)
    if cols["box_track_id"].size and int(cols["box_track_id"].min()) < -1:
        raise DecodeError("range", f"{msg.message_type}.box_track_id holds ids below -1 (-1: not tracked)")
    vel = cols["box_velocity"]
    if vel.size and not np.all(np.isnan(vel) | (np.abs(vel) <= MAX_SPEED_MPS)):  # NaN: unknown; inf is not
        raise DecodeError("range", f"{msg.message_type}.box_velocity holds values beyond +-{MAX_SPEED_MPS:g}")
    return [Box3D(class_name=names[i], center=cols["box_center"][i], size_wlh=cols["box_size_wlh"][i],
                  yaw=float(cols["box_yaw"][i]), velocity=cols["box_velocity"][i], instance_id=ids[i],
                  num_lidar_pts=int(cols["box_num_lidar_pts"][i]), visibility=float(cols["box_visibility"][i]),
                  score=float(cols["box_score"][i]), attribute=attrs[i], track_id=int(cols["box_track_id"][i]))
            for i in range(n)]


def encode_ground_truth(truth: GroundTruth, meta: Optional[dict] = None) -> Encoded:
    arrays, strings = _boxes_to_arrays(truth.boxes)
    m = dict(meta or {})
    m.update(strings, sample_index=truth.sample_index, sample_token=truth.sample_token)
    return encode_message(Message("ground_truth", truth.stamp_ns, "global", arrays, m))


def decode_ground_truth(header, payload) -> GroundTruth:
    msg = decode_message(header, payload, "ground_truth")
    return GroundTruth(stamp_ns=msg.stamp_ns, boxes=_boxes_from_message(msg),
                       sample_index=_optional_int(msg, "sample_index"),
                       sample_token=_meta(msg, "sample_token", str))


@dataclass
class Detections:
    """Boxes a detector produced for the frame stamped `stamp_ns` (the sensor stamp of its LiDAR sweep)."""
    stamp_ns: int
    boxes: list = field(default_factory=list)  # Box3D, score set
    frame_id: str = "global"
    meta: dict = field(default_factory=dict)  # e.g. frame index, mandatory flag, stage timings
    valid: bool = True


def encode_detections(det: Detections) -> Encoded:
    arrays, strings = _boxes_to_arrays(det.boxes)
    m = dict(det.meta)
    m.update(strings)
    return encode_message(Message("detections", det.stamp_ns, det.frame_id, arrays, m, valid=det.valid))


def decode_detections(header, payload) -> Detections:
    msg = decode_message(header, payload, "detections")
    boxes = _boxes_from_message(msg)
    meta = {k: v for k, v in msg.meta.items() if k not in ("class_name", "instance_id", "attribute")}
    return Detections(stamp_ns=msg.stamp_ns, boxes=boxes, frame_id=msg.frame_id, meta=meta, valid=msg.valid)


def boxes_to_arrays(boxes: list) -> tuple[dict, dict]:
    """Box3D list -> (arrays, string metadata) for a message that carries boxes beside other arrays."""
    return _boxes_to_arrays(boxes)


def boxes_from_message(msg: Message) -> list:
    """The Box3D list of a message built with boxes_to_arrays; DecodeError when the columns disagree."""
    return _boxes_from_message(msg)


# ------------------------------------------------------------------------------------------------ codecs

@dataclass(frozen=True)
class Codec:
    encode: Callable  # obj -> Encoded
    decode: Callable  # (header, payload) -> obj


def _generic_codec(message_type: str) -> Codec:
    """Types whose schema their producing service owns (bundle, features, plan, ...): a typed Message."""
    def encode(msg: Message) -> Encoded:
        if not isinstance(msg, Message) or msg.message_type != message_type:
            raise ValueError(f"expected a Message of type {message_type!r}, got {msg!r:.80}")
        return encode_message(msg)

    def decode(header, payload) -> Message:
        return decode_message(header, payload, message_type)
    return Codec(encode, decode)


# payload type (the topic table's `payload` column) -> codec
CODECS: dict[str, Codec] = {
    "lidar_sweep": Codec(encode_lidar_sweep, decode_lidar_sweep),
    "camera_frame": Codec(encode_camera_frame, decode_camera_frame),
    "ego_state": Codec(encode_ego_state, decode_ego_state),
    "ground_truth": Codec(encode_ground_truth, decode_ground_truth),
    "detections": Codec(encode_detections, decode_detections),
}
for _type in ("bundle", "camera_features", "lidar_features", "plan", "criticality", "config", "config_update",
              "calibration", "status"):
    CODECS[_type] = _generic_codec(_type)


def encode(payload_type: str, obj) -> Encoded:
    return _codec(payload_type).encode(obj)


def decode(payload_type: str, header, payload):
    return _codec(payload_type).decode(header, payload)


def _codec(payload_type: str) -> Codec:
    try:
        return CODECS[payload_type]
    except KeyError:
        raise KeyError(f"no codec for payload type {payload_type!r}; known: {sorted(CODECS)}") from None


# ------------------------------------------------------------------------------------- one-blob framing

_BLOB_MAGIC = b"MMBV"
_BLOB_PREFIX = struct.Struct("<4sI")


def pack_blob(encoded: Encoded) -> bytes:
    """header + payload as one self-delimiting blob: b"MMBV", u32 header length, header, payload."""
    return b"".join((_BLOB_PREFIX.pack(_BLOB_MAGIC, len(encoded.header)), encoded.header, encoded.payload))


def unpack_blob(blob: Union[bytes, bytearray, memoryview]) -> tuple[bytes, memoryview]:
    view = memoryview(blob)
    if len(view) < _BLOB_PREFIX.size:
        raise DecodeError("garbage", f"{len(view)}-byte blob is shorter than its prefix")
    magic, header_len = _BLOB_PREFIX.unpack_from(view)
    if magic != _BLOB_MAGIC:
        raise DecodeError("garbage", f"blob starts with {bytes(magic)!r}, not {_BLOB_MAGIC!r}")
    end = _BLOB_PREFIX.size + header_len
    if end > len(view):
        raise DecodeError("garbage", f"blob header length {header_len} runs past its {len(view)} bytes")
    return bytes(view[_BLOB_PREFIX.size:end]), view[end:]


def decode_bundle(header, payload) -> Message:
    """A sync bundle, checked for what both encoders rely on: (N, 5) float32 finite points and the frame's id,
    exposure instant and ego pose. DecodeError otherwise (the subscriber counts and drops it). Its images are the
    camera encoder's to check, one by one (stages.camera.step.bundle_images: a bad one is counted and left out,
    the frame goes on); mmbev.mesh.decoders.decode_bundle checks the rest of the frame record (the plan among it)."""
    msg = decode_message(header, payload, "bundle")
    pts = msg.arrays.get("points")
    if pts is None or pts.ndim != 2 or pts.shape[1] != 5 or pts.dtype != np.float32:
        raise DecodeError("shape", f"bundle points must be (N, 5) float32, got "
                                            f"{None if pts is None else (pts.shape, pts.dtype)}")
    if not np.isfinite(pts).all():
        raise DecodeError("non_finite", "bundle points hold NaN or inf")
    _bounded_array(msg, "points", pts, MAX_COORD_M, columns=slice(0, 3))
    for k in ("frame", "exposure_wall_ns", "t", "q"):
        if k not in msg.meta:
            raise DecodeError("shape", f"bundle metadata lacks {k!r}")
    return msg


def decode_camera_header(header, payload, channel: Optional[str] = None) -> CameraFrame:
    """A camera frame with its header checked and its image kept encoded (sync bundles it; decoding the JPEG is
    the camera encoder's job): everything decode_camera_frame checks but the JPEG's decode itself (its declared
    size is checked). `channel`: the camera of the topic it came on (a frame naming another is refused)."""
    m, _, _, data, pose = _camera_message(header, payload, channel)
    return CameraFrame(m.frame_id, m.stamp_ns, data if m.encoding == "raw" else None, pose,
                       is_key_frame=m.meta["is_key_frame"], sample_index=m.meta.get("sample_index"),
                       jpeg=data if m.encoding == "jpeg" else None)
