"""lidar_encoder: BEV features of each bundle's points (mmbev.stages.lidar.step: the learned LiDAR branch, or
the classical occupancy grid and proposer), with ROI-aware voxelization under the bundle's plan."""
from __future__ import annotations

import time

from mmbev.mesh import decoders, servicekit
from mmbev.stages.lidar.step import LidarEncoder
from mmbev.transport import topics


def add_arguments(p) -> None:
    servicekit.add_service_arguments(p)


def main(args, node=None) -> int:
    with servicekit.pipeline_stage("lidar_encoder", args, model=True, node=node) as st:
        if st.rig is None:
            return 0
        encoder = LidarEncoder(st.rig, st.detector, st.counter)
        bundles = decoders.subscriber(st.node, "bundle", st.cfg.pipeline.mode)
        out = st.node.publisher(topics.topic("feature/lidar"))
        st.node.announce()  # alive once subscribed: ingest starts streaming when every stage is alive
        while st.node.ok():
            st.status.maybe_publish(st.counter.counts, [bundles])
            b = bundles.recv(timeout=0.5)
            if b is None:
                continue
            walls = servicekit.stage_walls(bundles, time.time_ns())
            out.put(encoder.encode(b, st.live.poll(), walls))
            st.counter.count("frames")
    return 0
