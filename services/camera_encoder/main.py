"""camera_encoder: camera BEV features of each bundle — the planned cameras' images decoded at 1/N scale, then
either the learned camera branch (backbone + neck + depth distribution, LSS lift-splat into the BEV grid; default)
or, with the classical detector, inverse perspective mapping onto the ground plane. A camera image that does not
decode is counted and left out (its cells are masked out of the lift); the frame goes on. With the LiDAR-only model
there is nothing to encode and the service idles.

Sparse ROI path (the bundle's plan, mmbev.coordination.camera_crops): on an ROI frame only the ROI cameras are in
the bundle; each camera's ROI union is cropped to one shared shape (half resolution when the plan's scale asks and
no crop holds a mandatory ROI) and run as one backbone batch (Detector.camera_features(..., crop_plan)); keyframes and
full-frame plans take the dense path. A LiDAR-only plan, or an ROI frame with no camera ROI, encodes nothing."""
from __future__ import annotations

import logging
import time

import cv2
import numpy as np

from mmbev import servicekit
from mmbev.health import InputHealth
from mmbev.coordination import camera_crops, is_roi_frame
from mmbev.camera_bev import BevGrid, IpmEncoder
from mmbev.transport import messages, topics

log = logging.getLogger("mmbev.camera_encoder")
_READ = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
         8: cv2.IMREAD_REDUCED_COLOR_8}


def add_arguments(p) -> None:
    servicekit.add_service_arguments(p)


def bundle_images(msg, reduce: int, counter) -> dict:
    images = {}
    for name, arr in msg.arrays.items():
        kind, _, ch = name.partition("/")
        if kind == "jpeg":
            img = cv2.imdecode(arr, _READ[reduce]) if arr.size else None
            if img is None:
                counter.count("bad_image", f"{ch} JPEG of frame {msg.meta.get('frame')} does not decode")
                continue
            images[ch] = img
        elif kind == "image":
            if arr.ndim != 3 or arr.shape[2] != 3:
                counter.count("bad_image", f"{ch} raw image has shape {arr.shape}")
                continue
            images[ch] = arr[::reduce, ::reduce]
    return images


def main(args) -> int:
    with servicekit.pipeline_stage("camera_encoder", args, model=True) as st:
        cfg, counter, detector, node, live, status, rig = st
        if rig is None:
            return 0
        pc = cfg.pipeline
        if detector is not None and not detector.uses_camera:
            log.info("camera_encoder: the LiDAR-only model has no camera branch; idle")
            node.announce()
            while node.ok():
                time.sleep(0.5)
            return 0
        encoder = IpmEncoder(rig, BevGrid(pc.bev_cell_m, pc.bev_range_m), scale=1.0 / pc.image_reduce)
        queue = {"queue": "fifo", "depth": 64} if pc.mode == "sync" else {}
        bundles = node.subscriber(topics.topic("bundle"), decoder=messages.decode_bundle, **queue)
        out = node.publisher(topics.topic("feature/camera"))
        node.announce()  # alive once subscribed: ingest starts streaming when every stage is alive
        while node.ok():
            status.maybe_publish(counter.counts, [bundles])
            b = bundles.recv(timeout=0.5)
            if b is None:
                continue
            walls = servicekit.stage_walls(bundles, time.time_ns())
            live.poll()
            t0 = time.perf_counter()
            plan = b.meta.get("plan")
            if plan and (plan.get("lidar_only") or not plan.get("cameras")):
                counter.count("skipped_by_plan")
                continue
            health = InputHealth("camera_encoder")
            health.upstream(b.valid, b.meta, "the bundle")
            images = {ch: img for ch, img in bundle_images(b, pc.image_reduce, counter).items() if ch in rig.sensors}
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
                feat = encoder.encode(images).astype(np.float16)
                crop_info = {}
            meta = servicekit.frame_meta(b.meta, stage_s={"camera_encoder": time.perf_counter() - t0},
                                         cameras_used=sorted(images), **crop_info,
                                         detector="classical" if detector is None else detector.kind)
            walls[2] = time.time_ns()
            meta["walls"]["camera_encoder"] = walls
            if not health.valid:
                counter.count("invalid_input", f"frame {b.meta.get('frame')}: {health.summary()}")
            out.put(messages.Message("camera_features", b.stamp_ns, "ego", {"bev": feat}, health.stamp(meta),
                                     valid=health.valid))
            counter.count("frames")
    return 0
