"""fusion_head: joins a frame's LiDAR and camera features and decodes its boxes — with the learned detector, the
conv fuser, BEV backbone and CenterPoint-style heads (top-k, per-class NMS); with the classical one, camera evidence
re-weighting the proposer's boxes. When the camera features are late past the deadline or absent, it decodes
LiDAR-only (the fusion model with an empty camera map, which it was trained for) and marks the frame so. Boxes leave
in the global frame with tracked velocities and the frame's latency record (per stage and end to end).

With the mandatory lane on (lane.enabled, the default), services/mandatory_lane publishes detections/mandatory at
sensor rate and this stage publishes full frames only. Mandatory first (pipeline.mandatory_first, lane off): right
after the decode, before tracking and the full-frame output, the frame's mandatory set (boxes inside a mandatory LiDAR ROI of the frame's plan, or mandatory by criticality now:
mmbev.coordination.mandatory_mask) leaves on detections/mandatory at Zenoh's top priority; its latency from sensor
exposure is mandatory_latency_s in both messages' meta, beside e2e_latency_s. A plan that runs no camera (LiDAR-only,
or an ROI frame without camera ROIs) is not waited for."""
from __future__ import annotations

import logging
import time
from collections import OrderedDict
from dataclasses import replace

import numpy as np

from mmbev import servicekit
from mmbev.health import InputHealth
from mmbev.coordination import mandatory_mask, plan_record
from mmbev.camera_bev import BevGrid, IpmEncoder
from mmbev.geometry import boxes_to_global
from mmbev.tracking import Tracker
from mmbev.transport import messages, topics
from mmbev.transport.messages import Detections

log = logging.getLogger("mmbev.fusion_head")
CAMERA_WEIGHT = 0.3  # share of the score that camera evidence (BEV gradient energy in the footprint) may move


def add_arguments(p) -> None:
    servicekit.add_service_arguments(p)


def fuse_scores(lidar_scores: np.ndarray, camera_support: np.ndarray) -> np.ndarray:
    """Camera evidence re-weights LiDAR proposals where a camera covers them; uncovered boxes keep their score."""
    support = np.clip(np.nan_to_num(camera_support, nan=-1.0) * 4.0, -1.0, 1.0)
    covered = support >= 0
    out = lidar_scores.copy()
    out[covered] = (1 - CAMERA_WEIGHT) * lidar_scores[covered] + CAMERA_WEIGHT * support[covered]
    return out


to_global = boxes_to_global  # the one ego -> global move (mmbev.geometry)


def learned_camera(detector, lf, cf, counter):
    """The frame's camera BEV map for the learned decode, or None (LiDAR-only): absent, or not this model's shape."""
    if cf is None or not detector.uses_camera:
        return None
    camera = cf.arrays.get("bev")
    want = (detector.cfg.camera_bev_channels, *lf.arrays["bev"].shape[1:])
    if camera is None or tuple(camera.shape) != want:
        counter.count("bad_camera_features", f"frame {lf.meta.get('frame')}: camera features "
                      f"{None if camera is None else camera.shape} are not the learned model's {want}")
        return None
    return camera


def learned_decoder(detector, lf, cf, counter, context_cells: int):
    """A staged sparse decoder over one frame's features (detector.SparseDecoder) and whether camera features were
    fused (False: LiDAR-only)."""
    from mmbev.detector import SparseDecoder
    camera = learned_camera(detector, lf, cf, counter)
    return SparseDecoder(detector, lf.arrays["bev"], camera, context_cells), camera is not None


def publish_mandatory(pub, boxes, lf, plan, cfg, counter, t0, lidar_only, health=None) -> float:
    """Publish the mandatory subset of `boxes` (ego frame) at once; returns its latency from sensor exposure."""
    try:
        mand = mandatory_mask(boxes, plan, cfg.criticality)
    except (ValueError, TypeError) as err:
        counter.count("bad_plan", f"frame {lf.meta.get('frame')}: {err}")
        mand = np.zeros(len(boxes), dtype=bool)
    mand_boxes = to_global([b for b, m in zip(boxes, mand) if m], lf.meta["t"], lf.meta["q"])
    now = time.time_ns()
    latency_s = (now - int(lf.meta["exposure_wall_ns"])) * 1e-9
    meta = servicekit.frame_meta(lf.meta, mandatory=True, output_wall_ns=now, mandatory_latency_s=latency_s,
                                 lidar_only=lidar_only, stage_s={"fusion_mandatory": time.perf_counter() - t0},
                                 **plan_record(plan))
    meta.pop("plan", None)
    valid = True if health is None else health.valid
    if health is not None:
        health.stamp(meta)
    pub.put(Detections(lf.stamp_ns, mand_boxes, "global", meta, valid=valid))
    return latency_s


def main(args) -> int:
    with servicekit.pipeline_stage("fusion_head", args, model=True) as st:
        cfg, counter, detector, node, live, status, rig = st
        if rig is None:
            return 0
        if detector is not None:  # torch only where the learned model runs
            from mmbev.detector import decode_plan
        pc = cfg.pipeline
        support_grid = None  # the classical path's IPM support grid, built the first time that path runs
        lidar_model = detector is not None and not detector.uses_camera  # no camera features to wait for
        # The mandatory lane publishes detections/mandatory at sensor rate; with it on, this stage sends full frames
        # only (one publisher per topic, so the newest mandatory message is always the freshest one).
        lane_on = cfg.lane.enabled and cfg.detector.kind == "learned"
        mandatory_first = pc.mandatory_first and not lane_on
        queue = {"queue": "fifo", "depth": 64} if pc.mode == "sync" else {}
        lidar_sub = node.subscriber(topics.topic("feature/lidar"), **queue)
        cam_sub = node.subscriber(topics.topic("feature/camera"), queue="fifo", depth=16)
        out = node.publisher(topics.topic("detections"))
        mandatory_out = None if lane_on else node.publisher(topics.topic("detections/mandatory"))
        node.announce()  # alive once subscribed: ingest starts streaming when every stage is alive
        camera_store: OrderedDict = OrderedDict()
        tracker = Tracker()
        while node.ok():
            status.maybe_publish(counter.counts, [lidar_sub, cam_sub])
            lf = lidar_sub.recv(timeout=0.5)
            if lf is None:
                continue
            walls = servicekit.stage_walls(lidar_sub, time.time_ns())
            frame = lf.meta.get("frame")
            cfg = live.poll()  # the config as of this frame: camera deadline and reuse, criticality thresholds
            pc = cfg.pipeline
            camera_deadline_s = 0.0 if lidar_model else pc.camera_deadline_s
            plan = lf.meta.get("plan")
            no_camera_planned = bool(plan) and (plan.get("lidar_only") or not plan.get("cameras"))
            t_wait = time.perf_counter()
            deadline = t_wait + (0.0 if no_camera_planned else camera_deadline_s)
            # Wait for this frame's camera features until the deadline -- but not once the camera encoder has
            # answered a newer frame: freshest-wins skipped this one there, and it will never come.
            while frame not in camera_store and not (camera_store and max(camera_store) > frame):
                status.maybe_publish(counter.counts, [lidar_sub, cam_sub])  # a long deadline is not a stall
                cf = cam_sub.recv(timeout=min(0.5, max(0.0, deadline - time.perf_counter()))) \
                    if time.perf_counter() < deadline else cam_sub.poll()
                if cf is None and time.perf_counter() < deadline:
                    continue
                if cf is None:
                    break
                camera_store[cf.meta.get("frame", -1)] = cf
                while len(camera_store) > 32:
                    camera_store.popitem(last=False)
            camera_wait = time.perf_counter() - t_wait
            t0 = time.perf_counter()
            learned = "bev" in lf.arrays
            if learned and detector is None:
                counter.count("bad_lidar_features", f"frame {frame}: learned LiDAR features but no learned model here")
                continue
            if not learned:
                try:
                    boxes = messages.boxes_from_message(lf)
                except messages.DecodeError as err:
                    counter.count("bad_lidar_features", str(err))
                    continue
            cf = camera_store.pop(frame, None)
            camera_age_s = 0.0
            if cf is None and pc.mode == "async" and camera_store:
                # Freshest wins on both branches, so the camera encoder may have answered a neighbour of this frame:
                # fuse the newest such features if they are recent enough, and record how stale they were.
                newest = camera_store[max(camera_store)]
                camera_age_s = (lf.stamp_ns - newest.stamp_ns) * 1e-9
                if abs(camera_age_s) <= pc.camera_reuse_s:
                    cf = newest
            for old_frame in [f for f in camera_store if f < frame]:
                del camera_store[old_frame]
            health = InputHealth("fusion_head")
            health.upstream(lf.valid, lf.meta, "the LiDAR features")
            if cf is not None:
                health.upstream(cf.valid, cf.meta, "the camera features")
            stage = {"camera_wait": camera_wait}
            extra_cam: dict = {}
            mandatory_latency_s = None  # set once the mandatory set is out
            decode_fraction = 1.0
            if learned:
                dec, fused = learned_decoder(detector, lf, cf, counter, pc.decode_context_cells)
                lidar_only = not fused

                def send_mandatory(mboxes):  # mandatory first: out before the optional windows decode
                    nonlocal mandatory_latency_s
                    mandatory_latency_s = publish_mandatory(mandatory_out, mboxes, lf, plan, cfg, counter, t0,
                                                            lidar_only=lidar_only, health=health)

                boxes = decode_plan(dec, plan, pc, cfg.detector, cfg.criticality,
                                    send_mandatory if mandatory_first else None)
                decode_fraction = dec.fraction
            else:
                lidar_only = cf is None
                scores = np.array([b.score for b in boxes], dtype=np.float32)
                if cf is not None and boxes:
                    if support_grid is None:
                        support_grid = IpmEncoder(rig, BevGrid(pc.bev_cell_m, pc.bev_range_m))
                    feat = cf.arrays["bev"].astype(np.float32)
                    support = support_grid.footprint_support(feat, np.array([b.center[:2] for b in boxes]))
                    scores = fuse_scores(scores, support)
                boxes = [replace(b, score=float(s)) for b, s in zip(boxes, scores)]
            if cf is not None and not lidar_only:
                stage.update(cf.meta.get("stage_s", {}))
                for k in ("crop_hw", "crop_downsample", "camera_pixels_fraction", "cameras_used"):
                    if k in cf.meta:
                        extra_cam[k] = cf.meta[k]
            late_camera = lidar_only and camera_deadline_s > 0 and not no_camera_planned
            health.require(not late_camera, f"no camera features within {camera_deadline_s:g} s: LiDAR-only")
            if mandatory_first and mandatory_latency_s is None:  # no mandatory ROI decoded first: from the frame
                mandatory_latency_s = publish_mandatory(mandatory_out, boxes, lf, plan, cfg, counter, t0, lidar_only,
                                                        health=health)
            boxes = tracker.update(to_global(boxes, lf.meta["t"], lf.meta["q"]), lf.stamp_ns)
            stage["fusion"] = time.perf_counter() - t0
            now = time.time_ns()
            meta = servicekit.frame_meta(lf.meta, stage_s=stage, lidar_only=lidar_only, output_wall_ns=now,
                                         camera_age_s=None if lidar_only else camera_age_s,
                                         e2e_latency_s=(now - int(lf.meta["exposure_wall_ns"])) * 1e-9,
                                         mandatory_latency_s=mandatory_latency_s,
                                         lidar_points=lf.meta.get("lidar_points"),
                                         lidar_points_kept=lf.meta.get("lidar_points_kept"),
                                         roi_point_fraction=lf.meta.get("roi_point_fraction"),
                                         decode_fraction=decode_fraction,
                                         **plan_record(plan), **extra_cam)
            meta.pop("plan", None)  # the record keeps the plan's summary, not its ROI lists
            walls[2] = now
            meta["walls"]["fusion_head"] = walls
            if cf is not None and not lidar_only and "camera_encoder" in cf.meta.get("walls", {}):
                meta["walls"]["camera_encoder"] = cf.meta["walls"]["camera_encoder"]
            if late_camera:
                counter.count("lidar_only", f"frame {frame}: no camera features within {camera_deadline_s}s")
            if not health.valid:
                counter.count("invalid_input", f"frame {frame}: {health.summary()}")
            out.put(Detections(lf.stamp_ns, boxes, "global", health.stamp(meta), valid=health.valid))
            servicekit.observe_frame(meta)
            counter.count("frames")
    return 0
