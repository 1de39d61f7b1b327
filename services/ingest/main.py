"""ingest: streams a source at real sensor rates and clocks (mmbev.stages.ingest.replay), each sensor and the
ground truth on its own topic, stamped `exposure_wall_ns` (its instant on the live timeline) and `ingest_wall_ns`
(segment "ingest.late"); its status heartbeat feeds mmbev up's stall watch. A restart stamps after the mesh's newest
detections, so the stages take its sweeps instead of dropping them as out of order."""
from __future__ import annotations

import logging
import time
from mmbev.config.schema import ConfigError
from mmbev.core.sensors import CameraFrame, EgoState, GroundTruth, LidarSweep, rig_to_dict
from mmbev.mesh import heartbeat, resources, servicekit
from mmbev.stages.ingest import Replay, open_source
from mmbev.transport import messages, topics

log = logging.getLogger("mmbev.ingest")


def add_arguments(p) -> None:
    servicekit.add_service_arguments(p)
    Replay.add_arguments(p)


def main(args, node=None) -> int:
    cfg = servicekit.service_config(args)
    try:
        source = open_source(args.source, args.seed, args.duration, cfg.sim.cache_dir, sim=cfg.sim, stream=True)
        replay = Replay(source, args.duration, args.loop, args.rate, cfg.pipeline.image_encoding == "raw")
    except ValueError as err:  # a source that does not exist or cannot be read: a usage error, exit 2
        raise ConfigError(f"ingest: {err}") from None
    source.start()  # a sim scene not cached yet: render workers start (and render ahead) while the stages load
    resources.raise_priority(cfg, "ingest")  # the replay stands in for the sensor drivers (workers keep theirs)
    with servicekit.open_node("ingest", cfg, node, announce=True) as node:
        out = {LidarSweep: (node.publisher(topics.lidar_topic()), messages.encode_lidar_sweep),
               EgoState: (node.publisher(topics.topic("sensor/ego")), messages.encode_ego_state),
               GroundTruth: (node.publisher(topics.topic("truth")), messages.encode_ground_truth)}
        cams = {ch: node.publisher(topics.camera_topic(ch)) for ch in source.rig.cameras}
        status = heartbeat.StatusReporter(node, "ingest", live=servicekit.attach_live_config(node, cfg))
        node.publisher(topics.topic("calibration")).put(messages.Message(
            "calibration", servicekit.now_ns(), "ego", meta={"rig": rig_to_dict(source.rig)}))
        servicekit.wait_for_services(node, {s for s in args.wait_for.split(",") if s}, args.wait_timeout_s)
        sent, sweeps, _ = 0, out[LidarSweep][0], replay.start_after(servicekit.newest_stamp(node))
        for msg, exposure, extra in replay:
            delay = (exposure - time.time_ns()) * 1e-9
            if not node.ok() or (delay > 0 and node.wait(delay)):
                break
            status.maybe_publish({"messages": sent, "lidar_sweeps": sweeps.published, "pass": replay.passes,
                                  **replay.status})
            meta = {"exposure_wall_ns": exposure, "ingest_wall_ns": time.time_ns(), **extra}
            if isinstance(msg, CameraFrame):
                cams[msg.channel].put_encoded(messages.encode_camera_frame(msg, cfg.pipeline.image_encoding, meta=meta))
            else:
                pub, encode = out[type(msg)]
                pub.put_encoded(encode(msg, meta))
            sent += 1
        log.info("source finished: %d messages, %d sweeps, clock slip %.1fs", sent, sweeps.published, replay.slipped_s)
        source.close()  # then "done" (what mmbev up awaits), and stay while samples queued downstream may live in shm
        status.linger(node, args.linger_s, {"done": True, "messages": sent, "lidar_sweeps": sweeps.published,
                                            "end_wall_ns": time.time_ns(), **replay.status})
    return 0
