"""Replay a nuScenes-format dataset (real v1.0-mini / trainval, or an mmbev export) as a time-ordered message stream.

No devkit: the JSON tables are parsed here, each on first use, and sensor files are read only when their message is
yielded. Radar channels are skipped (the project uses LiDAR and cameras only).

Ground-truth velocity: from `<dataroot>/velocities.json` ({sample_annotation_token: [vx, vy] | null}) when present,
else from the prev/next annotations exactly as nuscenes-devkit's NuScenes.box_velocity computes it.
Ego motion: least-squares slope of the scene's ego poses within a time window (poses of different sensors are taken
at different stamps, so neighbouring poses are close in time; a window fit is robust to that).
"""
from __future__ import annotations

import json
import warnings
from functools import cached_property
from pathlib import Path
from typing import Iterator, Optional, Union

import cv2
import numpy as np

from mmbev.core import classes
from mmbev.core.geometry import quat_to_yaw
from mmbev.core.sensors import (Box3D, CameraFrame, EgoPose, EgoState, GroundTruth, LidarSweep, Rig, SensorCalib,
                       SensorMessage)
from mmbev.nuscenes_io.taxonomy import VISIBILITY_FRACTION

# Half-width (s) of the window of ego poses an EgoState's velocity and yaw rate are fitted over.
EGO_STATE_HALF_WINDOW_S = 0.25
# Half-width (s) of the window ego_velocity(sample) fits over (covers the six cameras' own poses around a sample).
SAMPLE_VELOCITY_HALF_WINDOW_S = 0.6
# The devkit's box_velocity max_time_diff (doubled for a centred difference).
BOX_VELOCITY_MAX_DT_S = 1.5
_MODALITIES = ("camera", "lidar")


class DatasetError(ValueError):
    """A nuScenes-format dataset that is missing something or is inconsistent (the message says what)."""


def _fit_slope(times: np.ndarray, values: np.ndarray, t0: float, half_window: float) -> np.ndarray:
    """Least-squares slope d(values)/dt over samples within t0 +- half_window (at least the two nearest). times:
    ascending (the scene's ego track): the window is found by bisection, not a pass over the whole scene — ingest
    fits four slopes per 50 Hz ego message, which scanning the track made ~10% of a core."""
    if len(times) < 2:
        return np.zeros(values.shape[1:])
    lo = int(np.searchsorted(times, t0 - half_window, side="left"))
    hi = int(np.searchsorted(times, t0 + half_window, side="right"))
    if hi - lo >= 2:
        t = times[lo:hi] - t0
        v = values[lo:hi]
    else:
        inside = np.zeros(len(times), dtype=bool)
        inside[np.argsort(np.abs(times - t0), kind="stable")[:2]] = True
        t = times[inside] - t0
        v = values[inside]
    tc = t - t.mean()
    denom = float(tc @ tc)
    if denom == 0.0:
        return np.zeros(values.shape[1:])
    return tc @ (v - v.mean(axis=0)) / denom


class NuScenesReader:
    """A nuScenes-format dataset on disk: rig, scenes, samples, ground truth and a replay stream."""

    def __init__(self, dataroot: Union[str, Path], version: Optional[str] = None, strict: bool = True):
        self.dataroot = Path(dataroot)
        if not self.dataroot.is_dir():
            raise DatasetError(f"dataset folder {self.dataroot} does not exist")
        self.version = version or self._detect_version()
        self.table_dir = self.dataroot / self.version
        if not (self.table_dir / "sample.json").is_file():
            raise DatasetError(f"{self.table_dir} holds no nuScenes tables (sample.json missing)")
        self.strict = strict
        self.skipped_missing_files = 0

    def _detect_version(self) -> str:
        found = sorted(p.name for p in self.dataroot.iterdir() if (p / "sample.json").is_file())
        if not found:
            raise DatasetError(f"no nuScenes version folder (one holding sample.json) in {self.dataroot}")
        if len(found) > 1:
            raise DatasetError(f"several nuScenes versions in {self.dataroot}: {found}; pass version=")
        return found[0]

    # ---------------------------------------------------------------- tables (each parsed on first use)
    def _table(self, name: str) -> list:
        path = self.table_dir / f"{name}.json"
        if not path.is_file():
            raise DatasetError(f"table {path} is missing")
        with open(path) as f:
            return json.load(f)

    def _by_token(self, name: str) -> dict:
        return {row["token"]: row for row in self._table(name)}

    @cached_property
    def _sensor(self) -> dict:
        return self._by_token("sensor")

    @cached_property
    def _calibrated_sensor(self) -> dict:
        return self._by_token("calibrated_sensor")

    @cached_property
    def _ego_pose(self) -> dict:
        return self._by_token("ego_pose")

    @cached_property
    def _sample(self) -> dict:
        return self._by_token("sample")

    @cached_property
    def _scene(self) -> dict:
        return self._by_token("scene")

    @cached_property
    def _log(self) -> dict:
        return self._by_token("log")

    @cached_property
    def _sample_annotation(self) -> dict:
        return self._by_token("sample_annotation")

    @cached_property
    def _instance(self) -> dict:
        return self._by_token("instance")

    @cached_property
    def _category(self) -> dict:
        return self._by_token("category")

    @cached_property
    def _attribute(self) -> dict:
        return self._by_token("attribute")

    @cached_property
    def _sample_data(self) -> list:
        """sample_data rows of camera and LiDAR channels, each with 'channel' and 'modality' added."""
        rows = []
        for row in self._table("sample_data"):
            cs = self._calibrated_sensor.get(row["calibrated_sensor_token"])
            if cs is None:
                raise DatasetError(f"sample_data {row['token']} names unknown calibrated_sensor "
                                   f"{row['calibrated_sensor_token']}")
            sensor = self._sensor[cs["sensor_token"]]
            if sensor["modality"] not in _MODALITIES:
                continue
            rows.append(dict(row, channel=sensor["channel"], modality=sensor["modality"]))
        return rows

    @cached_property
    def _sample_data_by_token(self) -> dict:
        return {row["token"]: row for row in self._sample_data}

    @cached_property
    def _scene_of_sample(self) -> dict:
        return {tok: s["scene_token"] for tok, s in self._sample.items()}

    @cached_property
    def _scene_by_name(self) -> dict:
        return {s["name"]: s for s in self._scene.values()}

    @cached_property
    def _sample_order(self) -> dict:
        """scene token -> sample tokens in order (following next from first_sample_token)."""
        order = {}
        for scene in self._scene.values():
            tokens, tok = [], scene["first_sample_token"]
            while tok:
                if tok not in self._sample:
                    raise DatasetError(f"scene {scene['name']} links to unknown sample {tok}")
                tokens.append(tok)
                tok = self._sample[tok]["next"]
                if len(tokens) > len(self._sample):
                    raise DatasetError(f"scene {scene['name']}: sample next-chain loops")
            order[scene["token"]] = tokens
        return order

    @cached_property
    def _sample_index(self) -> dict:
        return {tok: i for toks in self._sample_order.values() for i, tok in enumerate(toks)}

    @cached_property
    def _annotations_of_sample(self) -> dict:
        out: dict = {}
        for ann in self._sample_annotation.values():
            out.setdefault(ann["sample_token"], []).append(ann)
        return out

    @cached_property
    def _keyframes_of_sample(self) -> dict:
        """sample token -> {channel: sample_data row} of its keyframes."""
        out: dict = {}
        for row in self._sample_data:
            if row["is_key_frame"]:
                out.setdefault(row["sample_token"], {})[row["channel"]] = row
        return out

    @cached_property
    def _rows_of_scene(self) -> dict:
        """scene token -> its camera/LiDAR sample_data rows in (timestamp, channel) order."""
        out: dict = {}
        for row in self._sample_data:
            out.setdefault(self._scene_of_sample.get(row["sample_token"]), []).append(row)
        for rows in out.values():
            rows.sort(key=lambda r: (r["timestamp"], r["channel"]))
        return out

    @cached_property
    def _sidecar_velocities(self) -> Optional[dict]:
        path = self.dataroot / "velocities.json"
        if not path.is_file():
            return None
        with open(path) as f:
            return json.load(f)

    @cached_property
    def _scene_ego_track(self) -> dict:
        """scene token -> (times_s, translations (N,3), unwrapped yaws (N,)) of its distinct ego poses."""
        tracks = {}
        for scene, rows in self._rows_of_scene.items():
            poses = {row["ego_pose_token"]: self._ego_pose[row["ego_pose_token"]] for row in rows}
            ordered = sorted(poses.values(), key=lambda p: p["timestamp"])
            times = np.array([p["timestamp"] * 1e-6 for p in ordered])
            trans = np.array([p["translation"] for p in ordered], dtype=float).reshape(-1, 3)
            yaws = np.unwrap([quat_to_yaw(p["rotation"]) for p in ordered]) if ordered else np.zeros(0)
            tracks[scene] = (times, trans, np.asarray(yaws, dtype=float))
        return tracks

    # ---------------------------------------------------------------- public API
    @property
    def scenes(self) -> list[str]:
        return [s["name"] for s in self._scene.values()]

    def _scene_token(self, scene: str) -> str:
        if scene not in self._scene_by_name:
            raise DatasetError(f"no scene named {scene!r} in {self.table_dir} (have {self.scenes})")
        return self._scene_by_name[scene]["token"]

    def rig_of(self, scene: Optional[str] = None) -> Rig:
        """The camera + LiDAR calibration used in a scene (default: the first scene)."""
        scene_token = self._scene_token(scene) if scene else next(iter(self._scene))
        calibs: dict = {}
        for row in self._rows_of_scene.get(scene_token, []):
            if row["channel"] in calibs:
                continue
            cs = self._calibrated_sensor[row["calibrated_sensor_token"]]
            k = cs.get("camera_intrinsic") or None
            calibs[row["channel"]] = SensorCalib(
                channel=row["channel"], modality=row["modality"],
                translation=tuple(float(v) for v in cs["translation"]),
                rotation=tuple(float(v) for v in cs["rotation"]),
                intrinsic=np.asarray(k, dtype=float) if k else None,
                width=int(row.get("width") or 0), height=int(row.get("height") or 0))
        log = self._log.get(self._scene[scene_token]["log_token"], {})
        return Rig(sensors=calibs, vehicle=log.get("vehicle", ""))

    @property
    def rig(self) -> Rig:
        return self.rig_of(None)

    def sample_tokens(self, scene: Optional[str] = None) -> list[str]:
        if scene is not None:
            return list(self._sample_order[self._scene_token(scene)])
        return [tok for s in self._scene.values() for tok in self._sample_order[s["token"]]]

    def _get_sample(self, sample_token: str) -> dict:
        if sample_token not in self._sample:
            raise DatasetError(f"no sample {sample_token} in {self.table_dir}")
        return self._sample[sample_token]

    def _pose(self, ego_pose_token: str) -> EgoPose:
        p = self._ego_pose.get(ego_pose_token)
        if p is None:
            raise DatasetError(f"unknown ego_pose {ego_pose_token}")
        return EgoPose(stamp_ns=int(p["timestamp"]) * 1000, translation=np.asarray(p["translation"], dtype=float),
                       rotation=np.asarray(p["rotation"], dtype=float))

    def ego_pose_at(self, sample_token: str) -> EgoPose:
        """The ego pose of the sample's LIDAR_TOP keyframe."""
        self._get_sample(sample_token)
        row = self._keyframes_of_sample.get(sample_token, {}).get("LIDAR_TOP")
        if row is None:
            raise DatasetError(f"sample {sample_token} has no LIDAR_TOP keyframe")
        return self._pose(row["ego_pose_token"])

    def ego_velocity(self, sample_token: str) -> np.ndarray:
        """(3,) global ego velocity (m/s): least-squares fit over the scene's ego poses within +-0.6 s of the sample."""
        sample = self._get_sample(sample_token)
        times, trans, _ = self._scene_ego_track[sample["scene_token"]]
        return _fit_slope(times, trans, sample["timestamp"] * 1e-6, SAMPLE_VELOCITY_HALF_WINDOW_S)

    def ego_state(self, sample_token: str) -> EgoState:
        """The EgoState (pose, velocity, speed, yaw rate) at the sample's LIDAR_TOP keyframe, as the stream emits it."""
        pose = self.ego_pose_at(sample_token)
        times, trans, yaws = self._scene_ego_track[self._get_sample(sample_token)["scene_token"]]
        return self._ego_state(pose, times, trans, yaws)

    def _box_velocity(self, ann: dict) -> np.ndarray:
        sidecar = self._sidecar_velocities
        if sidecar is not None and ann["token"] in sidecar:
            v = sidecar[ann["token"]]
            return np.array([np.nan, np.nan]) if v is None else np.asarray(v[:2], dtype=float)
        # As nuscenes-devkit NuScenes.box_velocity: centred difference over prev/next, one-sided at the ends.
        has_prev, has_next = bool(ann["prev"]), bool(ann["next"])
        if not has_prev and not has_next:
            return np.array([np.nan, np.nan])
        first = self._sample_annotation[ann["prev"]] if has_prev else ann
        last = self._sample_annotation[ann["next"]] if has_next else ann
        dt = 1e-6 * (self._sample[last["sample_token"]]["timestamp"] - self._sample[first["sample_token"]]["timestamp"])
        max_dt = BOX_VELOCITY_MAX_DT_S * (2 if has_prev and has_next else 1)
        if dt > max_dt or dt <= 0:
            return np.array([np.nan, np.nan])
        return (np.asarray(last["translation"][:2], dtype=float) - np.asarray(first["translation"][:2])) / dt

    def ground_truth(self, sample_token: str) -> GroundTruth:
        """The sample's detection-class boxes (global frame); stamp = the sample timestamp."""
        sample = self._get_sample(sample_token)
        boxes = []
        for ann in self._annotations_of_sample.get(sample_token, []):
            inst = self._instance[ann["instance_token"]]
            name = classes.detection_class(self._category[inst["category_token"]]["name"])
            if name is None:
                continue
            attrs = ann.get("attribute_tokens") or []
            boxes.append(Box3D(
                class_name=name, center=np.asarray(ann["translation"], dtype=float),
                size_wlh=np.asarray(ann["size"], dtype=float), yaw=quat_to_yaw(ann["rotation"]),
                velocity=self._box_velocity(ann), instance_id=ann["instance_token"],
                num_lidar_pts=int(ann.get("num_lidar_pts", -1)),
                visibility=VISIBILITY_FRACTION.get(str(ann.get("visibility_token", "")), 1.0),
                attribute=self._attribute[attrs[0]]["name"] if attrs else ""))
        return GroundTruth(stamp_ns=int(sample["timestamp"]) * 1000, boxes=boxes,
                           sample_index=self._sample_index.get(sample_token), sample_token=sample_token)

    def _read_file(self, row: dict) -> Optional[bytes]:
        path = self.dataroot / row["filename"]
        try:
            return path.read_bytes()
        except FileNotFoundError:
            if self.strict:
                raise DatasetError(f"sensor file {path} (sample_data {row['token']}) is missing") from None
            self.skipped_missing_files += 1
            warnings.warn(f"skipping missing sensor file {path} ({self.skipped_missing_files} skipped so far)")
            return None

    def stream(self, scene: Optional[str] = None, cameras: bool = True,
               decode_images: bool = True) -> Iterator[SensorMessage]:
        """Time-ordered messages of a scene (default: all scenes, one after the other).

        Per sample_data (keyframes and sweeps), in timestamp order: an EgoState when its ego pose is new, then the
        LidarSweep or CameraFrame (with its own ego pose); after each keyframe LIDAR_TOP sweep, the sample's
        GroundTruth. With decode_images=False a CameraFrame's image is None and only .jpeg is set.
        """
        scene_names = [scene] if scene is not None else self.scenes
        for name in scene_names:
            yield from self._stream_scene(self._scene_token(name), cameras, decode_images)

    def keyframe_rows(self, sample_token: str) -> dict:
        """{channel: sample_data row} of the sample's camera and LiDAR keyframes."""
        self._get_sample(sample_token)
        return dict(self._keyframes_of_sample.get(sample_token, {}))

    def read_sample_data(self, row: dict, decode_images: bool = True) -> Optional[SensorMessage]:
        """The LidarSweep or CameraFrame of one sample_data row (None: its file is missing and strict=False)."""
        data = self._read_file(row)
        if data is None:
            return None
        pose = self._pose(row["ego_pose_token"])
        key = bool(row["is_key_frame"])
        index = self._sample_index.get(row["sample_token"]) if key else None
        stamp_ns = int(row["timestamp"]) * 1000
        if row["modality"] == "lidar":
            if len(data) % 20:
                raise DatasetError(f"{self.dataroot / row['filename']}: {len(data)} bytes is not N x 5 float32")
            points = np.frombuffer(data, dtype=np.float32).reshape(-1, 5)
            return LidarSweep(channel=row["channel"], stamp_ns=stamp_ns, points=points, ego_pose=pose,
                              is_key_frame=key, sample_index=index)
        image = None
        if decode_images:
            image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            if image is None:
                raise DatasetError(f"{self.dataroot / row['filename']} is not a decodable image")
        return CameraFrame(channel=row["channel"], stamp_ns=stamp_ns, image=image, ego_pose=pose,
                           is_key_frame=key, sample_index=index, jpeg=data)

    def lidar_history(self, sample_token: str, n_sweeps: int, channel: str = "LIDAR_TOP") -> list:
        """The sample's keyframe sweep and up to n_sweeps - 1 sweeps before it (the sample_data prev chain, sweeps
        and earlier keyframes alike, within the scene), oldest first. A dataset without a sweeps/<channel> folder
        (keyframes only) gives the keyframe alone; a sweep row whose file is missing in one that has it is an
        error (strict) or ends the history there (strict=False)."""
        if n_sweeps < 1:
            raise ValueError("n_sweeps must be >= 1")
        row = self.keyframe_rows(sample_token).get(channel)
        if row is None:
            raise DatasetError(f"sample {sample_token} has no {channel} keyframe")
        limit = n_sweeps if (self.dataroot / "sweeps" / channel).is_dir() else 1
        out = []
        while row is not None and len(out) < limit:
            sweep = self.read_sample_data(row)
            if sweep is None:
                break
            out.append(sweep)
            prev = row.get("prev") or ""
            row = self._sample_data_by_token.get(prev) if prev else None
            if prev and row is None:
                raise DatasetError(f"sample_data {out[-1].channel} row links to unknown prev {prev}")
        return out[::-1]

    def _stream_scene(self, scene_token: str, cameras: bool, decode_images: bool) -> Iterator[SensorMessage]:
        rows = [r for r in self._rows_of_scene.get(scene_token, []) if cameras or r["modality"] != "camera"]
        times, trans, yaws = self._scene_ego_track.get(scene_token, (np.zeros(0), np.zeros((0, 3)), np.zeros(0)))
        emitted_pose_stamps: set = set()
        for row in rows:
            pose = self._pose(row["ego_pose_token"])
            if pose.stamp_ns not in emitted_pose_stamps:
                emitted_pose_stamps.add(pose.stamp_ns)
                yield self._ego_state(pose, times, trans, yaws)
            msg = self.read_sample_data(row, decode_images)
            if msg is None:
                continue
            yield msg
            if row["modality"] == "lidar" and msg.is_key_frame:
                truth = self.ground_truth(row["sample_token"])
                truth.stamp_ns = msg.stamp_ns
                yield truth

    def _ego_state(self, pose: EgoPose, times, trans, yaws) -> EgoState:
        t0 = pose.stamp_ns * 1e-9
        velocity = _fit_slope(times, trans, t0, EGO_STATE_HALF_WINDOW_S)
        yaw_rate = float(_fit_slope(times, yaws[:, None], t0, EGO_STATE_HALF_WINDOW_S)[0]) if len(yaws) else 0.0
        yaw = quat_to_yaw(pose.rotation)
        heading = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        speed = float(velocity @ heading)
        # Acceleration: slope of the along-heading speed of the neighbouring poses' velocities is noisy at sensor
        # stamp spacing, so fit it from speeds at the window's ends.
        v_before = _fit_slope(times, trans, t0 - EGO_STATE_HALF_WINDOW_S, EGO_STATE_HALF_WINDOW_S)
        v_after = _fit_slope(times, trans, t0 + EGO_STATE_HALF_WINDOW_S, EGO_STATE_HALF_WINDOW_S)
        span = 2 * EGO_STATE_HALF_WINDOW_S
        acceleration = float((v_after - v_before) @ heading / span) if len(times) > 2 else 0.0
        return EgoState(stamp_ns=pose.stamp_ns, pose=pose, velocity=velocity, speed=speed, yaw_rate=yaw_rate,
                        acceleration=acceleration)
