"""The coordinator's turn on one frame of detections (services/coordinator runs it): their criticality against
the ego's motion (the criticality record), the stage latencies of the frame's meta into the budget planner, and
the next frame's plan from the CoordinatorCore (ROIs ranked by criticality, sweeps, resolution, cameras,
LiDAR-only, slop window). Both records carry the health of the detections they were computed from."""
from __future__ import annotations

import logging
from typing import Optional

import numpy as np

from mmbev.coordinator.coordination import CoordinatorCore, pose_matrix, predict_pose
from mmbev.coordinator.criticality import classify
from mmbev.core.geometry import global_to_ego_motion, make_transform
from mmbev.core.health import InputHealth
from mmbev.transport import messages

log = logging.getLogger("mmbev.coordinator")


def ego_frame_motion(boxes: list, t, q, ego_velocity_global: np.ndarray):
    """Object centres and velocities relative to the ego, in the ego frame (x forward, y left)."""
    centers = np.array([b.center for b in boxes], dtype=float).reshape(-1, 3)
    v_obj = np.array([np.nan_to_num(np.asarray(b.velocity, dtype=float)) for b in boxes]).reshape(-1, 2)
    p, v_rel = global_to_ego_motion(centers, v_obj, make_transform(t, q), ego_velocity_global)
    return p[:, :2], v_rel


def next_frame_target(det, ego, period_ns: int, mode: str):
    """(stamp, ego pose, ego velocity) the next frame's plan is for. Lockstep (sync) mode: the next sweep after
    this frame. Freshest-wins: the sweep after the newest ego state (the frame sync bundles next is the newest).
    The pose is extrapolated at the ego's velocity and yaw rate from the newest known pose."""
    pose = pose_matrix(det.meta["t"], det.meta["q"])
    if ego is None:
        return det.stamp_ns + period_ns, pose, np.zeros(3)
    v = np.asarray(ego.velocity, dtype=float)
    if mode == "sync" or ego.stamp_ns <= det.stamp_ns:
        target = det.stamp_ns + period_ns
        base, base_stamp = pose, det.stamp_ns
    else:
        target = ego.stamp_ns + period_ns // 2
        base, base_stamp = pose_matrix(ego.pose.translation, ego.pose.rotation), ego.stamp_ns
    return target, predict_pose(base, v, float(ego.yaw_rate), (target - base_stamp) * 1e-9), v


class CoordinatorStage:
    """Criticality records from the first frame on; plans once the rig is known (set_rig)."""

    def __init__(self, cfg, counter):
        self.counter = counter
        self.core: Optional[CoordinatorCore] = None
        self.period_ns = int(1e9 / cfg.sim.lidar_hz)
        self.ego = None  # the newest ego state

    def set_rig(self, cfg, rig) -> None:
        self.core = CoordinatorCore(cfg, rig)

    def criticality(self, det, cfg, config_version) -> tuple:
        """(record dict, health) of one frame's detections."""
        ego = self.ego
        v_ego = np.asarray(ego.velocity, dtype=float) if ego is not None else np.zeros(3)
        speed = float(ego.speed) if ego is not None else 0.0
        frame = det.meta.get("frame", -1)
        if det.boxes:
            pos, v_rel = ego_frame_motion(det.boxes, det.meta["t"], det.meta["q"], v_ego)
            crit = classify(pos, v_rel, [b.class_name for b in det.boxes], max(speed, 0.0), cfg.criticality)
            mandatory = [b for b, m in zip(det.boxes, crit.mandatory) if m]
            record = {"frame": frame, "objects": len(det.boxes), "mandatory": int(crit.mandatory.sum()),
                      "geometry": int(crit.geometry_critical.sum()), "safety": int(crit.safety_critical.sum()),
                      "mandatory_ids": [b.instance_id for b in mandatory],
                      "min_ttc_s": float(np.min(crit.ttc_s)) if np.isfinite(crit.ttc_s).any() else None}
        else:
            record = {"frame": frame, "objects": 0, "mandatory": 0, "geometry": 0, "safety": 0, "mandatory_ids": [],
                      "min_ttc_s": None}
        record["ego_speed_mps"] = speed
        record["config_version"] = config_version
        health = InputHealth("coordinator")
        health.upstream(det.valid, det.meta, "the detections")
        health.require(ego is not None, "no ego state yet: the ego is taken as standing")
        if not health.valid:
            self.counter.count("invalid_input", f"frame {frame}: {health.summary()}")
        return health.stamp(record), health

    def step(self, det, cfg, config_version) -> tuple:
        """(criticality Message, plan Message or None) for one frame of detections."""
        record, health = self.criticality(det, cfg, config_version)
        crit = messages.Message("criticality", det.stamp_ns, "global", meta=record, valid=health.valid)
        frame = record["frame"]
        if self.core is None:
            self.counter.count("no_calibration", f"frame {frame}: no calibration yet, so no plan from it")
            return crit, None
        core = self.core
        core.configure(cfg)  # live values (criticality, sweeps, slop) into the ROIs and the planner
        try:
            core.observe(det.meta)
            core.update_cache(det.boxes, det.stamp_ns)
            step = core.plan(*next_frame_target(det, self.ego, self.period_ns, cfg.pipeline.mode),
                             record["ego_speed_mps"], source_frame=frame)
        except ValueError as err:  # a malformed frame record or box: counted, logged once, no plan from it
            self.counter.count("bad_detections", f"frame {frame}: {err}")
            return crit, None
        if step.plan.frame < 20:  # the first plans' reasons, for the log
            log.info("plan %d (from frame %s): keyframe=%s full=%s sweeps=%d scale=%g lidar_only=%s; %s",
                     step.plan.frame, frame, step.plan.keyframe, step.plan.full_frame, step.plan.sweeps,
                     step.plan.resolution_scale, step.plan.lidar_only, step.plan.reasons)
        self.counter.count("keyframe_plans" if step.plan.keyframe else
                           "full_frame_plans" if step.plan.full_frame else "roi_plans")
        return crit, messages.Message("plan", det.stamp_ns, "ego", meta=health.stamp(step.meta), valid=health.valid)
