"""Write a stream of mmbev sensor messages as a nuScenes v1.0 dataset (one scene), readable by nuscenes-devkit.

Layout under out_dir:
    <version>/{attribute,calibrated_sensor,category,ego_pose,instance,log,map,sample,sample_annotation,
               sample_data,scene,sensor,visibility}.json  and  <version>/splits.json
    samples/<CHANNEL>/<log>__<CHANNEL>__<timestamp_us>.{jpg,pcd.bin}     keyframes (2 Hz samples)
    sweeps/<CHANNEL>/<log>__<CHANNEL>__<timestamp_us>.{jpg,pcd.bin}      everything between keyframes
    velocities.json  {sample_annotation_token: [vx, vy] | null}, the source's own box velocities (global frame)

Version name: the default "v1.0-mmbev" deliberately ends in neither 'mini', 'trainval' nor 'test', so the devkit's
predefined splits (which assert on those suffixes in load_gt) refuse it, and evaluation goes through the custom split
file <version>/splits.json, whose one split EVAL_SPLIT lists the scene:
    DetectionEval(nusc, config_factory('detection_cvpr_2019'), result_path, eval_set=EVAL_SPLIT, output_dir=...)

Conventions taken from nuScenes and its devkit (1.2.0):
- every sample_data row has its own ego_pose row with the same token;
- a sweep's sample_token is the sample of the next keyframe of its channel (the devkit's get_boxes interpolates a
  sweep's boxes between that sample and the one before it); sweeps after the channel's last keyframe belong to it;
- sample rows carry no 'data'/'anns' (the devkit derives them), map.json has one row with filename "" (no raster).
EgoState messages are not written: nuScenes keeps CAN data outside the v1.0 tables.
"""
from __future__ import annotations

import json
import shutil
import struct
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterable, Optional, Union

import cv2
import numpy as np

from mmbev.core import classes
from mmbev.core import tokens
from mmbev.core.geometry import points_in_box, transform_points, yaw_to_quat
from mmbev.core.sensors import Box3D, CameraFrame, EgoPose, EgoState, GroundTruth, LidarSweep, Rig, jpeg_size
from mmbev.nuscenes_io.taxonomy import attribute_token, category_token, taxonomy, visibility_token

DEFAULT_VERSION = "v1.0-mmbev"
EVAL_SPLIT = "mmbev"  # must not be a devkit predefined split name (train, val, mini_val, ...)
DEFAULT_LOCATION = "mmbev-synthetic"
DEFAULT_JPEG_QUALITY = 90
# A box moving faster than this (m/s) gets the class's "moving" attribute, otherwise the still one.
MOVING_SPEED_MPS = 0.2
TABLES = ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
          "sample_annotation", "sample_data", "scene", "sensor", "visibility")


@dataclass(frozen=True)
class ExportSummary:
    out_dir: Path
    version: str
    scene: str
    eval_split: str
    samples: int
    sample_data: int
    keyframe_sample_data: int
    annotations: int
    instances: int
    ego_states_skipped: int
    bytes_written: int
    seconds: float


@dataclass
class _SampleDataRow:
    token: str
    channel: str
    timestamp_us: int
    is_key_frame: bool
    sample_index: Optional[int]
    filename: str
    fileformat: str
    width: int
    height: int
    ego_pose: EgoPose


def _pose_row(token: str, timestamp_us: int, pose: EgoPose) -> dict:
    return {"token": token, "timestamp": timestamp_us,
            "rotation": [float(v) for v in np.asarray(pose.rotation, dtype=float)],
            "translation": [float(v) for v in np.asarray(pose.translation, dtype=float)]}


def _box_attribute(box: Box3D) -> str:
    if box.attribute:
        attribute_token(box.attribute)  # refuses an unknown name
        return box.attribute
    v = np.asarray(box.velocity, dtype=float)
    moving = bool(np.all(np.isfinite(v[:2])) and float(np.hypot(v[0], v[1])) > MOVING_SPEED_MPS)
    return classes.default_attribute(box.class_name, moving)


def _remove_dataset(out_dir: Path, version: str) -> None:
    """Remove what write_nuscenes writes (only those paths) so a dataset can be rewritten in place."""
    for name in (version, "samples", "sweeps"):
        if (out_dir / name).exists():
            shutil.rmtree(out_dir / name)
    (out_dir / "velocities.json").unlink(missing_ok=True)


def write_nuscenes(messages: Iterable, rig: Rig, out_dir: Union[str, Path], scene: str,
                   version: str = DEFAULT_VERSION, description: str = "", location: str = DEFAULT_LOCATION,
                   jpeg_quality: int = DEFAULT_JPEG_QUALITY, overwrite: bool = False) -> ExportSummary:
    """Write `messages` (EgoState / LidarSweep / CameraFrame / GroundTruth, time-ordered) as one nuScenes scene.

    Keyframe messages (is_key_frame with sample_index k) become sample k, token tokens.sample_token(scene, k).
    GroundTruth with a sample_index becomes that sample's annotations; each Box3D needs an instance_id (it links
    annotations of one object across samples). Raises ValueError on inconsistent input, FileExistsError when
    out_dir already holds a dataset of this version and overwrite is False.
    """
    started = time.perf_counter()
    out_dir = Path(out_dir)
    if not scene:
        raise ValueError("scene name must not be empty")
    if not 1 <= int(jpeg_quality) <= 100:
        raise ValueError(f"jpeg_quality must lie in 1..100, got {jpeg_quality!r}")
    if (out_dir / version).exists():
        if not overwrite:
            raise FileExistsError(f"{out_dir / version} already exists (pass overwrite=True to replace the dataset)")
        _remove_dataset(out_dir, version)
    out_dir.mkdir(parents=True, exist_ok=True)

    log_name = scene
    sd_rows: list[_SampleDataRow] = []
    seen_sd_tokens: set[str] = set()
    truths: dict[int, GroundTruth] = {}
    ego_states_skipped = 0
    bytes_written = 0
    first_stamp_us: Optional[int] = None

    def file_path(channel: str, key: bool, stamp_us: int, ext: str) -> str:
        folder = "samples" if key else "sweeps"
        return f"{folder}/{channel}/{log_name}__{channel}__{stamp_us}.{ext}"

    def register(channel: str, modality: str, msg, ext: str, fileformat: str, width: int, height: int) -> str:
        if channel not in rig.sensors:
            raise ValueError(f"message on channel {channel!r} which the rig does not have ({sorted(rig.sensors)})")
        if rig[channel].modality != modality:
            raise ValueError(f"channel {channel!r} is a {rig[channel].modality} in the rig, got a {modality} message")
        if msg.is_key_frame and msg.sample_index is None:
            raise ValueError(f"{channel} keyframe at {msg.stamp_ns} ns has no sample_index")
        stamp_us = int(msg.stamp_ns) // 1000
        token = tokens.make_token(scene, "sample_data", channel, stamp_us)
        if token in seen_sd_tokens:
            raise ValueError(f"two {channel} messages at the same microsecond {stamp_us}")
        seen_sd_tokens.add(token)
        key = bool(msg.is_key_frame)
        filename = file_path(channel, key, stamp_us, ext)
        sd_rows.append(_SampleDataRow(token, channel, stamp_us, key, msg.sample_index if key else None,
                                      filename, fileformat, width, height, msg.ego_pose))
        (out_dir / filename).parent.mkdir(parents=True, exist_ok=True)
        return filename

    for msg in messages:
        if isinstance(msg, EgoState):
            ego_states_skipped += 1
            continue
        if isinstance(msg, GroundTruth):
            if msg.sample_index is None:
                continue  # ground truth between keyframes: nuScenes annotates samples only
            k = int(msg.sample_index)
            if k in truths:
                raise ValueError(f"two GroundTruth messages for sample index {k}")
            if msg.sample_token and msg.sample_token != tokens.sample_token(scene, k):
                raise ValueError(f"GroundTruth sample_token {msg.sample_token} is not tokens.sample_token"
                                 f"({scene!r}, {k}); is the scene name right?")
            truths[k] = msg
            continue
        if isinstance(msg, LidarSweep):
            points = np.asarray(msg.points)
            if points.ndim != 2 or points.shape[1] != 5:
                raise ValueError(f"{msg.channel} sweep at {msg.stamp_ns} ns: points must be (N, 5), got {points.shape}")
            filename = register(msg.channel, "lidar", msg, "pcd.bin", "pcd", 0, 0)
            data = np.ascontiguousarray(points, dtype=np.float32).tobytes()
        elif isinstance(msg, CameraFrame):
            if msg.image is not None:
                height, width = msg.image.shape[:2]
            else:  # the size from the JPEG's frame header: the file is written as it is, never decoded
                try:
                    height, width = jpeg_size(msg.jpeg or b"")
                except (ValueError, struct.error):
                    raise ValueError(f"{msg.channel} frame at {msg.stamp_ns} ns has neither an image nor a valid "
                                     f"jpeg") from None
            calib = rig[msg.channel] if msg.channel in rig.sensors else None
            if calib is not None and calib.width and (calib.width, calib.height) != (width, height):
                raise ValueError(f"{msg.channel} image is {width}x{height} but the rig's intrinsics are for "
                                 f"{calib.width}x{calib.height}")
            filename = register(msg.channel, "camera", msg, "jpg", "jpg", width, height)
            if msg.jpeg is not None:
                data = bytes(msg.jpeg)  # the source's own file: keep it bit-exact
            else:
                ok, buf = cv2.imencode(".jpg", msg.image, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
                if not ok:
                    raise ValueError(f"could not JPEG-encode {msg.channel} frame at {msg.stamp_ns} ns")
                data = buf.tobytes()
        else:
            raise ValueError(f"not a sensor message: {type(msg).__name__}")
        (out_dir / filename).write_bytes(data)
        bytes_written += len(data)
        stamp_us = int(msg.stamp_ns) // 1000
        first_stamp_us = stamp_us if first_stamp_us is None else min(first_stamp_us, stamp_us)

    if not sd_rows:
        raise ValueError("the stream held no LidarSweep or CameraFrame messages")
    keyframe_indices = sorted({r.sample_index for r in sd_rows if r.is_key_frame} | set(truths))
    if not keyframe_indices:
        raise ValueError("the stream held no keyframes (is_key_frame with sample_index): nothing to make samples of")

    tables = _build_tables(scene, log_name, rig, sd_rows, truths, keyframe_indices, out_dir,
                           description, location, first_stamp_us)
    velocities = tables.pop("_velocities")
    table_dir = out_dir / version
    table_dir.mkdir(parents=True, exist_ok=True)
    for name in TABLES:
        text = json.dumps(tables[name], indent=0)
        (table_dir / f"{name}.json").write_text(text)
        bytes_written += len(text)
    (table_dir / "splits.json").write_text(json.dumps({EVAL_SPLIT: [scene]}, indent=1))
    (out_dir / "velocities.json").write_text(json.dumps(velocities, indent=0))

    return ExportSummary(
        out_dir=out_dir, version=version, scene=scene, eval_split=EVAL_SPLIT,
        samples=len(tables["sample"]), sample_data=len(tables["sample_data"]),
        keyframe_sample_data=sum(1 for r in sd_rows if r.is_key_frame),
        annotations=len(tables["sample_annotation"]), instances=len(tables["instance"]),
        ego_states_skipped=ego_states_skipped, bytes_written=bytes_written,
        seconds=time.perf_counter() - started)


def _build_tables(scene, log_name, rig, sd_rows, truths, keyframe_indices, out_dir, description, location,
                  first_stamp_us) -> dict:
    log_token = tokens.make_token(scene, "log")
    scene_token = tokens.make_token(scene, "scene")
    sample_tok = {k: tokens.sample_token(scene, k) for k in keyframe_indices}

    # Sample timestamp: the LiDAR keyframe's stamp (as in nuScenes), else the ground truth's, else the earliest
    # keyframe of that index.
    sample_stamp: dict[int, int] = {}
    for r in sd_rows:
        if r.is_key_frame and r.channel == "LIDAR_TOP":
            sample_stamp[r.sample_index] = r.timestamp_us
    for k in keyframe_indices:
        if k not in sample_stamp:
            if k in truths:
                sample_stamp[k] = int(truths[k].stamp_ns) // 1000
            else:
                sample_stamp[k] = min(r.timestamp_us for r in sd_rows if r.is_key_frame and r.sample_index == k)
    samples = []
    for i, k in enumerate(keyframe_indices):
        samples.append({"token": sample_tok[k], "timestamp": sample_stamp[k],
                        "prev": sample_tok[keyframe_indices[i - 1]] if i > 0 else "",
                        "next": sample_tok[keyframe_indices[i + 1]] if i + 1 < len(keyframe_indices) else "",
                        "scene_token": scene_token})
    stamps = [sample_stamp[k] for k in keyframe_indices]
    if any(b <= a for a, b in zip(stamps, stamps[1:])):
        raise ValueError(f"sample timestamps do not increase with sample_index: {stamps}")

    sensors, calibrated = [], []
    cs_token = {}
    for channel, calib in rig.sensors.items():
        sensor_token = tokens.make_token("sensor", channel)
        cs_token[channel] = tokens.make_token(scene, "calibrated_sensor", channel)
        sensors.append({"token": sensor_token, "channel": channel, "modality": calib.modality})
        calibrated.append({
            "token": cs_token[channel], "sensor_token": sensor_token,
            "translation": [float(v) for v in calib.translation], "rotation": [float(v) for v in calib.rotation],
            "camera_intrinsic": np.asarray(calib.intrinsic, dtype=float).tolist() if calib.intrinsic is not None
            else []})

    by_channel: dict[str, list[_SampleDataRow]] = {}
    for r in sd_rows:
        by_channel.setdefault(r.channel, []).append(r)
    sample_data, ego_poses = [], []
    for channel, rows in by_channel.items():
        rows.sort(key=lambda r: r.timestamp_us)
        # Each row belongs to the sample of the next keyframe of its channel; trailing sweeps to the last one.
        owner: list[Optional[int]] = [None] * len(rows)
        upcoming = None
        for i in range(len(rows) - 1, -1, -1):
            if rows[i].is_key_frame:
                upcoming = rows[i].sample_index
            owner[i] = upcoming
        last = None
        for i, r in enumerate(rows):
            if r.is_key_frame:
                last = r.sample_index
            if owner[i] is None:
                owner[i] = last
        for i, r in enumerate(rows):
            k = owner[i]
            if k is None:  # a channel without any keyframe: the sample nearest in time
                k = keyframe_indices[int(np.argmin([abs(s - r.timestamp_us) for s in stamps]))]
            sample_data.append({
                "token": r.token, "sample_token": sample_tok[k], "ego_pose_token": r.token,
                "calibrated_sensor_token": cs_token[channel], "timestamp": r.timestamp_us,
                "fileformat": r.fileformat, "is_key_frame": r.is_key_frame, "height": r.height, "width": r.width,
                "filename": r.filename, "prev": rows[i - 1].token if i > 0 else "",
                "next": rows[i + 1].token if i + 1 < len(rows) else ""})
            ego_poses.append(_pose_row(r.token, r.timestamp_us, r.ego_pose))
    sample_data.sort(key=lambda row: (row["timestamp"], row["token"]))
    ego_poses.sort(key=lambda row: (row["timestamp"], row["token"]))

    lidar_key_file = {r.sample_index: r.filename for r in sd_rows if r.is_key_frame and r.channel == "LIDAR_TOP"}
    lidar_key_pose = {r.sample_index: r.ego_pose for r in sd_rows if r.is_key_frame and r.channel == "LIDAR_TOP"}
    annotations, velocities = _annotations(scene, rig, truths, sample_tok, lidar_key_file, lidar_key_pose, out_dir)

    instances = []
    by_instance: dict[str, list[dict]] = {}
    for ann in annotations:
        by_instance.setdefault(ann["instance_token"], []).append(ann)
    for inst_token, anns in by_instance.items():
        for a, b in zip(anns, anns[1:]):
            a["next"], b["prev"] = b["token"], a["token"]
        instances.append({"token": inst_token, "category_token": anns[0].pop("_category_token"),
                          "nbr_annotations": len(anns), "first_annotation_token": anns[0]["token"],
                          "last_annotation_token": anns[-1]["token"]})
        for a in anns[1:]:
            if a.pop("_category_token") != instances[-1]["category_token"]:
                raise ValueError(f"instance {inst_token} changes category between samples")

    date = datetime.fromtimestamp((first_stamp_us or 0) / 1e6, tz=timezone.utc).strftime("%Y-%m-%d")
    tax = taxonomy()
    return {
        "attribute": tax["attribute"], "category": tax["category"], "visibility": tax["visibility"],
        "sensor": sensors, "calibrated_sensor": calibrated, "ego_pose": ego_poses, "sample_data": sample_data,
        "sample": samples, "sample_annotation": annotations, "instance": instances,
        "log": [{"token": log_token, "logfile": log_name, "vehicle": rig.vehicle, "date_captured": date,
                 "location": location}],
        "scene": [{"token": scene_token, "log_token": log_token, "nbr_samples": len(samples),
                   "first_sample_token": samples[0]["token"], "last_sample_token": samples[-1]["token"],
                   "name": scene, "description": description}],
        "map": [{"token": tokens.make_token(scene, "map"), "log_tokens": [log_token], "category": "semantic_prior",
                 "filename": ""}],
        "_velocities": velocities,
    }


def _annotations(scene, rig, truths, sample_tok, lidar_key_file, lidar_key_pose, out_dir):
    """sample_annotation rows in sample order (prev/next filled by the caller) and the velocity sidecar."""
    annotations, velocities = [], {}
    for k in sorted(truths):
        if k not in sample_tok:
            raise ValueError(f"GroundTruth for sample index {k} without a sample")
        global_points = None  # the keyframe sweep in the global frame, loaded only if a box lacks num_lidar_pts
        seen_instances = set()
        for box in truths[k].boxes:
            if not box.instance_id:
                raise ValueError(f"box of class {box.class_name!r} in sample {k} has no instance_id")
            if box.instance_id in seen_instances:
                raise ValueError(f"instance {box.instance_id!r} appears twice in sample {k}")
            seen_instances.add(box.instance_id)
            if box.class_name not in classes.CATEGORY_OF_CLASS:
                raise ValueError(f"box class {box.class_name!r} is not one of {classes.CLASSES}")
            num_pts = int(box.num_lidar_pts)
            if num_pts < 0:
                if k not in lidar_key_file:
                    raise ValueError(f"box {box.instance_id!r} in sample {k} has no num_lidar_pts and the sample "
                                     f"has no LIDAR_TOP keyframe to count them in")
                if global_points is None:
                    pts = np.fromfile(out_dir / lidar_key_file[k], dtype=np.float32).reshape(-1, 5)[:, :3]
                    to_global = lidar_key_pose[k].ego_to_global @ rig["LIDAR_TOP"].sensor_to_ego
                    global_points = transform_points(to_global, pts)
                num_pts = int(points_in_box(global_points, box.center, box.size_wlh, box.yaw).sum())
            attribute = _box_attribute(box)
            token = tokens.make_token(scene, "sample_annotation", box.instance_id, k)
            annotations.append({
                "token": token, "sample_token": sample_tok[k],
                "instance_token": tokens.make_token(scene, "instance", box.instance_id),
                "visibility_token": visibility_token(box.visibility),
                "attribute_tokens": [attribute_token(attribute)] if attribute else [],
                "translation": [float(v) for v in np.asarray(box.center, dtype=float)],
                "size": [float(v) for v in np.asarray(box.size_wlh, dtype=float)],
                "rotation": [float(v) for v in yaw_to_quat(float(box.yaw))],
                "prev": "", "next": "", "num_lidar_pts": num_pts, "num_radar_pts": 0,
                "_category_token": category_token(classes.CATEGORY_OF_CLASS[box.class_name])})
            v = np.asarray(box.velocity, dtype=float)[:2]
            velocities[token] = [float(v[0]), float(v[1])] if np.all(np.isfinite(v)) else None
    return annotations, velocities
