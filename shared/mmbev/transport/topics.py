"""The topic table: every key expression mm-bev uses, with its payload type, rate and quality of service.

Every service takes its keys from here (`key(topic, robot)`); nothing spells a key expression by hand. Keys live
under ``mmbev/<robot>/`` so several vehicles share one Zenoh network. The table is data, checked by
tests/unit/transport/test_topics.py (unique keys, sane rates, a codec for every payload type).

QoS vocabulary (kept as plain strings so this module imports no zenoh; runtime.py maps them):
- queue "latest": the subscriber keeps a ring of one (newest wins, never blocks the network thread) — sensor
  streams and everything the freshest-wins scheduler consumes. queue "fifo": a bounded FIFO of `depth` — commands,
  config updates and anything where every message counts.
- congestion "drop" for streams (a full link drops instead of stalling the producer), "block" for commands/config.
- priority: zenoh priority names; the mandatory detections get "real_time", the top one.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from mmbev.core.sensors import CAMERAS, LIDAR

ROOT = "mmbev"
DEFAULT_ROBOT = "ego"

# Every process of the system, in start order (the liveliness tokens and status topics are per service).
SERVICES: tuple[str, ...] = (
    "ingest", "sync", "camera_encoder", "lidar_encoder", "fusion_head", "coordinator", "mandatory_lane", "control",
)

QUEUES = ("latest", "fifo")
CONGESTION = ("drop", "block")
PRIORITIES = ("real_time", "interactive_high", "interactive_low", "data_high", "data", "data_low", "background")


@dataclass(frozen=True)
class Topic:
    name: str  # key suffix after mmbev/<robot>/, e.g. "sensor/camera/CAM_FRONT"
    payload: str  # payload type: a key of messages.CODECS
    rate_hz: Optional[float]  # expected publish rate; None for event-driven topics (config updates)
    queryable: bool = False  # the publisher also answers `get` with the latest value (late joiners)
    queue: str = "latest"  # "latest" (ring of one) | "fifo"
    depth: int = 1  # FIFO depth; 1 for "latest"
    congestion: str = "drop"  # "drop" | "block"
    priority: str = "data"
    express: bool = False  # skip batching: small, latency-critical messages
    group: str = ""  # family prefix for wildcard subscriptions ("sensor/camera"); "" when alone
    # the processes that publish it: services, or "up" (mmbev up's own config fallback). The Orin router's access
    # control lets a laptop client publish exactly what the laptop's services publish here (transport/acl.py).
    publishers: tuple = ()

    def key(self, robot: str = DEFAULT_ROBOT) -> str:
        return f"{ROOT}/{_check_robot(robot)}/{self.name}"


def _check_robot(robot: str) -> str:
    if not robot or any(ch in robot for ch in "/*$?#") or robot != robot.strip():
        raise ValueError(f"robot id {robot!r} must be a non-empty key chunk without '/', '*', '$', '?', '#'")
    return robot


def _build_table() -> dict[str, Topic]:
    topics: list[Topic] = []
    for cam in CAMERAS:
        topics.append(Topic(f"sensor/camera/{cam}", "camera_frame", 12.0, group="sensor/camera",
                            publishers=("ingest",)))
    topics.append(Topic(f"sensor/lidar/{LIDAR}", "lidar_sweep", 20.0, group="sensor/lidar", publishers=("ingest",)))
    topics += [
        Topic("sensor/ego", "ego_state", 50.0, priority="data_high", express=True, publishers=("ingest",)),
        Topic("truth", "ground_truth", 20.0, priority="data_low", publishers=("ingest",)),
        Topic("bundle", "bundle", 20.0, publishers=("sync",)),
        Topic("feature/camera", "camera_features", 20.0, group="feature", publishers=("camera_encoder",)),
        Topic("feature/lidar", "lidar_features", 20.0, group="feature", publishers=("lidar_encoder",)),
        Topic("detections", "detections", 20.0, queryable=True, priority="data_high", publishers=("fusion_head",)),
        # The mandatory set: from the mandatory lane at lane.rate_hz (or, with the lane off, from the fusion head
        # before each full frame); it must never wait behind optional work.
        Topic("detections/mandatory", "detections", 10.0, queryable=True, priority="real_time", express=True,
              publishers=("mandatory_lane", "fusion_head")),
        Topic("plan", "plan", 20.0, queryable=True, priority="interactive_high", express=True,
              publishers=("coordinator",)),
        Topic("criticality", "criticality", 20.0, queryable=True, priority="interactive_high", express=True,
              publishers=("coordinator",)),
        # the control plane owns the config; `mmbev up` serves it itself while no control plane is alive
        Topic("config", "config", 0.2, queryable=True, queue="fifo", depth=8, congestion="block",
              priority="interactive_low", publishers=("control", "up")),
        Topic("config/update", "config_update", None, queue="fifo", depth=16, congestion="block",
              priority="interactive_low", publishers=("control",)),
        Topic("calibration", "calibration", 0.2, queryable=True, queue="fifo", depth=4, congestion="block",
              priority="interactive_low", publishers=("ingest",)),
    ]
    for service in SERVICES:
        topics.append(Topic(f"status/{service}", "status", 2.0, queryable=True, priority="background",
                            group="status", publishers=(service,)))
    # the rendezvous router's heartbeat (mmbev.transport.router): the stall watch restarts a router gone silent
    topics.append(Topic("status/router", "status", 2.0, priority="background", group="status", publishers=("router",)))
    table = {}
    for t in topics:
        if t.name in table:
            raise ValueError(f"duplicate topic {t.name!r} in the topic table")
        table[t.name] = t
    return table


TOPICS: dict[str, Topic] = _build_table()


# ------------------------------------------------------------------------------------ subscriptions per mode
@dataclass(frozen=True)
class Subscription:
    """How one service reads one topic when it departs from the topic's own queue: per pipeline mode
    ("sync": lockstep replay, nothing skipped; "async"/"lockstep": freshest-wins), or in every mode (modes ())."""
    service: str
    topic: str
    queue: str
    depth: int
    modes: tuple = ()  # pipeline.mode values this line is for; () = every mode
    why: str = ""


SYNC_BACKLOG = "pipeline.sync_backlog"  # a depth read from the config (the sync baseline's replay backlog)

SUBSCRIPTIONS: tuple[Subscription, ...] = (
    # sync mode: every bundle through every stage in order, so each stage queues instead of taking the newest
    Subscription("sync", "sensor/lidar/LIDAR_TOP", "fifo", SYNC_BACKLOG, ("sync",), "every sweep, in order"),
    Subscription("sync", "sensor/camera/*", "fifo", SYNC_BACKLOG, ("sync",), "every image, in order"),
    Subscription("sync", "sensor/camera/*", "fifo", 16, ("async", "lockstep"),
                 "the intake picks the nearest image in the slop window, so recent ones are kept"),
    Subscription("sync", "plan", "fifo", 16, (), "keyframe plans must not be overwritten before they apply"),
    Subscription("sync", "detections", "fifo", 64, ("sync",), "lockstep: wait for this frame's detections"),
    Subscription("camera_encoder", "bundle", "fifo", 64, ("sync",), "every bundle"),
    Subscription("lidar_encoder", "bundle", "fifo", 64, ("sync",), "every bundle"),
    Subscription("fusion_head", "feature/lidar", "fifo", 64, ("sync",), "every frame"),
    Subscription("fusion_head", "feature/camera", "fifo", 16, (),
                 "camera features are matched to their LiDAR frame, which may come later"),
    # the coordinator's live scorer counts every truth, ego state and lane output; its newest ego is the planner's
    Subscription("coordinator", "truth", "fifo", 64, (), "every ground-truth keyframe is scored"),
    Subscription("coordinator", "detections/mandatory", "fifo", 64, (), "every lane output is scored"),
    Subscription("coordinator", "sensor/ego", "fifo", 256, (), "the ego history moves boxes to keyframe instants"),
    # mmbev up (supervisor, recorder, live scoring): it records every output and watches every status
    Subscription("up", "detections", "fifo", 100000, (), "the run's record keeps every frame"),
    Subscription("up", "detections/mandatory", "fifo", 100000, (), "the run's record keeps every lane output"),
    Subscription("up", "truth", "fifo", 100000, (), "every ground-truth keyframe is scored"),
    Subscription("up", "status/*", "fifo", 64, (), "every heartbeat feeds the stall watch"),
    # a config update carries the whole config, so only the newest matters: a ring of one that never backs up
    Subscription("*", "config/update", "latest", 1, (), "each update is the whole config"),
)


# Publishers whose congestion depends on the mode: (topic, modes, congestion).
CONGESTION_BY_MODE: tuple = (
    ("bundle", ("sync",), "block"),  # the sync baseline skips nothing: a full link stalls sync, not drops a bundle
)


def congestion(name: str, mode: Optional[str] = None) -> str:
    """The congestion control a publisher of `name` uses in pipeline `mode`."""
    for t, modes, c in CONGESTION_BY_MODE:
        if t == name and mode in modes:
            return c
    return topic(name).congestion


def _topic_matches(pattern: str, name: str) -> bool:
    return pattern == name or (pattern.endswith("/*") and name.startswith(pattern[:-1]) and name != pattern[:-2])


def subscription(service: str, name: str, mode: Optional[str] = None) -> tuple:
    """(queue, depth) for `service` reading topic `name` in pipeline `mode`: the most specific SUBSCRIPTIONS line
    (this mode before every mode, this service before "*"), else the topic's own queue. depth may be SYNC_BACKLOG,
    a config path the caller resolves."""
    t = topic(name)
    best, rank = None, None
    for s in SUBSCRIPTIONS:
        if s.service not in (service, "*") or not _topic_matches(s.topic, t.name):
            continue
        if s.modes and mode not in s.modes:
            continue
        r = (bool(s.modes), s.service == service)
        if rank is None or r > rank:
            best, rank = s, r
    return (best.queue, best.depth) if best is not None else (t.queue, t.depth)


def topic(name: str) -> Topic:
    """The table entry for `name` ("sensor/ego", "detections/mandatory", ...)."""
    try:
        return TOPICS[name]
    except KeyError:
        raise KeyError(f"unknown topic {name!r}; the table has: {', '.join(TOPICS)}") from None


def camera_topic(channel: str) -> Topic:
    return topic(f"sensor/camera/{channel}")


def lidar_topic(channel: str = LIDAR) -> Topic:
    return topic(f"sensor/lidar/{channel}")


def status_topic(service: str) -> Topic:
    return topic(f"status/{service}")


def key(name_or_topic, robot: str = DEFAULT_ROBOT) -> str:
    t = name_or_topic if isinstance(name_or_topic, Topic) else topic(name_or_topic)
    return t.key(robot)


def group_topics(group: str) -> tuple[Topic, ...]:
    members = tuple(t for t in TOPICS.values() if t.group == group)
    if not members:
        raise KeyError(f"unknown topic group {group!r}")
    return members


def group_key(group: str, robot: str = DEFAULT_ROBOT) -> str:
    """Wildcard key for a whole family, e.g. every camera: mmbev/ego/sensor/camera/*."""
    group_topics(group)
    return f"{ROOT}/{_check_robot(robot)}/{group}/*"


def topic_of_key(key_expr: str, robot: str = DEFAULT_ROBOT) -> Topic:
    """Map a received concrete key back to its table entry (for wildcard subscribers)."""
    prefix = f"{ROOT}/{_check_robot(robot)}/"
    if not str(key_expr).startswith(prefix):
        raise KeyError(f"key {key_expr!r} is not under {prefix!r}")
    return topic(str(key_expr)[len(prefix):])


def alive_key(service: str, robot: str = DEFAULT_ROBOT) -> str:
    """Liveliness token key of one service; `alive_key("*")` matches all of them."""
    if service != "*" and service not in SERVICES:
        raise ValueError(f"unknown service {service!r}; services are {', '.join(SERVICES)}")
    return f"{ROOT}/{_check_robot(robot)}/alive/{service}"


# Not a topic: the one payload a service of BULK_PAYLOADS sends as it starts, to set up its shared-memory pool before
# its first real message (transport.runtime.prime_shared_memory); every node and the router subscribe and drop it. A
# verbatim chunk ("@..."): no `*` or `**` subscription (a recorder, a viewer, a laptop client) matches it, only the
# sinks that name it.
SHM_PRIME = "@shm_prime"
# Payloads of hundreds of kB to MB: the only ones zenoh sends through shared memory, so the services that publish them
# are the ones whose first message would otherwise set the pool up (the others never make one).
BULK_PAYLOADS = frozenset({"lidar_sweep", "camera_frame", "bundle", "camera_features", "lidar_features"})


def publishes_bulk(service: str) -> bool:
    """Whether `service` publishes a topic of BULK_PAYLOADS (per the table's publishers)."""
    return any(service in t.publishers and t.payload in BULK_PAYLOADS for t in TOPICS.values())


def shm_prime_key(robot: str = DEFAULT_ROBOT) -> str:
    """Key of the shared-memory priming payload; `shm_prime_key("*")`: every robot's (the router's sink)."""
    return f"{ROOT}/{'*' if robot == '*' else _check_robot(robot)}/{SHM_PRIME}"


def service_of_alive_key(key_expr: str, robot: str = DEFAULT_ROBOT) -> str:
    prefix = f"{ROOT}/{_check_robot(robot)}/alive/"
    key_expr = str(key_expr)
    if not key_expr.startswith(prefix):
        raise KeyError(f"key {key_expr!r} is not a liveliness key under {prefix!r}")
    return key_expr[len(prefix):]
