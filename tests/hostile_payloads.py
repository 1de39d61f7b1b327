"""Hostile payloads for every input topic: a valid message of the topic (built by the real encoders and the real
coordinator), then one to three mutations — garbage bytes, truncated header or payload, header fields of the wrong
type, wrong shapes and dtypes, sizes off, NaN/inf/huge values, huge declared sizes, deep nesting, another type's
message, metadata fields removed or replaced, nested fields (the plan, stage timings) broken.

`mutate(rng, topic, value=...)` is one payload from a numpy Generator (cheap enough for 10^4 of them; the unit
test lets hypothesis pick the seed, the mutations and one hostile value, the service test draws them seeded).
Imported by tests/unit/transport/test_hostile.py and tests/service/test_hostile_inputs.py (tests/ is on sys.path
for the root conftest)."""
from __future__ import annotations

import functools
import math
import time

import msgpack
import numpy as np

from mmbev.config.schema import load_config
from mmbev.core.sensors import Box3D, CameraFrame, EgoPose, EgoState, GroundTruth, LidarSweep, load_rig, rig_to_dict
from mmbev.transport import messages as m
from mmbev.transport import topics

NS = 1_000_000_000
T0 = 1_533_151_603_547_590_000  # a nuScenes-like sensor stamp

# Every topic of the table that some process reads: subscribed (services, mmbev up) or fetched as a latest value
# (config, calibration, status, criticality by the control plane). That is all of them.
INPUT_TOPICS = tuple(topics.TOPICS)

KINDS = ("garbage", "truncate_header", "truncate_payload", "extend_payload", "header_field", "drop_header_field",
         "stamp", "wrong_type", "layout_dtype", "layout_shape", "layout_entry", "huge_size", "meta", "drop_meta",
         "nested", "values", "dtype_swap", "deep", "empty")

NASTY = [None, True, False, 0, -1, 1, 7, 2 ** 31, 2 ** 53 + 1, 2 ** 63 - 1, 2 ** 63, 2 ** 64 - 1, -2 ** 63,
         0.0, -0.0, 0.5, 1e-320, 1e38, 3.5e38, 1e308, -1e308, math.nan, math.inf, -math.inf, "", "x", "CAM_FRONT",
         "LIDAR_TOP", "car", "\u00e9\u00e9\u00e9", "\x00", b"", b"\x00\xff", [], [math.nan], [1, 2, 3], [0, 0, 0, 0],
         [1.0, 0.0, 0.0, 0.0], [math.inf, 0, 0], ["a"], [[1, 2], [3]], {}, {"a": 1}, {"frame": "x"}, {"": None}]
DTYPES = sorted(m.ALLOWED_DTYPES) + ["|O", "<U4", ">f4", ">i8", "|V8", "<c16", "f4", "float32", "", "<f16", "<M8"]


def pose(stamp=T0):
    return EgoPose(stamp, np.array([411.3, 1180.9, 0.0]), np.array([0.57, -0.0, 0.01, 0.82]))


def boxes():
    return [Box3D("car", np.array([415.0, 1182.0, 0.5]), np.array([1.9, 4.6, 1.7]), 0.3, np.array([1.5, -0.2]),
                  instance_id="abc", num_lidar_pts=42, visibility=0.75, score=0.9, attribute="vehicle.moving"),
            Box3D("pedestrian", np.array([405.0, 1178.0, 0.9]), np.array([0.6, 0.7, 1.8]), -1.2,
                  np.array([np.nan, np.nan]), score=0.6)]


@functools.lru_cache(maxsize=None)
def cfg():
    return load_config(environ={})


@functools.lru_cache(maxsize=None)
def rig():
    return load_rig()


@functools.lru_cache(maxsize=None)
def plans() -> tuple:
    """(an ROI plan, a keyframe plan with its follow-up "then"), as the coordinator makes them."""
    from mmbev.coordinator.coordination import CoordinatorCore
    from mmbev.core.geometry import make_transform
    core = CoordinatorCore(cfg(), rig())
    cars = [Box3D("car", np.array([15.0, 0.0, 0.8]), np.array([1.9, 4.5, 1.6]), 0.0, np.array([8.0, 0.0]),
                  score=0.9), Box3D("pedestrian", np.array([25.0, 8.0, 0.8]), np.array([0.6, 0.7, 1.8]), 0.0,
                                    np.array([0.0, 0.0]), score=0.8)]
    roi = key = None
    for frame in range(40):
        core.update_cache(cars, frame * NS // 20)
        s = core.plan((frame + 1) * NS // 20, make_transform([0, 0, 0], [1, 0, 0, 0]), [8.0, 0, 0], 8.0,
                      source_frame=frame)
        if s.plan.keyframe and "then" in s.meta and key is None:
            key = s.meta
        elif not s.plan.keyframe and not s.plan.full_frame and roi is None:
            roi = s.meta
        if roi is not None and key is not None:
            break
    assert roi is not None and key is not None, "the coordinator made no ROI and keyframe plans"
    return roi, key


def record(frame=3, plan=True) -> dict:
    """A per-frame record as the stages carry it (transport.records.frame_meta)."""
    now = time.time_ns()
    meta = {"frame": frame, "exposure_wall_ns": now, "keyframe": False, "sample_index": None, "sample_token": "tok",
            "t": [411.3, 1180.9, 0.0], "q": [0.57, -0.0, 0.01, 0.82], "sweeps": 3, "resolution": 0.25,
            "cameras": {"CAM_FRONT": T0}, "missing_cameras": ["CAM_BACK"], "stage_s": {"sync": 0.002},
            "bundle_wall_ns": now, "slop_s": 0.05, "walls": {"sync": [now, now, now]}, "inputs_valid": True}
    if plan:
        meta["plan"] = {k: v for k, v in plans()[0].items() if k != "then"}
    return meta


def _jpeg(h=16, w=24) -> np.ndarray:
    import cv2
    img = np.zeros((h, w, 3), np.uint8)
    img[:, : w // 2] = (30, 120, 220)
    return np.frombuffer(cv2.imencode(".jpg", img)[1].tobytes(), np.uint8)


def _msg(t, arrays=None, meta=None, stamp=T0, frame_id="ego") -> m.Encoded:
    return m.encode_message(m.Message(t, stamp, frame_id, dict(arrays or {}), dict(meta or {})))


@functools.lru_cache(maxsize=None)
def samples(topic: str) -> tuple:
    """Valid encoded messages of `topic` (header bytes, payload bytes)."""
    rng = np.random.default_rng(0)
    extra = {"exposure_wall_ns": time.time_ns(), "ingest_wall_ns": time.time_ns(), "sample_token": "tok"}
    out = []
    if topic.startswith("sensor/camera/"):
        ch = topic.rsplit("/", 1)[1]
        img = np.zeros((16, 24, 3), np.uint8)
        out += [m.encode_camera_frame(CameraFrame(ch, T0, img, pose(), sample_index=2), meta=extra),
                m.encode_camera_frame(CameraFrame(ch, T0, img, pose()), encoding="jpeg", meta=extra)]
    elif topic.startswith("sensor/lidar/"):
        pts = rng.normal(size=(24, 5)).astype(np.float32) * 10
        out.append(m.encode_lidar_sweep(LidarSweep("LIDAR_TOP", T0, pts, pose(), True, 3,
                                                   -rng.random(24).astype(np.float32) * 0.05), meta=extra))
    elif topic == "sensor/ego":
        out.append(m.encode_ego_state(EgoState(T0, pose(), np.array([3.0, 0.5, 0.0]), 3.04, 0.1, -0.4), meta=extra))
    elif topic == "truth":
        out.append(m.encode_ground_truth(GroundTruth(T0, boxes(), 2, "tok"), meta=extra))
    elif topic == "bundle":
        pts = rng.normal(size=(32, 5)).astype(np.float32) * 10
        arrays = {"points": pts, "jpeg/CAM_FRONT": _jpeg(), "image/CAM_BACK": np.zeros((9, 16, 3), np.uint8)}
        out.append(_msg("bundle", arrays, record(), frame_id="3"))
    elif topic == "feature/lidar":
        arrays, strings = m.boxes_to_arrays([Box3D("car", np.array([12.0, 1.0, 0.5]), np.array([1.9, 4.6, 1.7]),
                                                   0.1, np.array([np.nan, np.nan]), score=0.7)])
        arrays["occupancy"] = np.zeros((8, 8), np.uint8)
        out.append(_msg("lidar_features", arrays, {**record(), **strings, "lidar_points": 32,
                                                   "lidar_points_kept": 30, "roi_point_fraction": 0.5,
                                                   "detector": "classical"}))
        out.append(_msg("lidar_features", {"bev": rng.normal(size=(4, 8, 8)).astype(np.float16)}, record()))
    elif topic == "feature/camera":
        out.append(_msg("camera_features", {"bev": rng.random((3, 8, 8)).astype(np.float16)},
                        {**record(), "cameras_used": ["CAM_FRONT"], "detector": "classical"}))
    elif topic in ("detections", "detections/mandatory"):
        meta = {k: v for k, v in record().items() if k != "plan"}
        meta.update(output_wall_ns=time.time_ns(), e2e_latency_s=0.3, mandatory_latency_s=0.1, lidar_only=False,
                    plan_id=4, plan_keyframe=False, plan_full_frame=False, lidar_roi_count=2, roi_cameras=["CAM_FRONT"],
                    coasted=0)
        if topic == "detections/mandatory":
            meta.update(lane="mandatory", windows=2, decode_fraction=0.1)
        out.append(m.encode_detections(m.Detections(T0, boxes(), meta=meta)))
    elif topic == "plan":
        out += [_msg("plan", meta=p) for p in plans()]
    elif topic == "criticality":
        out.append(_msg("criticality", meta={"frame": 3, "objects": 2, "mandatory": 1, "min_ttc_s": 2.5,
                                             "mandatory_ids": ["abc"], "ego_speed_mps": 3.0}, frame_id="global"))
    elif topic in ("config", "config/update"):
        meta = {"version": 2, "store": "s1", "config": cfg().model_dump(mode="json"), "actor": "test", "at": 1.0,
                "kind": "patch", "changes": []}
        out.append(_msg("config" if topic == "config" else "config_update", meta=meta, frame_id=""))
    elif topic == "calibration":
        out.append(_msg("calibration", meta={"rig": rig_to_dict(rig())}))
    elif topic.startswith("status/"):
        service = topic.split("/", 1)[1]
        out.append(_msg("status", meta={
            "service": service, "pid": 1234, "version": "0.1", "counters": {"frames": 12, "bad_plan": 1},
            "config": {"version": 2, "store": "s1", "applied": 1, "rejected": {}},
            "inputs": {"bundle": {"received": 20, "skipped": 1, "decode_errors": {"garbage": 2}, "alive": True,
                                  "last_frame": 19}}}, frame_id=service))
    else:
        raise KeyError(topic)
    return tuple((bytes(e.header), bytes(e.payload)) for e in out)


# ------------------------------------------------------------------------------------------------ mutations
def nasty(rng):
    """A hostile msgpack-able value."""
    r = rng.random()
    if r < 0.6:
        return NASTY[rng.integers(len(NASTY))]
    if r < 0.7:
        return int(rng.integers(-2 ** 63, 2 ** 63 - 1))
    if r < 0.8:
        return float(rng.normal() * 10.0 ** rng.integers(-5, 40))
    if r < 0.9:
        return [nasty(rng) for _ in range(rng.integers(0, 6))]
    return {str(rng.integers(100)): nasty(rng) for _ in range(rng.integers(0, 4))}


def _walk(rng, value, depth=0):
    """A random container inside `value` and one of its keys/indices (None when there is none)."""
    if isinstance(value, dict) and value:
        k = list(value)[rng.integers(len(value))]
    elif isinstance(value, list) and value:
        k = int(rng.integers(len(value)))
    else:
        return None
    inner = value[k]
    if isinstance(inner, (dict, list)) and inner and depth < 6 and rng.random() < 0.6:
        deeper = _walk(rng, inner, depth + 1)
        if deeper is not None:
            return deeper
    return value, k


def _float_entries(h):
    out, offset = [], 0
    try:
        for name, dtype, shape in h.get("a", []):
            dt = np.dtype(dtype)
            count = math.prod(shape) if shape else 1
            if dt.kind == "f" and count:
                out.append((offset, dt, count))
            offset += count * dt.itemsize
    except (TypeError, ValueError):  # a layout an earlier mutation broke
        return []
    return out


def _apply(rng, topic, kind, h, payload, value):
    """One mutation of (header dict, payload bytearray); returns (header dict or raw bytes, payload)."""
    meta = h.get("m") if isinstance(h.get("m"), dict) else None
    if kind == "garbage":
        return bytes(rng.integers(0, 256, rng.integers(0, 300), dtype=np.uint8)), \
            bytearray(rng.integers(0, 256, rng.integers(0, 300), dtype=np.uint8))
    if kind == "truncate_header":
        raw = msgpack.packb(h, use_bin_type=True)
        return raw[: rng.integers(0, max(len(raw), 1))], payload
    if kind == "truncate_payload":
        return h, payload[: rng.integers(0, max(len(payload), 1))]
    if kind == "extend_payload":
        return h, payload + bytes(rng.integers(0, 256, rng.integers(1, 64), dtype=np.uint8))
    if kind == "header_field":
        h[str(rng.choice(["v", "t", "s", "p", "f", "e", "ok", "a", "m"]))] = value
    elif kind == "drop_header_field":
        h.pop(str(rng.choice(["v", "t", "s", "p", "f", "e", "ok", "a", "m"])), None)
    elif kind == "stamp":
        h[str(rng.choice(["s", "p"]))] = int(rng.choice([-1, -2 ** 63, 2 ** 63, 2 ** 64 - 1]))
        if meta is not None and "pose_stamp_ns" in meta and rng.random() < 0.5:
            meta["pose_stamp_ns"] = int(rng.choice([-5, 2 ** 64 - 1]))
    elif kind == "wrong_type":
        other = INPUT_TOPICS[rng.integers(len(INPUT_TOPICS))]
        if rng.random() < 0.5:
            oh, op = samples(other)[0]
            return oh, bytearray(op)
        h["t"] = value if isinstance(value, str) and rng.random() < 0.3 else msgpack.unpackb(samples(other)[0][0])["t"]
    elif kind in ("layout_dtype", "layout_shape", "huge_size", "dtype_swap") and h.get("a"):
        entry = h["a"][rng.integers(len(h["a"]))]
        if kind == "layout_dtype":
            entry[1] = str(rng.choice(DTYPES))
        elif kind == "layout_shape":
            shape = list(entry[2])
            choice = rng.integers(6)
            if choice == 0 and shape:
                shape[rng.integers(len(shape))] += int(rng.choice([-1, 1]))
            elif choice == 1:
                shape = shape[::-1] if len(shape) > 1 else shape + [1]
            elif choice == 2:
                shape = shape[:-1]
            elif choice == 3:
                shape = [int(rng.choice([2 ** 32, 2 ** 62, 2 ** 63 - 1, 2 ** 64 - 1])), 0]
            elif choice == 4:
                shape = [value] if value is not None else [-1]
            else:
                shape = [1] * int(rng.integers(33, 40))
            entry[2] = shape
        elif kind == "huge_size":
            # a shape whose product is way past the payload: 10^12 elements, 2^32 x 2^32 (int64 wrap to 0), or one
            # element more than the bytes present
            entry[2] = [[10 ** 12], [2 ** 32, 2 ** 32], [2 ** 40, 2 ** 30], [2 ** 62, 4],
                        [math.prod(entry[2] or [1]) + 1]][rng.integers(5)]
        else:  # same shape, another dtype (the payload no longer matches, or the dtype is not the type's)
            entry[1] = str(rng.choice(["<f8", "<f2", "<i4", "|u1", "<u2", "<i8"]))
    elif kind == "layout_entry" and isinstance(h.get("a"), list):
        choice = rng.integers(4)
        if choice == 0 and h["a"]:
            h["a"].pop(rng.integers(len(h["a"])))
        elif choice == 1 and h["a"]:
            h["a"].append(list(h["a"][0]))
        elif choice == 2:
            h["a"].append([str(value) if not isinstance(value, str) else value, "|u1", [0]])
        else:
            h["a"] = [value]
    elif kind == "meta" and meta is not None:
        keys = list(meta) + ["frame", "t", "q", "plan", "exposure_wall_ns", "stage_s", "walls", "cameras",
                             "class_name", "height", "width", "rotation", "translation", "rig", "config",
                             "version", "counters", "inputs", "plan_id", "source_frame", "target_t", "lidar_rois"]
        meta[str(rng.choice(keys))] = value
    elif kind == "drop_meta" and meta:
        meta.pop(list(meta)[rng.integers(len(meta))])
    elif kind == "nested" and meta:
        spot = _walk(rng, meta)
        if spot is not None:
            container, k = spot
            if isinstance(container, dict) and rng.random() < 0.2:
                container.pop(k)
            else:
                container[k] = value
    elif kind == "values":
        entries = _float_entries(h) if isinstance(h.get("a"), list) else []
        if entries:
            offset, dt, count = entries[rng.integers(len(entries))]
            view = np.frombuffer(payload, dtype=dt, count=count, offset=offset)
            bad = np.array([np.nan, np.inf, -np.inf, np.finfo(dt).max, -np.finfo(dt).max, 1e30], dtype=np.float64)
            with np.errstate(over="ignore"):
                view[rng.integers(count, size=rng.integers(1, 4))] = bad[rng.integers(len(bad))].astype(dt)
    elif kind == "deep":
        v = None
        for _ in range(int(rng.choice([40, 200, 999, 1020]))):
            v = [v]
        (meta if meta is not None else h)[str(rng.choice(["plan", "x", "stage_s"]))] = v
    elif kind == "empty":
        return b"" if rng.random() < 0.5 else msgpack.packb({}), bytearray()
    return h, payload


def mutate(rng, topic: str, value=None, kinds=None) -> tuple:
    """One hostile (header, payload) for `topic`: a valid sample and 1-3 mutations (kinds: which, else drawn)."""
    choices = samples(topic)
    header, payload = choices[rng.integers(len(choices))]
    h, payload = msgpack.unpackb(header, raw=False), bytearray(payload)
    for kind in kinds or [KINDS[i] for i in rng.integers(len(KINDS), size=rng.integers(1, 4))]:
        if not isinstance(h, dict):  # already raw bytes (garbage, truncated): mutate no further
            break
        try:
            h, payload = _apply(rng, topic, kind, h, payload, value if value is not None else nasty(rng))
        except (TypeError, ValueError, KeyError, IndexError, AttributeError, OverflowError, RecursionError):
            pass  # a mutation that does not apply to what earlier ones left: the payload stays as it was
    if isinstance(h, dict):
        try:
            h = msgpack.packb(h, use_bin_type=True)
        except (ValueError, TypeError, OverflowError):  # e.g. 1020 levels deep: the packer refuses; send it raw
            h = b"\x91" * 1020 + b"\xc0"
    return bytes(h), bytes(payload)
