"""mandatory_lane: the mandatory set at sensor rate, beside the full frame (mmbev.mandatory_lane). Takes the newest
LiDAR sweep straight from ingest (freshest wins, at most lane.rate_hz), decodes the braking cone and the objects
mandatory at that instant (the newest full frame's, moved by v*dt, and its own tracks) with the LiDAR-only model on
those windows only, and publishes them on detections/mandatory at Zenoh's top priority. It never waits for the full
frame: the optional stages run at a lower CPU priority (lane.optional_nice) and their output only refreshes the
objects it follows. Each message's meta: mandatory_latency_s (sensor exposure -> publish), stage_s (queue, compute),
the region (windows, decoded fraction)."""
from __future__ import annotations

import logging
import time

import numpy as np

from mmbev import servicekit
from mmbev.health import InputHealth
from mmbev.mandatory_lane import MandatoryLane, sweep_points_ego
from mmbev.transport import topics
from mmbev.transport.messages import Detections

log = logging.getLogger("mmbev.mandatory_lane")


def add_arguments(p) -> None:
    servicekit.add_service_arguments(p)


def main(args) -> int:
    cfg0 = servicekit.service_config(args)
    run = cfg0.lane.enabled and cfg0.detector.kind == "learned"
    with servicekit.pipeline_stage("mandatory_lane", args, model=run, model_name=cfg0.lane.model) as st:
        cfg, counter, detector, node, live, status, rig = st
        if rig is None:
            return 0
        if detector is None:  # lane off, or no learned LiDAR model: the fusion head publishes mandatory-first
            log.info("mandatory_lane: off (lane.enabled=%s, detector.kind=%s); idle", cfg.lane.enabled,
                     cfg.detector.kind)
            node.announce()
            while node.ok():
                status.maybe_publish(counter.counts)
                time.sleep(0.5)
            return 0
        lane = MandatoryLane(detector)
        to_ego = rig["LIDAR_TOP"].sensor_to_ego
        sweeps = node.subscriber(topics.lidar_topic())
        ego_sub = node.subscriber(topics.topic("sensor/ego"))
        full_sub = node.subscriber(topics.topic("detections"))
        out = node.publisher(topics.topic("detections/mandatory"))
        node.announce()
        ego, last_stamp, seq = None, None, 0
        while node.ok():
            status.maybe_publish(counter.counts, [sweeps, ego_sub, full_sub])
            sweep = sweeps.recv(timeout=0.5)
            received_ns = time.time_ns()
            ego = ego_sub.poll() or ego
            full = full_sub.poll()
            if full is not None:
                lane.observe(full.boxes, full.stamp_ns)
            if sweep is None:
                continue
            cfg = live.poll()
            if last_stamp is not None and sweep.stamp_ns <= last_stamp:
                counter.count("out_of_order_sweep", f"sweep stamp {sweep.stamp_ns} not after {last_stamp}")
                continue
            if last_stamp is not None and (sweep.stamp_ns - last_stamp) * 1e-9 < 0.9 / cfg.lane.rate_hz:
                counter.count("rate_skipped")
                continue
            exposure_ns = int(sweeps.last_header["m"].get("exposure_wall_ns", sweep.stamp_ns))
            ingest_ns = sweeps.last_header["m"].get("ingest_wall_ns")
            ingest_ns = int(ingest_ns) if isinstance(ingest_ns, int) and ingest_ns >= exposure_ns else exposure_ns
            v_ego = np.asarray(ego.velocity, float) if ego is not None else np.zeros(3)
            speed = float(ego.speed) if ego is not None else 0.0
            pose = sweep.ego_pose
            try:
                result = lane.step(sweep_points_ego(sweep.points, to_ego), sweep.stamp_ns, pose.translation,
                                   pose.rotation, v_ego, speed, cfg)
            except ValueError as err:  # a malformed cache or pose: counted, logged once, the lane goes on
                counter.count("bad_input", f"sweep {sweep.stamp_ns}: {err}")
                continue
            last_stamp = sweep.stamp_ns
            now = time.time_ns()
            arrival = sweeps.last_arrival_wall_ns or received_ns
            stage = {"lane_ingest": (ingest_ns - exposure_ns) * 1e-9, "lane_transport": (arrival - ingest_ns) * 1e-9,
                     "lane_queue": (received_ns - arrival) * 1e-9,
                     **result.stage_s}
            meta = {"frame": seq, "lane": "mandatory", "exposure_wall_ns": exposure_ns, "output_wall_ns": now,
                    "mandatory_latency_s": (now - exposure_ns) * 1e-9, "stage_s": stage,
                    "t": [float(v) for v in pose.translation], "q": [float(v) for v in pose.rotation],
                    "windows": len(result.windows), "decode_fraction": result.fraction,
                    "mandatory_objects_followed": result.mandatory_objects, "full_frame_stamp_ns": lane.cache.stamp_ns,
                    "sample_token": sweeps.last_header["m"].get("sample_token", "")}
            health = InputHealth("mandatory_lane")
            health.upstream(sweeps.valid, sweeps.last_header["m"], "the LiDAR sweep")
            health.require(ego is not None, "no ego state yet: the braking cone of a standing ego")
            if not health.valid:
                counter.count("invalid_input", f"sweep {sweep.stamp_ns}: {health.summary()}")
            out.put(Detections(sweep.stamp_ns, result.boxes, "global", health.stamp(meta), valid=health.valid))
            servicekit.observe_mandatory(meta)
            counter.count("frames")
            seq += 1
    return 0
