"""What every service process shares to start and run: its command line, config and logging, its node, the rig and
the services it waits for, the wall clock of a stage's arrivals, the live config, and pipeline_stage (all of it for
a model stage: priority, counters, detector, heartbeat). No algorithm lives here; the process's counters and
metrics are mesh.counters, its heartbeat mesh.heartbeat, its OS priority and heap mesh.resources, its detector
mesh.detectors."""
from __future__ import annotations

import argparse
import contextlib
import logging
import os
import time
from dataclasses import dataclass
from typing import Any, Optional

from mmbev.config.live import LiveConfig
from mmbev.config.schema import Config, load_config
from mmbev.mesh.counters import FrameCounter
from mmbev.mesh.detectors import load_detector
from mmbev.mesh.heartbeat import StatusReporter
from mmbev.mesh.resources import lower_priority, raise_priority

log = logging.getLogger("mmbev.service")


def add_service_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=None, help="config YAML (default configs/default.yaml)")
    p.add_argument("--profile", default=os.environ.get("MMBEV_PROFILE"), help="configs/profiles/NAME.yaml on top")
    p.add_argument("--mode", choices=("sync", "lockstep", "async"), default=None, help="override pipeline.mode")
    p.add_argument("--robot", default=None, help="override the robot id")
    p.add_argument("--standby", action="store_true",
                   help="a hot spare: load everything (the model too), then wait for SIGUSR1 before joining the "
                        "network (the supervisor's watchdog.standby)")


def service_config(args) -> Config:
    overrides: dict = {}
    if getattr(args, "mode", None):
        overrides.setdefault("pipeline", {})["mode"] = args.mode
    if getattr(args, "robot", None):
        overrides["robot"] = args.robot
    return load_config(args.config, profile=args.profile, overrides=overrides)


def setup_logging(service: str) -> None:
    logging.basicConfig(level=os.environ.get("MMBEV_LOG_LEVEL", "INFO"),
                        format=f"%(asctime)s {service} %(levelname)s %(name)s: %(message)s")


def now_ns() -> int:
    return time.time_ns()


def seconds_since(wall_ns) -> Optional[float]:
    """Seconds from a wall-clock stamp in ns (e.g. exposure_wall_ns) to now; None when the stamp is missing."""
    return None if wall_ns is None else (time.time_ns() - int(wall_ns)) * 1e-9


def stage_walls(sub, pickup_ns: int) -> list:
    """[arrival, pickup, publish] wall ns of one stage for the frame record; publish is filled in at the put."""
    arrival = sub.last_arrival_wall_ns
    return [int(arrival) if arrival is not None else int(pickup_ns), int(pickup_ns), 0]


def attach_live_config(node, cfg: Config, fetch_timeout_s: float = 0.5, fetch_window_s: float = 2.0) -> LiveConfig:
    """A config.live.LiveConfig wired to a node: subscribe to config/update first (so nothing is missed), then fetch
    the current version (latest value of `config`, answered by the control plane) so a restarted service starts
    with it. A session that has just opened may not reach the answering queryable yet, so the fetch is retried for
    fetch_window_s (the periodic announcement catches a service up later in any case)."""
    from mmbev.transport import topics
    # Each update carries the whole config, so only the newest matters: a ring of one (never backs up into zenoh,
    # even in a process that polls rarely) instead of the table's FIFO.
    live = LiveConfig(cfg, node.subscriber(topics.topic("config/update")), node.service)
    deadline = time.monotonic() + fetch_window_s
    while True:
        current = node.get_latest(topics.topic("config"), timeout=fetch_timeout_s)
        if current is not None:
            live.offer(current.meta)
            break
        if time.monotonic() >= deadline or not node.ok():
            break
        time.sleep(0.2)
    return live


RIG_RETRY_S = 1.0  # how often a stage asks for the calibration until a source answers


def wait_for_rig(node, beat=None):
    """The sensor rig from the calibration topic's latest value (asked again every second until a source answers),
    or None when the node is stopped first. beat(): the status heartbeat, every ask (a stage waiting for its source
    is alive and turning, not hung)."""
    from mmbev.core.sensors import rig_from_dict
    from mmbev.transport import topics
    from mmbev.mesh.decoders import decode_calibration
    while node.ok():
        t0 = time.monotonic()
        if beat is not None:
            beat()
        calib = node.get_latest(topics.topic("calibration"), timeout=RIG_RETRY_S, decoder=decode_calibration)
        if calib is not None:  # a reply that is not a rig was counted and dropped (Node.query_errors)
            return rig_from_dict(calib.meta["rig"])
        # with no queryable on the key yet, zenoh answers "no reply" at once: without this wait every stage spun
        # on queries (0.2-0.3 of a core each) while the hot spares loaded and ingest waited to stream
        node.wait(max(0.0, RIG_RETRY_S - (time.monotonic() - t0)))
    return None


@dataclass
class Stage:
    """What a pipeline stage starts with (pipeline_stage)."""
    cfg: Config
    counter: FrameCounter
    detector: Any  # mmbev.model.detector.Detector, or None on the classical path / for stages without a model
    node: Any  # mmbev.transport.runtime.Node, not yet announced
    live: LiveConfig
    status: StatusReporter
    rig: Any  # mmbev.core.sensors.Rig, or None when the node was stopped before calibration arrived

    def __iter__(self):  # cfg, counter, detector, node, live, status, rig = stage
        return iter((self.cfg, self.counter, self.detector, self.node, self.live, self.status, self.rig))


def newest_stamp(node, timeout_s: float = 1.0) -> Optional[int]:
    """The newest sensor stamp the running mesh has published detections for (latest-value queries of the full
    frame and of the mandatory set), or None on a fresh mesh."""
    from mmbev.transport import topics
    stamps = []
    for name in ("detections", "detections/mandatory"):
        try:
            msg = node.get_latest(topics.topic(name), timeout=timeout_s)
        except Exception:  # a query that fails is a mesh with nothing to say: start at the scene's own stamps
            msg = None
        if msg is not None and isinstance(getattr(msg, "stamp_ns", None), int):
            stamps.append(msg.stamp_ns)
    return max(stamps) if stamps else None


def wait_for_services(node, wanted: set, timeout_s: float) -> None:
    """Block until every service in `wanted` holds its liveliness token (logged every 10 s), or timeout_s passed
    (then go on, with a warning naming who is missing); then let the subscribers' links settle."""
    watcher = node.watch_alive()
    waited = 0.0
    while wanted and not watcher.wait_for(lambda alive: wanted <= alive, 10.0):
        waited += 10.0
        if waited >= timeout_s:
            log.warning("%s: streaming although %s not alive after %.0f s", node.service,
                        sorted(wanted - watcher.alive), waited)
            break
        log.info("%s: waiting for %s to come up before streaming (%.0f s)", node.service,
                 sorted(wanted - watcher.alive), waited)
    node.wait(0.5)


def open_node(name: str, cfg: Config, node=None, announce: bool = False):
    """A context manager yielding `node` as given (a test's fake, or one the caller owns) or a new Node."""
    if node is not None:
        return contextlib.nullcontext(node)
    from mmbev.transport.runtime import Node
    return Node(name, robot=cfg.robot, announce=announce)


@contextlib.contextmanager
def pipeline_stage(name: str, args, model: bool = False, model_name: Optional[str] = None, node=None):
    """The start every pipeline stage (sync, the encoders, the fusion head) shares: its config, a frame counter, the
    learned model when it runs one (loaded before liveliness is declared: "alive" means ready to work), the Node
    with its live config and status reporter, and the rig from the calibration topic. The stage subscribes, then
    calls node.announce(), so that ingest (which waits for every stage) streams only once all are listening.
    `node`: a Node (or a test's fake with the same methods) to run on instead of opening one."""
    cfg = service_config(args)
    raise_priority(cfg, name)  # the mandatory lane (a no-op for the other stages)
    counter = FrameCounter(name)
    detector = load_detector(cfg, name, model_name) if model else None
    with open_node(name, cfg, node) as node:
        lower_priority(cfg, name)  # after the session opened: its network threads keep the normal priority
        live = attach_live_config(node, cfg)
        status = StatusReporter(node, name, live=live, trim_s=cfg.detector.memory_trim_s if model else 0.0)
        yield Stage(cfg, counter, detector, node, live, status,
                    wait_for_rig(node, beat=lambda: status.maybe_publish(counter.counts)))
