"""The process table: every service of the mesh, its start order and restart policy, and what the stall watch
reads of each (its primary input, the pipeline's edges). Like openpilot's process_config, the whole topology is one
table; `mmbev up` (mesh.run.run_up) starts it on this machine, supervised, and the services find each other through
a local rendezvous router (configs/zenoh/workstation.json5).
"""
from __future__ import annotations

import socket
from dataclasses import dataclass


def up_queue(name: str) -> dict:
    """The queue `mmbev up` reads a topic with, from the topic table (topics.SUBSCRIPTIONS, service "up")."""
    from mmbev.transport import topics
    queue, depth = topics.subscription("up", name)
    return {"queue": queue, "depth": depth}


@dataclass(frozen=True)
class ProcessSpec:
    name: str
    restart: bool = True  # restart when it exits with an error
    source: bool = False  # the data source: its clean exit means the run's input has ended


# Start order: the router first, consumers before producers, the source last (it also waits for sync).
PROCESSES: tuple[ProcessSpec, ...] = (
    ProcessSpec("control"),  # first: the config owner, so the services find the current version at start
    ProcessSpec("coordinator"),
    ProcessSpec("mandatory_lane"),  # beside the full frame: the braking cone and mandatory objects at sensor rate
    ProcessSpec("fusion_head"),
    ProcessSpec("lidar_encoder"),
    ProcessSpec("camera_encoder"),
    ProcessSpec("sync"),
    ProcessSpec("ingest", source=True),
)


# `mmbev up --record` / `--view`: the recorder and the live viewer at the lowest priority, below the optional full
# frame (lane.optional_nice), so they take only the CPU the mesh leaves and catch up from their queues (at the full
# frame's level they slowed a 2-core machine's mesh: e2e p50 x1.16, p95 x1.32; `make bench-record`)
RECORDER_NICE = 19


# What the stall watch reads as each pipeline stage's own input (a stage whose input flows must make progress).
PRIMARY_INPUT = {"sync": "sensor/lidar/LIDAR_TOP", "lidar_encoder": "bundle", "camera_encoder": "bundle",
                 "fusion_head": "feature/lidar", "coordinator": "detections",
                 "mandatory_lane": "sensor/lidar/LIDAR_TOP"}


# Watched on their heartbeat alone (no pipeline input): the control plane and the rendezvous router.
HEARTBEAT_ONLY = ("control", "router")


# (producer, its output counter, consumer): when the producer's output flows, the consumer's input must too.
PIPELINE_EDGES = (("ingest", "lidar_sweeps", "sync"), ("ingest", "lidar_sweeps", "mandatory_lane"),
                  ("sync", "bundles", "lidar_encoder"), ("lidar_encoder", "frames", "fusion_head"),
                  ("fusion_head", "frames", "coordinator"))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def port_free(host: str, port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def python_argv_module(module: str, *args: str) -> list:
    import sys
    return [sys.executable, "-m", module, *args]
