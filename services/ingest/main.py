"""ingest: streams a source at real sensor rates and clocks, each sensor on its own topic, ground truth on its own.

Stamps stay the sensors' own (so ego-motion, velocities and sample tokens are the source's); each message also
carries `exposure_wall_ns`, the wall-clock instant of its exposure on the live timeline, from which every later
stage measures end-to-end latency.
"""
from __future__ import annotations

import logging
import time

from mmbev import servicekit
from mmbev.sensors import CameraFrame, EgoState, GroundTruth, LidarSweep, rig_to_dict, shifted
from mmbev.sources import open_source
from mmbev.transport import messages, topics
from mmbev.transport.runtime import Node

log = logging.getLogger("mmbev.ingest")


def add_arguments(p) -> None:
    servicekit.add_service_arguments(p)
    p.add_argument("--source", default="sim:urban", help="sim:SCENARIO | nuscenes:DIR")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--duration", type=float, default=0.0, help="seconds of source time; 0 = until the source ends")
    p.add_argument("--rate", type=float, default=1.0, help="replay speed factor (2 = twice real time)")
    p.add_argument("--wait-for", default=",".join(s for s in topics.SERVICES if s not in ("ingest", "control")),
                   help="comma-separated services to wait for before streaming (default: every pipeline stage, so "
                        "the first seconds of a scene are not lost while a stage still loads its model)")
    p.add_argument("--wait-timeout-s", type=float, default=180.0,
                   help="stream anyway after this long, with a warning naming who is missing")
    p.add_argument("--loop", type=int, default=1,
                   help="play the source this many times, 0 = until stopped; each pass is stamped one scene span "
                        "(plus one LiDAR period) after the last, so clocks stay monotonic and the world restarts")
    p.add_argument("--linger-s", type=float, default=1.0,
                   help="stay up this long after the source ends (its data stays readable; `mmbev up` stops it)")


def main(args) -> int:
    cfg = servicekit.service_config(args)
    if args.rate <= 0:
        raise SystemExit(f"--rate must be positive, got {args.rate}")
    if args.loop < 0:
        raise SystemExit(f"--loop must be 0 (until stopped) or a number of passes, got {args.loop}")
    source = open_source(args.source, args.seed, args.duration, cfg.sim.cache_dir)
    log.info("source %s", source.description)
    servicekit.raise_priority(cfg, "ingest")  # after any render: the replay stands in for the sensor drivers
    encoding = cfg.pipeline.image_encoding
    with Node("ingest", robot=cfg.robot) as node:
        cams = {ch: node.publisher(topics.camera_topic(ch)) for ch in source.reader.rig.cameras}
        lidar = node.publisher(topics.lidar_topic())
        ego = node.publisher(topics.topic("sensor/ego"))
        truth = node.publisher(topics.topic("truth"))
        calib = node.publisher(topics.topic("calibration"))
        live = servicekit.LiveConfig.attach(node, cfg)  # start-only values; reports the config version
        status = servicekit.StatusReporter(node, "ingest", live=live)
        calib.put(messages.Message("calibration", servicekit.now_ns(), "ego", meta={"rig": rig_to_dict(source.reader.rig)}))
        wanted = {s for s in args.wait_for.split(",") if s}
        watcher = node.watch_alive()
        waited = 0.0
        while wanted and not watcher.wait_for(lambda alive: wanted <= alive, 10.0):
            waited += 10.0
            if waited >= args.wait_timeout_s:
                log.warning("streaming although %s not alive after %.0f s", sorted(wanted - watcher.alive), waited)
                break
            log.info("waiting for %s to come up before streaming (%.0f s)", sorted(wanted - watcher.alive), waited)
        node.wait(0.5)  # let the subscribers' links settle
        scenes = [source.scene] if source.scene else source.reader.scenes
        s0, t0, sent, stopped = None, None, 0, False
        offset, last, passes = 0, None, 0
        while not stopped and (args.loop == 0 or passes < args.loop):
            first, pass_over = None, False
            for scene in scenes:
                sample_tokens = source.reader.sample_tokens(scene)
                for raw in source.reader.stream(scene, decode_images=encoding == "raw"):
                    if not node.ok():
                        stopped = True
                        break
                    first = raw.stamp_ns if first is None else first
                    if args.duration > 0 and raw.stamp_ns - first > args.duration * 1e9:
                        pass_over = True
                        break
                    msg = shifted(raw, offset)
                    if s0 is None:
                        s0, t0 = msg.stamp_ns, time.time_ns() + 200_000_000
                    last = msg.stamp_ns
                    exposure = t0 + int((msg.stamp_ns - s0) / args.rate)
                    delay = (exposure - time.time_ns()) * 1e-9
                    if delay > 0 and node.wait(delay):
                        stopped = True
                        break
                    # heartbeat while streaming: mmbev up's stall watch sees the source publish (edge ingest -> sync)
                    status.maybe_publish({"messages": sent, "lidar_sweeps": lidar.published, "pass": passes})
                    # ingest_wall_ns: when ingest got to it (the segment "ingest.late" of the latency breakdown)
                    meta = {"exposure_wall_ns": exposure, "ingest_wall_ns": time.time_ns()}
                    if isinstance(msg, GroundTruth):
                        truth.put_encoded(messages.encode_ground_truth(msg, meta))
                    elif isinstance(msg, LidarSweep):
                        if msg.is_key_frame and msg.sample_index is not None and msg.sample_index < len(sample_tokens):
                            meta["sample_token"] = sample_tokens[msg.sample_index]
                        lidar.put_encoded(messages.encode_lidar_sweep(msg, meta))
                    elif isinstance(msg, CameraFrame):
                        cams[msg.channel].put_encoded(messages.encode_camera_frame(msg, encoding, meta=meta))
                    elif isinstance(msg, EgoState):
                        ego.put_encoded(messages.encode_ego_state(msg, meta))
                    sent += 1
                if stopped or pass_over:
                    break
            passes += 1
            if first is None or last is None:
                break  # an empty source: nothing to loop
            offset = last + 100_000_000 - first  # the next pass starts one LiDAR period after this one ended
            if args.loop != 1:
                log.info("pass %d of the source done", passes)
        log.info("source finished: %d messages published (%d LiDAR sweeps)", sent, lidar.published)
        # The end-of-source record: `mmbev up` reads it to know how many frames the pipeline owes.
        status.maybe_publish({"done": True, "messages": sent, "lidar_sweeps": lidar.published,
                              "end_wall_ns": time.time_ns()}, force=True)
        node.wait(args.linger_s)  # samples still queued downstream may live in this process's shared memory
    return 0
