"""The camera encoder's work on one bundle (services/camera_encoder runs it per frame): the planned cameras' images
decoded at 1/N scale, then either the learned camera branch (backbone + neck + depth distribution, LSS lift-splat
into the BEV grid; default) or, with the classical detector, inverse perspective mapping onto the ground plane. A
camera image that does not decode is counted and left out (its cells are masked out of the lift); the frame goes on.

Sparse ROI path (the bundle's plan, mmbev.coordinator.coordination.camera_crops): on an ROI frame only the ROI
cameras are in the bundle; each camera's ROI union is cropped to one shared shape (half resolution when the plan's
scale asks and no crop holds a mandatory ROI) and run as one backbone batch (Detector.camera_features(...,
crop_plan)); keyframes and full-frame plans take the dense path. A LiDAR-only plan, or an ROI frame with no camera
ROI, encodes nothing.
"""
from __future__ import annotations

import time
from typing import Optional

import cv2
import numpy as np

from mmbev.coordinator.coordination import camera_crops, is_roi_frame
from mmbev.core.health import InputHealth
from mmbev.core.geometry import BevGrid
from mmbev.stages.camera.ipm import IpmEncoder
from mmbev.transport.records import frame_meta
from mmbev.transport import messages

_READ = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
         8: cv2.IMREAD_REDUCED_COLOR_8}


NUSCENES_WIDTH = 1600  # pipeline.image_reduce is relative to nuScenes' 1600 x 900 cameras


def decode_factor(calib_width: int, image_reduce: int) -> int:
    """The JPEG (DCT) reduction that brings a camera of calib_width px to the encoder's working width,
    1600 / image_reduce (400 px by default): a 1600 px camera decodes at 1/4, the live source's 400 px images
    whole; an image already at or below the working width is read as it is."""
    target = NUSCENES_WIDTH / image_reduce
    for f in (8, 4, 2):
        if (calib_width or NUSCENES_WIDTH) / f >= target - 0.5:
            return f
    return 1


def bundle_images(msg, reduce, counter) -> dict:
    """The bundle's images, decoded; reduce: one factor, or {channel: factor} (decode_factor per camera). An image
    that is not one (wrong shape or dtype, a JPEG that declares no sane size or does not decode) is counted
    ("bad_image", logged once) and left out: the frame goes on with the others. A JPEG's declared size is read from
    its header before libjpeg decodes it, so a file declaring 60000 x 60000 pixels allocates nothing."""
    images = {}
    for name, arr in msg.arrays.items():
        kind, _, ch = name.partition("/")
        if kind not in ("jpeg", "image"):
            continue
        f = reduce.get(ch, 1) if isinstance(reduce, dict) else reduce
        if f not in _READ:
            f = 1
        if kind == "jpeg":
            img = None
            if arr.dtype == np.uint8 and arr.ndim == 1 and arr.size:
                try:
                    messages.jpeg_dimensions(msg, arr)
                    img = cv2.imdecode(arr, _READ[f])
                except messages.DecodeError as err:
                    counter.count("bad_image", f"{ch} JPEG of frame {msg.meta.get('frame')}: {err.detail}")
                    continue
            if img is None:
                counter.count("bad_image", f"{ch} JPEG of frame {msg.meta.get('frame')} does not decode")
                continue
            images[ch] = img
        elif kind == "image":
            if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3 or not (arr.shape[0] and arr.shape[1]):
                counter.count("bad_image", f"{ch} raw image has shape {arr.shape} {arr.dtype}")
                continue
            images[ch] = arr[::f, ::f]
    return images


class CameraEncoder:
    """bundle -> the feature/camera message (None when the plan runs no camera), with its health."""

    def __init__(self, cfg, rig, detector, counter):
        pc = cfg.pipeline
        self.rig, self.detector, self.counter = rig, detector, counter
        self.reduce = {ch: decode_factor(rig[ch].width, pc.image_reduce) for ch in rig.cameras}
        first = self.reduce[rig.cameras[0]] if rig.cameras else decode_factor(NUSCENES_WIDTH, pc.image_reduce)
        self.ipm = IpmEncoder(rig, BevGrid(pc.bev_cell_m, pc.bev_range_m), scale=1.0 / first)

    def encode(self, b: messages.Message, cfg, walls: list) -> Optional[messages.Message]:
        rig, detector, counter = self.rig, self.detector, self.counter
        t0 = time.perf_counter()
        plan = b.meta.get("plan")
        if plan and (plan.get("lidar_only") or not plan.get("cameras")):
            counter.count("skipped_by_plan")
            return None
        health = InputHealth("camera_encoder")
        health.upstream(b.valid, b.meta, "the bundle")
        images = {ch: img for ch, img in bundle_images(b, self.reduce, counter).items() if ch in rig.sensors}
        sent = [ch for ch in b.meta.get("cameras", {}) if ch in rig.sensors]
        health.require(len(images) == len(sent), f"{len(sent) - len(images)} of the bundle's images did not decode")
        missing = b.meta.get("missing_cameras") or []
        health.require(not missing, f"no image from {', '.join(missing)} within the {b.meta.get('slop_s')} s "
                                    f"slop window")
        crops = None
        if detector is not None and is_roi_frame(plan):
            try:
                crops = camera_crops(plan, rig, list(images), (detector.cfg.image_height, detector.cfg.image_width),
                                     detector.cfg.feature_stride)
            except (ValueError, TypeError, KeyError) as err:
                counter.count("bad_plan", f"frame {b.meta.get('frame')}: {err}; dense pass")
                health.require(False, f"malformed plan ({err}): dense pass")
        if detector is not None and crops is not None:
            feat = detector.camera_features({ch: images[ch] for ch in crops.rig.cameras}, crops.rig,
                                            crop_plan=crops.crop_plan)
            crop_info = {"crop_hw": list(crops.crop_plan.shape_hw), "crop_downsample": crops.downsample,
                         "camera_pixels_fraction": crops.pixels_fraction}
        elif detector is not None:
            feat = detector.camera_features(images, rig)
            crop_info = {"camera_pixels_fraction": len(images) / max(len(rig.cameras), 1)}
        else:
            feat = self.ipm.encode(images).astype(np.float16)
            crop_info = {}
        meta = frame_meta(b.meta, stage_s={"camera_encoder": time.perf_counter() - t0}, cameras_used=sorted(images),
                          **crop_info, detector="classical" if detector is None else detector.kind)
        walls[2] = time.time_ns()
        meta["walls"]["camera_encoder"] = walls
        if not health.valid:
            counter.count("invalid_input", f"frame {b.meta.get('frame')}: {health.summary()}")
        return messages.Message("camera_features", b.stamp_ns, "ego", {"bev": feat}, health.stamp(meta),
                                valid=health.valid)
