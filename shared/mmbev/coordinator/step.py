"""The coordinator's turn on one frame of detections (services/coordinator runs it): their criticality against
the ego's motion (the criticality record), the stage latencies of the frame's meta into the budget planner, and
the next frame's plan from the CoordinatorCore (ROIs ranked by criticality, sweeps, resolution, cameras,
LiDAR-only, slop window). Both records carry the health of the detections they were computed from.

The ego motion a frame is judged with is the ego's at the frame's own stamp (the newest ego state at or before it,
from the history of every one received), not the newest: in the sync baseline a backlogged frame is seconds old,
and its criticality, cone and mandatory threshold must not depend on how far behind it ran."""
from __future__ import annotations

import bisect
import logging
from collections import deque
from typing import Optional

import numpy as np

from mmbev.coordinator.coordination import CoordinatorCore, pose_matrix, predict_pose
from mmbev.coordinator.criticality import classify
from mmbev.core.geometry import global_to_ego_motion, make_transform
from mmbev.core.health import InputHealth
from mmbev.transport import messages

log = logging.getLogger("mmbev.coordinator")
EGO_KEEP_S = 30.0  # the ego history: a sync-mode backlog this old still finds its frame's ego


def ego_frame_motion(boxes: list, t, q, ego_velocity_global: np.ndarray):
    """Object centres and velocities relative to the ego, in the ego frame (x forward, y left)."""
    centers = np.array([b.center for b in boxes], dtype=float).reshape(-1, 3)
    v_obj = np.array([np.nan_to_num(np.asarray(b.velocity, dtype=float)) for b in boxes]).reshape(-1, 2)
    p, v_rel = global_to_ego_motion(centers, v_obj, make_transform(t, q), ego_velocity_global)
    return p[:, :2], v_rel


def next_frame_target(det, frame_ego, newest, period_ns: int, mode: str):
    """(stamp, ego pose, ego velocity, ego speed) the next frame's plan is for. Lockstep (sync) mode: the next sweep
    after this frame, from the ego at this frame (frame_ego). Freshest-wins: the sweep after the newest ego state
    (the frame sync bundles next is the newest), from it. The pose is extrapolated at that ego's velocity and yaw
    rate."""
    pose = pose_matrix(det.meta["t"], det.meta["q"])
    ego = newest if newest is not None and mode != "sync" and newest.stamp_ns > det.stamp_ns else frame_ego
    if ego is None:
        return det.stamp_ns + period_ns, pose, np.zeros(3), 0.0
    v = np.asarray(ego.velocity, dtype=float)
    if ego is frame_ego:
        target = det.stamp_ns + period_ns
        base, base_stamp = pose, det.stamp_ns
    else:
        target = ego.stamp_ns + period_ns // 2
        base, base_stamp = pose_matrix(ego.pose.translation, ego.pose.rotation), ego.stamp_ns
    return (target, predict_pose(base, v, float(ego.yaw_rate), (target - base_stamp) * 1e-9), v,
            max(float(ego.speed), 0.0))


class CoordinatorStage:
    """Criticality records from the first frame on; plans once the rig is known (set_rig)."""

    def __init__(self, cfg, counter):
        self.counter = counter
        self.core: Optional[CoordinatorCore] = None
        self.period_ns = int(1e9 / cfg.sim.lidar_hz)
        self.egos: deque = deque()  # every ego state received, in stamp order, EGO_KEEP_S back
        self._stamps: deque = deque()

    def add_egos(self, egos) -> None:
        """Ego states as received (one not after the newest is dropped: ingest sends them in stamp order)."""
        for ego in egos:
            if ego is None or (self.egos and ego.stamp_ns <= self.egos[-1].stamp_ns):
                continue
            self.egos.append(ego)
            self._stamps.append(int(ego.stamp_ns))
            while self._stamps[-1] - self._stamps[0] > EGO_KEEP_S * 1e9:
                self.egos.popleft()
                self._stamps.popleft()

    @property
    def ego(self):
        """The newest ego state received (None: none yet)."""
        return self.egos[-1] if self.egos else None

    def ego_at(self, stamp_ns: int):
        """The newest ego state at or before stamp_ns (the oldest kept, for a stamp before all of them; None: none
        yet)."""
        if not self.egos:
            return None
        i = bisect.bisect_right(self._stamps, int(stamp_ns)) - 1
        return self.egos[max(i, 0)]

    def set_rig(self, cfg, rig) -> None:
        self.core = CoordinatorCore(cfg, rig)

    def criticality(self, det, cfg, config_version) -> tuple:
        """(record dict, health) of one frame's detections, judged with the ego's motion at the frame's stamp."""
        ego = self.ego_at(det.stamp_ns)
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
            step = core.plan(*next_frame_target(det, self.ego_at(det.stamp_ns), self.ego, self.period_ns,
                                                cfg.pipeline.mode), source_frame=frame)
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
