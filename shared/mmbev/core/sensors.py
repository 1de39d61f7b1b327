"""Sensor data types shared by every source (synthetic world, nuScenes replay) and every consumer.

Stamps are integer nanoseconds (nuScenes stores microseconds; readers multiply by 1000). Boxes live in the global
frame unless a function says otherwise. A source yields a time-ordered stream of these messages.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Union

import numpy as np
import yaml

from mmbev.core.geometry import invert_transform, make_transform

CAMERAS: tuple[str, ...] = (
    "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT",
)
LIDAR = "LIDAR_TOP"

def _config_dir() -> Path:
    """The shipped configs: package data (mmbev/configs, which links to the repository's configs/ in a checkout),
    found through importlib.resources, so an installed package finds them wherever it runs."""
    from importlib.resources import files
    return Path(str(files("mmbev") / "configs"))


CONFIG_DIR = _config_dir()
DEFAULT_RIG = CONFIG_DIR / "sensors" / "nuscenes_rig.yaml"


@dataclass(frozen=True)
class SensorCalib:
    channel: str
    modality: str  # "camera" | "lidar"
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]  # sensor -> ego, (w, x, y, z)
    intrinsic: Optional[np.ndarray] = None  # 3x3 for cameras
    width: int = 0
    height: int = 0

    @property
    def sensor_to_ego(self) -> np.ndarray:
        return make_transform(self.translation, self.rotation)

    @property
    def ego_to_sensor(self) -> np.ndarray:
        return invert_transform(self.sensor_to_ego)


@dataclass(frozen=True)
class Rig:
    sensors: dict  # channel -> SensorCalib
    vehicle: str = "n015"

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(c for c in CAMERAS if c in self.sensors)

    def __getitem__(self, channel: str) -> SensorCalib:
        return self.sensors[channel]


def load_rig(path: Union[str, Path, None] = None) -> Rig:
    return rig_from_dict(yaml.safe_load(Path(path or DEFAULT_RIG).read_text()))


@dataclass
class EgoPose:
    stamp_ns: int
    translation: np.ndarray  # (3,) global
    rotation: np.ndarray  # (4,) ego -> global, (w, x, y, z)

    @property
    def ego_to_global(self) -> np.ndarray:
        return make_transform(self.translation, self.rotation)

    @property
    def global_to_ego(self) -> np.ndarray:
        return invert_transform(self.ego_to_global)


@dataclass
class EgoState:
    """Ego / CAN message (>= 50 Hz): pose plus motion."""
    stamp_ns: int
    pose: EgoPose
    velocity: np.ndarray  # (3,) m/s, global frame
    speed: float  # m/s along the heading
    yaw_rate: float  # rad/s
    acceleration: float  # m/s^2 along the heading


@dataclass
class Box3D:
    class_name: str
    center: np.ndarray  # (3,) geometric centre
    size_wlh: np.ndarray  # (3,)
    yaw: float
    velocity: np.ndarray  # (2,) m/s (vx, vy) in the same frame as center; NaN when unknown
    instance_id: str = ""
    num_lidar_pts: int = -1  # -1: not computed
    visibility: float = 1.0  # fraction of the object visible, 0..1
    score: float = 1.0
    attribute: str = ""
    track_id: int = -1  # the fusion head's track (mmbev.stages.fusion.tracking); -1: none (ground truth, untracked)


@dataclass
class LidarSweep:
    channel: str
    stamp_ns: int  # end of the sweep, as nuScenes stamps it
    points: np.ndarray  # (N, 5) float32: x, y, z, intensity, ring, in the sensor frame
    ego_pose: EgoPose  # at stamp_ns
    is_key_frame: bool = False
    sample_index: Optional[int] = None  # keyframe index within the scene
    point_dt_s: Optional[np.ndarray] = None  # (N,) float32, firing time minus stamp (<= 0), when the source knows it


@dataclass
class CameraFrame:
    channel: str
    stamp_ns: int  # exposure time
    image: np.ndarray  # (H, W, 3) uint8 BGR
    ego_pose: EgoPose
    is_key_frame: bool = False
    sample_index: Optional[int] = None
    depth: Optional[np.ndarray] = None  # (H, W) float32 metres along the optical axis, 0 = sky / none
    jpeg: Optional[bytes] = None  # the encoded file when the source read one from disk


@dataclass
class GroundTruth:
    """Ground truth boxes (global frame) at a LiDAR sweep; sample_index set on keyframes."""
    stamp_ns: int
    boxes: list = field(default_factory=list)
    sample_index: Optional[int] = None
    sample_token: str = ""


SensorMessage = Union[LidarSweep, CameraFrame, EgoState, GroundTruth]


def rig_to_dict(rig: Rig) -> dict:
    """Plain-data form of a rig (msgpack / JSON / YAML), the inverse of rig_from_dict."""
    sensors = {}
    for ch, s in rig.sensors.items():
        d = {"modality": s.modality, "translation": list(s.translation), "rotation": list(s.rotation)}
        if s.intrinsic is not None:
            d.update(camera_intrinsic=np.asarray(s.intrinsic).tolist(), width=s.width, height=s.height)
        sensors[ch] = d
    return {"vehicle": rig.vehicle, "sensors": sensors}


def rig_from_dict(data: dict) -> Rig:
    try:
        sensors = {}
        for channel, s in data["sensors"].items():
            k = s.get("camera_intrinsic")
            sensors[channel] = SensorCalib(
                channel=channel, modality=s["modality"],
                translation=tuple(float(v) for v in s["translation"]),
                rotation=tuple(float(v) for v in s["rotation"]),
                intrinsic=np.asarray(k, dtype=float) if k else None,
                width=int(s.get("width", 0)), height=int(s.get("height", 0)))
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise ValueError(f"malformed rig description: {e!r}") from e
    if LIDAR not in sensors:
        raise ValueError(f"rig has no {LIDAR}")
    return Rig(sensors=sensors, vehicle=str(data.get("vehicle", "")))


def shifted(msg: SensorMessage, offset_ns: int) -> SensorMessage:
    """The same message `offset_ns` later: its stamp and the stamp of the ego pose it carries (a replay's next
    loop). Data and sample indices are unchanged."""
    from dataclasses import replace
    if offset_ns == 0:
        return msg
    if isinstance(msg, (LidarSweep, CameraFrame)):
        return replace(msg, stamp_ns=msg.stamp_ns + offset_ns,
                       ego_pose=replace(msg.ego_pose, stamp_ns=msg.ego_pose.stamp_ns + offset_ns))
    if isinstance(msg, EgoState):
        return replace(msg, stamp_ns=msg.stamp_ns + offset_ns,
                       pose=replace(msg.pose, stamp_ns=msg.pose.stamp_ns + offset_ns))
    return replace(msg, stamp_ns=msg.stamp_ns + offset_ns)


def jpeg_size(data: Union[bytes, bytearray, memoryview]) -> tuple[int, int]:
    """(height, width) from a JPEG's start-of-frame marker, without decoding the image."""
    b = bytes(data[:65536]) if not isinstance(data, bytes) else data
    if b[:2] != b"\xff\xd8":
        raise ValueError("not a JPEG (no SOI marker)")
    i = 2
    while i + 9 < len(b):
        if b[i] != 0xFF:
            i += 1
            continue
        marker = b[i + 1]
        if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
            return struct.unpack(">HH", b[i + 5:i + 9])
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7 or marker == 0xFF:
            i += 2 if marker != 0xFF else 1
            continue
        i += 2 + struct.unpack(">H", b[i + 2:i + 4])[0]
    raise ValueError("JPEG has no start-of-frame marker")
