"""fusion_head: joins each frame's LiDAR and camera features and decodes its boxes (mmbev.stages.fusion.step):
waits for the frame's camera features up to pipeline.camera_deadline_s, else decodes LiDAR-only; boxes leave in
the global frame with tracked velocities and the frame's latency record. With the mandatory lane off, the frame's
mandatory set leaves first on detections/mandatory (pipeline.mandatory_first)."""
from __future__ import annotations

import time

from mmbev.coordinator.coordination import lane_active, mandatory_first_decode
from mmbev.mesh import counters, decoders, servicekit
from mmbev.stages.fusion.step import FusionHead
from mmbev.transport import topics


def add_arguments(p) -> None:
    servicekit.add_service_arguments(p)


def main(args, node=None) -> int:
    with servicekit.pipeline_stage("fusion_head", args, model=True, node=node) as st:
        if st.rig is None:
            return 0
        cfg, n = st.cfg, st.node
        # With the mandatory lane on it publishes detections/mandatory at sensor rate and this stage sends full
        # frames only (one publisher per topic, so the newest mandatory message is always the freshest one).
        mandatory = n.publisher(topics.topic("detections/mandatory")) if not lane_active(cfg) else None
        head = FusionHead(cfg, st.rig, st.detector, st.counter,
                          mandatory.put if mandatory is not None and mandatory_first_decode(cfg) else None)
        lidar_sub = decoders.subscriber(n, "feature/lidar", cfg.pipeline.mode)
        cam_sub = decoders.subscriber(n, "feature/camera", cfg.pipeline.mode)
        out = n.publisher(topics.topic("detections"))
        n.announce()  # alive once subscribed: ingest starts streaming when every stage is alive
        beat = lambda: st.status.maybe_publish(st.counter.counts, [lidar_sub, cam_sub])  # noqa: E731
        while n.ok():
            beat()
            lf = lidar_sub.recv(timeout=0.5)
            if lf is None:
                continue
            walls = servicekit.stage_walls(lidar_sub, time.time_ns())
            cfg = st.live.poll()  # the config as of this frame: camera deadline and reuse, criticality thresholds
            t_wait = time.perf_counter()
            head.cameras.wait(lf.meta.get("frame"), t_wait + head.camera_deadline_s(lf, cfg),
                              lambda t: cam_sub.recv(timeout=t), cam_sub.poll, beat)
            det = head.fuse(lf, cfg, time.perf_counter() - t_wait, walls)
            if det is not None:
                out.put(det)
                counters.observe_frame(det.meta)
                st.counter.count("frames")
    return 0
