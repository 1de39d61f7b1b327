"""coordinator: keeps the last detections with their velocities (mmbev.coordination.CoordinatorCore's ObjectCache),
computes their criticality against the ego's motion, feeds the stage latencies measured in each frame's meta to the
budget planner, decides keyframes, and publishes the criticality record and the next frame's plan (ROIs ranked by
criticality, sweeps, resolution, cameras, LiDAR-only, slop window; latest-value queryable). The mandatory
detections themselves leave from the fusion head, as soon as they are decoded."""
from __future__ import annotations

import logging
import time

import numpy as np

from mmbev import servicekit
from mmbev.health import InputHealth
from mmbev.coordination import CoordinatorCore, pose_matrix, predict_pose
from mmbev.criticality import classify
from mmbev.geometry import quat_to_rotmat
from mmbev.live_recall import LiveScorer, publication_of
from mmbev.sensors import rig_from_dict
from mmbev.transport import messages, topics
from mmbev.transport.runtime import Node

log = logging.getLogger("mmbev.coordinator")


def add_arguments(p) -> None:
    servicekit.add_service_arguments(p)


def ego_frame_motion(boxes: list, t, q, ego_velocity_global: np.ndarray):
    """Object centres and velocities relative to the ego, in the ego frame (x forward, y left)."""
    r = quat_to_rotmat(q)
    centers = np.array([b.center for b in boxes], dtype=float).reshape(-1, 3)
    p = (centers - np.asarray(t, dtype=float)) @ r
    v_obj = np.array([np.nan_to_num(np.asarray(b.velocity, dtype=float)) for b in boxes]).reshape(-1, 2)
    v_rel_global = np.column_stack([v_obj - ego_velocity_global[:2], np.zeros(len(boxes))])
    v_rel = v_rel_global @ r
    return p[:, :2], v_rel[:, :2]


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


def _feed_scorer(scorer: LiveScorer, det, ego_sub, lane_sub, truth_sub, ego):
    """Everything that arrived since the last turn into the live scorer (truths with their exposure instant).
    Returns the newest ego state (the one ego subscription serves the scorer's history and the planner)."""
    if det is not None:
        scorer.add_publication("full", publication_of(det, time.time_ns()))
    while (m := lane_sub.poll()) is not None:
        if m.meta.get("lane") == "mandatory":  # the mandatory lane's outputs (as mmbev up scores them)
            scorer.add_publication("mandatory", publication_of(m, time.time_ns()))
    while (e := ego_sub.poll()) is not None:
        scorer.add_ego(e)
        ego = e
    while (t := truth_sub.poll()) is not None:
        wall = (truth_sub.last_header or {}).get("m", {}).get("exposure_wall_ns")
        scorer.add_truth(t, int(wall) if isinstance(wall, int) else time.time_ns())
    return ego


def main(args) -> int:
    cfg = servicekit.service_config(args)
    counter = servicekit.FrameCounter("coordinator")
    with Node("coordinator", robot=cfg.robot) as node:
        servicekit.lower_priority(cfg, "coordinator")  # plans are for the full frame: optional work
        live = servicekit.LiveConfig.attach(node, cfg)
        status = servicekit.StatusReporter(node, "coordinator", live=live)
        det_sub = node.subscriber(topics.topic("detections"))
        # Live recall metrics (live_recall.LiveScorer): each ground-truth keyframe against the newest full frame and
        # mandatory set published by its exposure instant. FIFO queues: every truth, ego state and lane output counts
        # (the ego FIFO's newest state is also the planner's).
        truth_sub = node.subscriber(topics.topic("truth"), queue="fifo", depth=64)
        lane_sub = node.subscriber(topics.topic("detections/mandatory"), queue="fifo", depth=64)
        ego_sub = node.subscriber(topics.topic("sensor/ego"), queue="fifo", depth=256)
        scorer = LiveScorer(cfg)
        # The rig: camera ROIs are projected through its calibration. Criticality needs none, so it is published
        # from the first frame on; plans start once the calibration is known (asked again every second).
        core, next_calib_try = None, 0.0
        period_ns = int(1e9 / cfg.sim.lidar_hz)
        crit_pub = node.publisher(topics.topic("criticality"))
        plan_pub = node.publisher(topics.topic("plan"))
        ego = None
        while node.ok():
            status.maybe_publish(counter.counts, [det_sub, ego_sub, truth_sub])
            scorer.cfg = live.config
            det = det_sub.recv(timeout=0.5)
            ego = _feed_scorer(scorer, det, ego_sub, lane_sub, truth_sub, ego)
            for _, objects, matched, _ in scorer.due(time.time_ns()):
                servicekit.observe_recall(objects, matched)
            if det is None:
                continue
            cfg = live.poll()  # thresholds as of this frame (the control plane may have changed them)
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
                mandatory, record = [], {"frame": frame, "objects": 0, "mandatory": 0, "geometry": 0, "safety": 0,
                                         "mandatory_ids": [], "min_ttc_s": None}
            record["ego_speed_mps"] = speed
            record["config_version"] = live.version
            health = InputHealth("coordinator")
            health.upstream(det.valid, det.meta, "the detections")
            health.require(ego is not None, "no ego state yet: the ego is taken as standing")
            if not health.valid:
                counter.count("invalid_input", f"frame {frame}: {health.summary()}")
            crit_pub.put(messages.Message("criticality", det.stamp_ns, "global", meta=health.stamp(record),
                                          valid=health.valid))
            if core is None and time.monotonic() >= next_calib_try:
                calib = node.get_latest(topics.topic("calibration"), timeout=0.5)
                next_calib_try = time.monotonic() + 1.0
                if calib is not None:
                    core = CoordinatorCore(cfg, rig_from_dict(calib.meta["rig"]))
            if core is None:
                counter.count("no_calibration", f"frame {frame}: no calibration yet, so no plan from it")
                continue
            core.configure(cfg)  # live values (criticality, sweeps, slop) into the ROIs and the planner
            try:
                core.observe(det.meta)
                core.update_cache(det.boxes, det.stamp_ns)
                step = core.plan(*next_frame_target(det, ego, period_ns, cfg.pipeline.mode), speed,
                                 source_frame=frame)
            except ValueError as err:  # a malformed frame record or box: counted, logged once, no plan from it
                counter.count("bad_detections", f"frame {frame}: {err}")
                continue
            plan_pub.put(messages.Message("plan", det.stamp_ns, "ego", meta=health.stamp(step.meta),
                                          valid=health.valid))
            if step.plan.frame < 20:  # the first plans' reasons, for the log
                log.info("plan %d (from frame %s): keyframe=%s full=%s sweeps=%d scale=%g lidar_only=%s; %s",
                         step.plan.frame, frame, step.plan.keyframe, step.plan.full_frame, step.plan.sweeps,
                         step.plan.resolution_scale, step.plan.lidar_only, step.plan.reasons)
            counter.count("keyframe_plans" if step.plan.keyframe else
                          "full_frame_plans" if step.plan.full_frame else "roi_plans")
            servicekit.observe_coordinator(record, step.meta, det.meta.get("mandatory_latency_s"))
            counter.count("frames")
    return 0
