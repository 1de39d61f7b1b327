"""coordinator: the criticality of each frame's detections and the next frame's plan (mmbev.coordinator.step);
live recall of what the mesh publishes against ground truth (mmbev.evaluation.live). The mandatory detections
themselves leave from the mandatory lane (or the fusion head), as soon as they are decoded."""
from __future__ import annotations

import time

from mmbev.coordinator.step import CoordinatorStage
from mmbev.core.sensors import rig_from_dict
from mmbev.evaluation.live import LiveScorer
from mmbev.mesh import counters, decoders, heartbeat, resources, servicekit
from mmbev.transport import topics


def add_arguments(p) -> None:
    servicekit.add_service_arguments(p)


def _exposure(sub) -> int:
    wall = (sub.last_header or {}).get("m", {}).get("exposure_wall_ns")
    return int(wall) if isinstance(wall, int) else time.time_ns()


def main(args, node=None) -> int:
    cfg = servicekit.service_config(args)
    counter = counters.FrameCounter("coordinator")
    with servicekit.open_node("coordinator", cfg, node, announce=True) as node:
        resources.lower_priority(cfg, "coordinator")  # plans are for the full frame: optional work
        live = servicekit.attach_live_config(node, cfg)
        status = heartbeat.StatusReporter(node, "coordinator", live=live)
        det_sub, truth_sub, lane_sub, ego_sub = (decoders.subscriber(node, n) for n in (
            "detections", "truth", "detections/mandatory", "sensor/ego"))
        crit_pub, plan_pub = node.publisher(topics.topic("criticality")), node.publisher(topics.topic("plan"))
        stage, scorer, next_calib_try = CoordinatorStage(cfg, counter), LiveScorer(cfg), 0.0
        while node.ok():
            # the run's live recall so far ({bucket: [scored, matched]}) rides along: `mmbev up` prints it
            status.maybe_publish({**counter.counts, "live_recall": scorer.totals}, [det_sub, ego_sub, truth_sub, lane_sub])
            det = det_sub.recv(timeout=0.5)
            scorer.cfg = live.config
            egos = list(iter(ego_sub.poll, None))
            stage.add_egos(egos)
            scorer.feed(time.time_ns(), det, iter(lane_sub.poll, None), egos,
                        ((t, _exposure(truth_sub)) for t in iter(truth_sub.poll, None)))
            for _, objects, matched, _ in scorer.due(time.time_ns()):
                counters.observe_recall(objects, matched)
            if det is None:
                continue
            cfg = live.poll()  # thresholds as of this frame (the control plane may have changed them)
            if stage.core is None and time.monotonic() >= next_calib_try:  # camera ROIs need the rig
                calib = node.get_latest(topics.topic("calibration"), 0.5, decoders.decode_calibration)
                next_calib_try = time.monotonic() + 1.0
                if calib is not None:
                    stage.set_rig(cfg, rig_from_dict(calib.meta["rig"]))
            crit, plan = stage.step(det, cfg, live.version)
            crit_pub.put(crit)
            if plan is not None:
                plan_pub.put(plan)
                counters.observe_coordinator(crit.meta, plan.meta, det.meta.get("mandatory_latency_s"))
                counter.count("frames")
    return 0
