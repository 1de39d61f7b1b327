"""mandatory_lane: the mandatory set at sensor rate, beside the full frame (mmbev.stages.lane.mandatory). Takes the newest
LiDAR sweep straight from ingest (freshest wins, at most lane.rate_hz), decodes the braking cone and the objects
mandatory at that instant (the newest full frame's, moved by v*dt, and its own tracks) with the LiDAR-only model on
those windows only, and publishes them on detections/mandatory at Zenoh's top priority. It never waits for the full
frame: the optional stages run at a lower CPU priority (lane.optional_nice) and their output only refreshes the
objects it follows. Each message's meta: mandatory_latency_s (sensor exposure -> publish), stage_s (queue, compute),
the region (windows, decoded fraction)."""
from __future__ import annotations

import logging
import time

from mmbev.mesh import counters, decoders, servicekit
from mmbev.stages.lane.step import LaneStage
from mmbev.transport import topics

log = logging.getLogger("mmbev.mandatory_lane")


def add_arguments(p) -> None:
    servicekit.add_service_arguments(p)


def main(args, node=None) -> int:
    cfg = servicekit.service_config(args)
    run = cfg.lane.enabled and cfg.detector.kind == "learned"
    with servicekit.pipeline_stage("mandatory_lane", args, model=run, model_name=cfg.lane.model, node=node) as st:
        if st.rig is None:
            return 0
        if st.detector is None:  # lane off, or no learned LiDAR model: the fusion head publishes mandatory-first
            log.info("mandatory_lane: off (lane.enabled=%s, detector.kind=%s); idle", cfg.lane.enabled,
                     cfg.detector.kind)
            st.node.announce()
            while st.node.ok():
                st.status.maybe_publish(st.counter.counts)
                st.node.wait(0.5)
            return 0
        lane = LaneStage(st.detector, st.rig, st.counter)
        sweeps, ego_sub, full_sub = (decoders.subscriber(st.node, n)
                                     for n in ("sensor/lidar/LIDAR_TOP", "sensor/ego", "detections"))
        out = st.node.publisher(topics.topic("detections/mandatory"))
        st.node.announce()
        ego = None
        while st.node.ok():
            st.status.maybe_publish(st.counter.counts, [sweeps, ego_sub, full_sub])
            sweep = sweeps.recv(timeout=0.5)
            received_ns = time.time_ns()
            ego = ego_sub.poll() or ego
            if (full := full_sub.poll()) is not None:
                lane.observe_full(full)
            if sweep is None:
                continue
            det = lane.step(sweep, sweeps.last_header["m"], sweeps.valid, received_ns, sweeps.last_arrival_wall_ns,
                            ego, st.live.poll())
            if det is not None:
                out.put(det)
                counters.observe_mandatory(det.meta)
                st.counter.count("frames")
    return 0
