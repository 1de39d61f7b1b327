"""coordinator: keeps the last detections with their velocities, computes their criticality against the ego's
motion, publishes the mandatory objects on their own topic, the criticality record, and the next frame's plan
(all latest-value queryable)."""
from __future__ import annotations

import logging

import numpy as np

from mmbev import servicekit
from mmbev.criticality import classify
from mmbev.geometry import quat_to_rotmat
from mmbev.live_recall import score_frame
from mmbev.sensors import CAMERAS
from mmbev.transport import messages, topics
from mmbev.transport.messages import Detections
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


def main(args) -> int:
    cfg = servicekit.service_config(args)
    counter = servicekit.FrameCounter("coordinator")
    with Node("coordinator", robot=cfg.robot) as node:
        live = servicekit.LiveConfig.attach(node, cfg)
        status = servicekit.StatusReporter(node, "coordinator", live=live)
        det_sub = node.subscriber(topics.topic("detections"))
        ego_sub = node.subscriber(topics.topic("sensor/ego"))
        truth_sub = node.subscriber(topics.topic("truth"), queue="fifo", depth=64)  # for live recall metrics
        truths: dict = {}  # sweep stamp -> GroundTruth (keyframes only)
        mandatory_pub = node.publisher(topics.topic("detections/mandatory"))
        crit_pub = node.publisher(topics.topic("criticality"))
        plan_pub = node.publisher(topics.topic("plan"))
        ego = None
        while node.ok():
            status.maybe_publish(counter.counts, [det_sub, ego_sub, truth_sub])
            det = det_sub.recv(timeout=0.5)
            e = ego_sub.poll()
            ego = e if e is not None else ego
            truths.update((t.stamp_ns, t) for t in iter(truth_sub.poll, None))
            while len(truths) > 64:  # no detections for a while: keep only the newest
                del truths[min(truths)]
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
            mandatory_pub.put(Detections(det.stamp_ns, mandatory, "global",
                                         servicekit.frame_meta(det.meta, mandatory=True)))
            crit_pub.put(messages.Message("criticality", det.stamp_ns, "global", meta=record))
            plan = {"for_frame": frame + 1, "sweeps": cfg.pipeline.sweeps, "cameras": list(CAMERAS),
                    "resolution": 1.0 / cfg.pipeline.image_reduce, "keyframe": False, "lidar_only": False}
            plan_pub.put(messages.Message("plan", det.stamp_ns, "ego", meta=plan))
            servicekit.observe_coordinator(record, plan, servicekit.seconds_since(det.meta.get("exposure_wall_ns")))
            truth = truths.pop(det.stamp_ns, None)
            for stamp in [s for s in truths if s < det.stamp_ns]:
                del truths[stamp]
            if truth is not None:
                servicekit.observe_recall(*score_frame(truth.boxes, det.boxes, det.meta["t"], det.meta["q"], v_ego,
                                                       speed, cfg))
            counter.count("frames")
    return 0
