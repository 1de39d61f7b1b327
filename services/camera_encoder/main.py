"""camera_encoder: camera BEV features of each bundle (mmbev.stages.camera.step: the learned camera branch on the
plan's shared-shape crops, or the classical IPM); with the LiDAR-only model there is nothing to encode and it idles."""
from __future__ import annotations

import logging
import time

from mmbev.mesh import decoders, servicekit
from mmbev.stages.camera.step import CameraEncoder
from mmbev.transport import topics

log = logging.getLogger("mmbev.camera_encoder")


def add_arguments(p) -> None:
    servicekit.add_service_arguments(p)


def main(args, node=None) -> int:
    with servicekit.pipeline_stage("camera_encoder", args, model=True, node=node) as st:
        if st.rig is None:
            return 0
        if st.detector is not None and not st.detector.uses_camera:
            log.info("camera_encoder: the LiDAR-only model has no camera branch; idle")
            st.node.announce()
            while st.node.ok():
                st.node.wait(0.5)
            return 0
        encoder = CameraEncoder(st.cfg, st.rig, st.detector, st.counter)
        bundles = decoders.subscriber(st.node, "bundle", st.cfg.pipeline.mode)
        out = st.node.publisher(topics.topic("feature/camera"))
        st.node.announce()  # alive once subscribed: ingest starts streaming when every stage is alive
        while st.node.ok():
            st.status.maybe_publish(st.counter.counts, [bundles])
            b = bundles.recv(timeout=0.5)
            if b is None:
                continue
            features = encoder.encode(b, st.live.poll(), servicekit.stage_walls(bundles, time.time_ns()))
            if features is not None:
                out.put(features)
                st.counter.count("frames")
    return 0
