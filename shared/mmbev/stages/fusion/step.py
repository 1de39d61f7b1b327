"""The fusion head's work on one frame (services/fusion_head runs it): joins a frame's LiDAR and camera features and decodes its boxes — with the learned detector, the
conv fuser, BEV backbone and CenterPoint-style heads (top-k, per-class NMS); with the classical one, camera evidence
re-weighting the proposer's boxes. When the camera features are late past the deadline or absent, it decodes
LiDAR-only (the fusion model with an empty camera map, which it was trained for) and marks the frame so. Boxes leave
in the global frame with tracked velocities and the frame's latency record (per stage and end to end). An ROI frame
also carries the tracked objects it did not look at, moved by v*dt (roi.coast_max_s; meta "coasted" counts them,
"coasted_tracks" gives each one's age by track id, "coasted_age_max_s" the oldest).

With the mandatory lane on (lane.enabled, the default), services/mandatory_lane publishes detections/mandatory at
sensor rate and this stage publishes full frames only. Mandatory first (pipeline.mandatory_first, lane off): right
after the decode, before tracking and the full-frame output, the frame's mandatory set (boxes inside a mandatory LiDAR ROI of the frame's plan, or mandatory by criticality now:
mmbev.coordinator.coordination.mandatory_mask) leaves on detections/mandatory at Zenoh's top priority; its latency from sensor
exposure is mandatory_latency_s in both messages' meta, beside e2e_latency_s. A plan that runs no camera (LiDAR-only,
or an ROI frame without camera ROIs) is not waited for."""
from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import replace
from typing import Callable, Optional

import numpy as np

from mmbev.coordinator.coordination import mandatory_mask, outside_windows, plan_record
from mmbev.core.geometry import BevGrid, boxes_to_global
from mmbev.core.health import InputHealth
from mmbev.stages.camera.ipm import IpmEncoder
from mmbev.stages.fusion.decode import decode_plan
from mmbev.stages.fusion.tracking import Tracker
from mmbev.transport.records import frame_meta
from mmbev.transport import messages
from mmbev.transport.messages import Detections

CAMERA_WEIGHT = 0.3  # share of the score that camera evidence (BEV gradient energy in the footprint) may move



def fuse_scores(lidar_scores: np.ndarray, camera_support: np.ndarray) -> np.ndarray:
    """Camera evidence re-weights LiDAR proposals where a camera covers them; uncovered boxes keep their score."""
    support = np.clip(np.nan_to_num(camera_support, nan=-1.0) * 4.0, -1.0, 1.0)
    covered = support >= 0
    out = lidar_scores.copy()
    out[covered] = (1 - CAMERA_WEIGHT) * lidar_scores[covered] + CAMERA_WEIGHT * support[covered]
    return out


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
    from mmbev.model.detector import SparseDecoder
    camera = learned_camera(detector, lf, cf, counter)
    return SparseDecoder(detector, lf.arrays["bev"], camera, context_cells), camera is not None


class CameraStore:
    """Camera features by frame, matched to their LiDAR frame (which may come earlier or later)."""

    def __init__(self, keep: int = 32):
        self.frames: OrderedDict = OrderedDict()
        self.keep = keep

    def add(self, cf) -> None:
        self.frames[cf.meta.get("frame", -1)] = cf
        while len(self.frames) > self.keep:
            self.frames.popitem(last=False)

    def wait(self, frame: int, deadline: float, recv: Callable, poll: Callable, beat: Callable) -> None:
        """Take camera features (recv(timeout) / poll()) until this frame's are in, or the deadline (perf_counter
        time) passed -- but not once the camera encoder answered a newer frame: freshest-wins skipped this one
        there, and it will never come. beat(): the status heartbeat (a long deadline is not a stall)."""
        while frame not in self.frames and not (self.frames and max(self.frames) > frame):
            beat()
            now = time.perf_counter()
            cf = recv(min(0.5, max(0.0, deadline - now))) if now < deadline else poll()
            if cf is None and time.perf_counter() < deadline:
                continue
            if cf is None:
                break
            self.add(cf)

    def take(self, frame: int, stamp_ns: int, mode: str, reuse_s: float) -> tuple:
        """(this frame's camera features or, in async mode, the newest neighbour's within reuse_s, or None; their
        age in s). Older frames are dropped."""
        cf = self.frames.pop(frame, None)
        age = 0.0
        if cf is None and mode == "async" and self.frames:
            # Freshest wins on both branches, so the camera encoder may have answered a neighbour of this frame:
            # fuse the newest such features if they are recent enough, and record how stale they were.
            newest = self.frames[max(self.frames)]
            age = (stamp_ns - newest.stamp_ns) * 1e-9
            if abs(age) <= reuse_s:
                cf = newest
        for old in [f for f in self.frames if f < frame]:
            del self.frames[old]
        return cf, age


class FusionHead:
    """One frame's LiDAR features (+ camera features) -> its tracked detections, with the frame record and health.
    send_mandatory(det): publishes a frame's mandatory set first (the lane off and pipeline.mandatory_first), or
    None."""

    def __init__(self, cfg, rig, detector, counter, send_mandatory: Optional[Callable] = None):
        self.rig, self.detector, self.counter = rig, detector, counter
        self.send_mandatory = send_mandatory
        self.lidar_model = detector is not None and not detector.uses_camera  # no camera features to wait for
        self.support_grid = None  # the classical path's IPM support grid, built the first time that path runs
        # tracks outlive roi.coast_max_s, so an ROI frame can coast what it did not look at that long
        self.tracker = Tracker(max_age_s=max(1.0, cfg.roi.coast_max_s))
        self.cameras = CameraStore()

    def lidar_shape(self) -> tuple:
        """(C, nx, ny) of the learned model's LiDAR BEV map: what feature/lidar must carry to be decoded here."""
        c = self.detector.cfg
        return (c.lidar_channels, c.grid.size, c.grid.size)

    def camera_deadline_s(self, lf, cfg) -> float:
        plan = lf.meta.get("plan")
        if self.lidar_model or (bool(plan) and (plan.get("lidar_only") or not plan.get("cameras"))):
            return 0.0
        return cfg.pipeline.camera_deadline_s

    def _mandatory(self, boxes, lf, plan, cfg, t0, lidar_only, health) -> float:
        """Publish the mandatory subset of `boxes` (ego frame) at once; returns its latency from sensor exposure."""
        try:
            mand = mandatory_mask(boxes, plan, cfg.criticality)
        except (ValueError, TypeError) as err:
            self.counter.count("bad_plan", f"frame {lf.meta.get('frame')}: {err}")
            mand = np.zeros(len(boxes), dtype=bool)
        mand_boxes = boxes_to_global([b for b, m in zip(boxes, mand) if m], lf.meta["t"], lf.meta["q"])
        now = time.time_ns()
        latency_s = (now - int(lf.meta["exposure_wall_ns"])) * 1e-9
        meta = frame_meta(lf.meta, mandatory=True, output_wall_ns=now, mandatory_latency_s=latency_s,
                          lidar_only=lidar_only, stage_s={"fusion_mandatory": time.perf_counter() - t0},
                          **plan_record(plan))
        meta.pop("plan", None)
        self.send_mandatory(Detections(lf.stamp_ns, mand_boxes, "global", health.stamp(meta), valid=health.valid))
        return latency_s

    def fuse(self, lf, cfg, camera_wait_s: float, walls: list) -> Optional[Detections]:
        """The frame's detections (None when its LiDAR features are unusable here; counted)."""
        pc, detector, counter = cfg.pipeline, self.detector, self.counter
        frame, plan = lf.meta.get("frame"), lf.meta.get("plan")
        no_camera_planned = bool(plan) and (plan.get("lidar_only") or not plan.get("cameras"))
        camera_deadline_s = self.camera_deadline_s(lf, cfg)
        t0 = time.perf_counter()
        learned = "bev" in lf.arrays
        if learned and detector is None:
            counter.count("bad_lidar_features", f"frame {frame}: learned LiDAR features but no learned model here")
            return None
        if learned and tuple(lf.arrays["bev"].shape) != self.lidar_shape():
            counter.count("bad_lidar_features", f"frame {frame}: LiDAR features {lf.arrays['bev'].shape} are not "
                                                f"the learned model's {self.lidar_shape()}")
            return None
        if not learned:
            try:
                boxes = messages.boxes_from_message(lf)
            except messages.DecodeError as err:
                counter.count("bad_lidar_features", str(err))
                return None
        cf, camera_age_s = self.cameras.take(frame, lf.stamp_ns, pc.mode, pc.camera_reuse_s)
        if cf is not None and not learned:
            if self.support_grid is None:
                self.support_grid = IpmEncoder(self.rig, BevGrid(pc.bev_cell_m, pc.bev_range_m))
            want = (3, self.support_grid.grid.size, self.support_grid.grid.size)
            if tuple(cf.arrays["bev"].shape) != want:
                counter.count("bad_camera_features", f"frame {frame}: camera features {cf.arrays['bev'].shape} are "
                                                     f"not the IPM grid's {want}")
                cf = None
        health = InputHealth("fusion_head")
        health.upstream(lf.valid, lf.meta, "the LiDAR features")
        if cf is not None:
            health.upstream(cf.valid, cf.meta, "the camera features")
        stage = {"camera_wait": camera_wait_s}
        extra_cam: dict = {}
        mandatory_latency_s = None  # set once the mandatory set is out
        decode_fraction = 1.0
        mandatory_first = self.send_mandatory is not None
        if learned:
            dec, fused = learned_decoder(detector, lf, cf, counter, pc.decode_context_cells)
            lidar_only = not fused

            def first(mboxes):  # mandatory first: out before the optional windows decode
                nonlocal mandatory_latency_s
                mandatory_latency_s = self._mandatory(mboxes, lf, plan, cfg, t0, lidar_only, health)

            boxes = decode_plan(dec, plan, pc, cfg.detector, cfg.criticality, first if mandatory_first else None)
            decode_fraction = dec.fraction
        else:
            lidar_only = cf is None
            scores = np.array([b.score for b in boxes], dtype=np.float32)
            if cf is not None and boxes:
                feat = cf.arrays["bev"].astype(np.float32)
                support = self.support_grid.footprint_support(feat, np.array([b.center[:2] for b in boxes]))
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
            mandatory_latency_s = self._mandatory(boxes, lf, plan, cfg, t0, lidar_only, health)
        boxes = self.tracker.update(boxes_to_global(boxes, lf.meta["t"], lf.meta["q"]), lf.stamp_ns)
        coasted = []
        if learned and not dec.dense and dec.windows and cfg.roi.coast_max_s > 0:
            # an ROI frame saw only its windows: what it did not look at is not gone (tracking.Tracker.coasting)
            coasted = self.tracker.coasting(lf.stamp_ns, outside_windows(dec.windows, detector.cfg.grid,
                                                                         lf.meta["t"], lf.meta["q"]),
                                            cfg.roi.coast_max_s, cfg.roi.miss_coast_s)
            boxes = boxes + coasted
        # each coasted box marked with its age (s since its track was last observed), so a consumer tells a
        # measured box from an extrapolated one; the coordinator's keyframe policy reads the oldest
        coasted_ages = self.tracker.ages_s(coasted, lf.stamp_ns)
        stage["fusion"] = time.perf_counter() - t0
        now = time.time_ns()
        meta = frame_meta(lf.meta, stage_s=stage, lidar_only=lidar_only, output_wall_ns=now,
                          camera_age_s=None if lidar_only else camera_age_s,
                          e2e_latency_s=(now - int(lf.meta["exposure_wall_ns"])) * 1e-9,
                          mandatory_latency_s=mandatory_latency_s, lidar_points=lf.meta.get("lidar_points"),
                          lidar_points_kept=lf.meta.get("lidar_points_kept"),
                          roi_point_fraction=lf.meta.get("roi_point_fraction"), decode_fraction=decode_fraction,
                          coasted=len(coasted), coasted_tracks=coasted_ages,
                          coasted_age_max_s=max(coasted_ages.values()) if coasted_ages else None,
                          lidar_cell_fraction=lf.meta.get("lidar_cell_fraction"),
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
        return Detections(lf.stamp_ns, boxes, "global", health.stamp(meta), valid=health.valid)
