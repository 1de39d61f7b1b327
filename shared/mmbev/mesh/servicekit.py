"""What every service process shares: its command line, config, logging, the wall clock of exposures, and the
per-frame metadata that rides along with a frame from sync to the fusion head. No algorithm lives here.
"""
from __future__ import annotations

import argparse
import contextlib
import logging
import os
import threading
import time
from dataclasses import dataclass
from typing import Any, Optional

from mmbev import __version__
from mmbev.config.live import LiveConfig
from mmbev.config.schema import Config, load_config

log = logging.getLogger("mmbev.service")

# This process's Prometheus metrics (mmbev.mesh.metrics.ServiceMetrics), once start_metrics has run; None otherwise, and
# then every hook below is a no-op (unit tests, offline tools).
_metrics = None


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


def start_metrics(service: str, cfg: Config):
    """Create this process's metrics and serve /metrics on its configured port (config `metrics`; 0 = off).
    A port that is taken is logged and metrics stay in-process only: observability never stops a service."""
    global _metrics
    from mmbev.mesh.metrics import ServiceMetrics, metrics_port
    from mmbev.transport.topics import SERVICES
    _metrics = ServiceMetrics(service)
    mc = cfg.metrics
    port = metrics_port(service, mc.base_port, mc.ports.model_dump(), SERVICES)
    if port:
        try:
            _metrics.serve(port, mc.bind)
            log.info("%s: /metrics on http://%s:%d/metrics", service, mc.bind, port)
        except OSError as err:
            log.warning("%s: cannot serve /metrics on %s:%d (%s); metrics off", service, mc.bind, port, err)
    return _metrics


def metrics():
    """This process's ServiceMetrics (None before start_metrics): e.g. the control plane mounts
    `prometheus_client.make_asgi_app(registry=servicekit.metrics().registry)` at /metrics on its own port."""
    return _metrics


def observe_frame(meta: dict) -> None:
    """A finished frame's latency record (stage_s, e2e_latency_s, keyframe, sweeps, resolution) into the metrics."""
    if _metrics is not None:
        _metrics.observe_frame(meta)


def observe_mandatory(meta: dict) -> None:
    """One mandatory-lane output: its stages' seconds and its latency from sensor exposure to publish."""
    if _metrics is not None:
        _metrics.observe_frame({"stage_s": meta.get("stage_s", {})})
        _metrics.observe_mandatory_latency(meta.get("mandatory_latency_s"))


def observe_coordinator(record: dict, plan: dict, mandatory_latency_s: Optional[float] = None) -> None:
    """The coordinator's per-frame outputs: criticality counts, the plan's knobs, the mandatory set's latency."""
    if _metrics is not None:
        _metrics.observe_criticality(record)
        _metrics.observe_plan(plan)
        if mandatory_latency_s is not None:
            _metrics.observe_mandatory_latency(mandatory_latency_s)


def observe_recall(objects: dict, matched: dict) -> None:
    """One frame scored against ground truth (live_recall.score_frame) into the recall metrics."""
    if _metrics is not None:
        _metrics.observe_recall(objects, matched)


class FrameCounter:
    """Counts per outcome, logs the first of each kind once (bad input is counted and logged once, never fatal)."""

    def __init__(self, name: str):
        self.name = name
        self.counts: dict = {}

    def count(self, what: str, detail: Optional[str] = None) -> None:
        n = self.counts.get(what, 0) + 1
        self.counts[what] = n
        if _metrics is not None:
            _metrics.count(what)
        if n == 1 and detail:
            log.warning("%s: %s: %s (further ones are only counted)", self.name, what, detail)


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


class HeapTrimmer:
    """Hands the heap's free pages back to the OS (glibc's malloc_trim) at most every `period_s`, between frames.

    A model stage allocates tensors whose shapes change frame by frame (the plan's shared crop shape, the lane's
    spans, the point count); glibc's heap then fragments, its free space stays mapped, and the process's RSS
    creeps up for many minutes (measured: 430 -> 643 MB over 2000 random crop plans in one camera branch, and
    flat at ~500 MB with a trim every 50 frames). A fixed mmap threshold (MALLOC_MMAP_THRESHOLD_) would also cap
    it, but made every camera pass 1.8x slower by faulting its buffers in anew. Not glibc (musl, macOS): a no-op."""

    def __init__(self, period_s: float):
        self.period_s = float(period_s)
        self._last = time.monotonic()
        self._trim = None
        self.trims = 0
        if self.period_s > 0:
            try:
                import ctypes
                self._trim = ctypes.CDLL("libc.so.6").malloc_trim
                self._trim.argtypes, self._trim.restype = [ctypes.c_size_t], ctypes.c_int
            except (OSError, AttributeError):
                self._trim = None

    @property
    def active(self) -> bool:
        return self._trim is not None

    def maybe_trim(self) -> bool:
        if self._trim is None or time.monotonic() - self._last < self.period_s:
            return False
        self._trim(0)
        self._last = time.monotonic()
        self.trims += 1
        return True


class StatusReporter:
    """Publishes a service's counters on status/<service> every watchdog.heartbeat_s (queryable: `mmbev status`),
    with the software version, the config version it runs (when given its LiveConfig) and the last frame each
    input delivered.

    The service's loop calls maybe_publish() every turn with its counters; a heartbeat thread publishes the newest
    of them on the period, with loop_age_s (how long since the loop last turned). So a process that is stopped or
    hung as a whole falls silent within one period whatever its frames cost, and a loop stuck inside one call shows
    a growing loop_age_s while its heartbeat goes on: the stall watch tells the two apart
    (mmbev.mesh.supervisor.StallWatch)."""

    def __init__(self, node, service: str, period_s: Optional[float] = None, live: Optional[LiveConfig] = None,
                 trim_s: float = 0.0):
        from mmbev.config.schema import WatchdogConfig
        from mmbev.transport import topics
        self._pub = node.publisher(topics.status_topic(service))
        self._node = node
        self._service = service
        # the heartbeat the stall watch judges (watchdog.heartbeat_s of the config this service runs)
        self._period = period_s or (live.config.watchdog.heartbeat_s if live is not None else
                                    WatchdogConfig().heartbeat_s)
        self._live = live
        self._lock = threading.Lock()
        self._counters: dict = {}
        self._subscribers: tuple = ()
        self._tick = time.monotonic()
        self._thread: Optional[threading.Thread] = None
        self.heap = HeapTrimmer(trim_s)  # a model stage's (detector.memory_trim_s): see HeapTrimmer

    def maybe_publish(self, counters: dict, subscribers=(), force: bool = False) -> None:
        """The loop's turn: hand over its counters (published by the heartbeat; now when force) and its inputs
        (the live config's config/update subscriber is added here), each with what arrived, what was skipped unread
        and what was rejected, per reason."""
        updates = getattr(self._live, "_updates", None)
        if updates is not None and hasattr(updates, "topic") and all(s is not updates for s in subscribers):
            subscribers = [*subscribers, updates]
        if _metrics is not None:  # the scrape reads these subscribers' own counters
            _metrics.watch_subscribers(subscribers)
        with self._lock:
            self._counters, self._subscribers, self._tick = dict(counters), tuple(subscribers), time.monotonic()
        self.heap.maybe_trim()  # between frames, so no frame waits for it
        if force:
            self._publish()
        if self._thread is None:
            self._publish()  # the first status goes out at once: the watch's grace starts here
            self._thread = threading.Thread(target=self._beat, name=f"{self._service}-heartbeat", daemon=True)
            self._thread.start()

    def _beat(self) -> None:
        ok = getattr(self._node, "ok", lambda: True)
        stop = getattr(self._node, "stop_event", None)
        while ok():
            if stop.wait(self._period) if stop is not None else time.sleep(self._period):
                return
            try:
                self._publish()
            except Exception:  # the session is closing with the process: the heartbeat ends with it
                return

    def _publish(self) -> None:
        from mmbev.transport import messages
        with self._lock:
            counters, subscribers, tick = self._counters, self._subscribers, self._tick
        meta = {"service": self._service, "pid": os.getpid(), "version": __version__, "counters": counters,
                "loop_age_s": round(time.monotonic() - tick, 3)}
        if self._live is not None:
            meta["config"] = self._live.status()
        query_errors = getattr(self._node, "query_errors", None)
        if query_errors:  # latest-value replies (calibration, config, ...) that did not decode
            meta["query_errors"] = dict(query_errors)
        # per input: what arrived = read (decoded, or rejected per reason in decode_errors) + skipped unread by the
        # queue's policy (a ring of one superseding, a full FIFO of a DROP topic) + pending (not read yet)
        meta["inputs"] = {s.topic.name: {"received": s.received, "skipped": s.skipped,
                                         "decode_errors": dict(s.decode_errors), "pending": getattr(s, "pending", 0),
                                         "alive": s.alive, "last_frame": _last_frame(s)}
                          for s in subscribers}
        self._pub.put(messages.Message("status", time.time_ns(), self._service, meta=meta))


# The full frame's stages: everything the mandatory lane does not need (it reads the sensors from ingest directly).
OPTIONAL_STAGES = ("sync", "camera_encoder", "lidar_encoder", "fusion_head", "coordinator")


def lower_priority(cfg: Config, service: str) -> int:
    """With the mandatory lane on, an optional stage lowers its own CPU priority (lane.optional_nice), so the lane
    preempts it on a busy CPU (no privilege needed to lower one's own priority). Returns the nice level set.

    Linux keeps nice and the scheduling policy per thread, and new threads inherit them from their creator: call
    this on the main thread *after* the Node opened, so the compute (this thread, and the subscriber threads it
    starts later) runs low while Zenoh's own network threads, already running, keep the normal priority. Niced
    before the session opened, a starved stage's Zenoh threads missed their link keep-alives (lease 3 s) on a
    saturated machine, and a peer link between two optional stages was lost for good (the start-up stall)."""
    if service not in OPTIONAL_STAGES or not cfg.lane.enabled or cfg.lane.optional_nice <= 0:
        return 0
    try:
        level = os.nice(int(cfg.lane.optional_nice))
    except OSError as err:
        log.warning("%s: cannot lower the CPU priority (%s); it competes with the mandatory lane", service, err)
        return 0
    policy = "nice"
    if cfg.lane.optional_policy == "idle" and hasattr(os, "sched_setscheduler"):
        # SCHED_IDLE: this process runs only on CPU time the normal-priority ones (the lane, ingest) leave; a nice
        # level alone still takes ~10% of a shared core from the lane at every wake-up (measured: lane p95 2x)
        try:
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
            policy = "SCHED_IDLE"
        except (OSError, AttributeError) as err:
            log.warning("%s: cannot switch to SCHED_IDLE (%s); nice %d only", service, err, level)
    log.info("%s: optional work at nice %d, %s (the mandatory lane runs ahead of it)", service, level, policy)
    return level


def raise_priority(cfg: Config, service: str) -> str:
    """With the mandatory lane on, the lane and the sensor side take the CPU first (lane.realtime_priority):
    SCHED_FIFO where the OS allows it (root, CAP_SYS_NICE), else nice -10, else normal priority. The lane gets the
    priority itself; ingest, which stands in for the sensor drivers (a sensor does not publish late because the
    computer is busy), one above it: its bursts are short (~20% of a core) and each sweep it is late delays the
    lane by as much. Called before the process opens its Node, so the Zenoh threads inherit it. Returns what it
    got ("SCHED_FIFO 10", "nice -10", "normal"), logged once."""
    prio = int(cfg.lane.realtime_priority)
    if not cfg.lane.enabled or prio <= 0 or service not in ("mandatory_lane", "ingest"):
        return "normal"
    prio = min(prio + (1 if service == "ingest" else 0), 99)
    got, why = "normal", ""
    if hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
            got = f"SCHED_FIFO {prio}"
        except (OSError, AttributeError) as err:
            why = f"SCHED_FIFO not allowed ({err})"
    if got == "normal":
        try:
            os.setpriority(os.PRIO_PROCESS, 0, -10)
            got = "nice -10"
        except OSError as err:
            why += f"; nice -10 not allowed ({err})"
    if got == "normal":
        log.warning("%s: runs at normal priority (%s); on a busy CPU the optional stages' nice level is what keeps "
                    "it ahead (compose: cap_add SYS_NICE)", service, why.strip("; "))
    else:
        log.info("%s: %s (the optional stages run at nice %d)", service, got, cfg.lane.optional_nice)
    return got


# What a standby preloads (mmbev.mesh.supervisor: hot spares): the detector each model stage runs.
def standby_model(cfg: Config, service: str) -> Optional[str]:
    if cfg.detector.kind != "learned":
        return None
    if service in ("camera_encoder", "lidar_encoder", "fusion_head"):
        return cfg.detector.model
    if service == "mandatory_lane" and cfg.lane.enabled:
        return cfg.lane.model
    return None


_preloaded: dict = {}  # (service, model) -> the Detector a standby loaded before it took over


def standby(service: str, cfg: Config, poll_s: float = 0.5) -> bool:
    """A hot spare's start: load what the service needs (its detector, warmed up), then wait, off the network (no
    session, no liveliness, no metrics port), until the supervisor sends SIGUSR1 to make it the running process.
    Python handlers (not a blocked sigwait): torch's threads must never take the signal's default action.
    False: told to stop (SIGTERM / SIGINT) or orphaned before that."""
    model = standby_model(cfg, service)
    base = os.getpriority(os.PRIO_PROCESS, 0)
    reniced = _can_return_to(base) and _renice(19)  # load at the lowest priority: the running mesh comes first
    if model is not None:
        _preloaded[(service, model)] = load_detector(cfg, service, model)
    woken = threading.Event()
    got = {}

    def on_signal(signum, _frame):
        got["signal"] = signum
        woken.set()
    import signal as _signal
    old = {s: _signal.signal(s, on_signal) for s in (_signal.SIGUSR1, _signal.SIGTERM, _signal.SIGINT)}
    parent = os.getppid()
    log.info("%s: standby ready (%s), waiting to take over", service, model or "no model")
    ready_dir = os.environ.get("MMBEV_STANDBY_READY_DIR")
    if ready_dir:  # the supervisor holds the source until every spare is loaded (Supervisor.spares_pending)
        try:
            with open(os.path.join(ready_dir, f"{os.getpid()}.ready"), "w"):
                pass
        except OSError as err:
            log.warning("%s: could not mark the standby ready in %s: %s", service, ready_dir, err)
    while not woken.wait(poll_s):
        if os.getppid() != parent:  # the supervisor is gone: nobody will ever wake this spare
            return False
    for s, h in old.items():
        _signal.signal(s, h)
    if got.get("signal") == _signal.SIGUSR1:
        if reniced:
            _renice(base)
        log.info("%s: standby taking over", service)
        return True
    return False


def _can_return_to(nice: int) -> bool:
    """Whether this process may lower its nice value back to `nice` after raising it (root, or RLIMIT_NICE)."""
    import resource
    if os.geteuid() == 0:
        return True
    soft, _ = resource.getrlimit(resource.RLIMIT_NICE)
    return soft == resource.RLIM_INFINITY or 20 - soft <= nice


def _renice(nice: int) -> bool:
    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)
        return True
    except OSError:
        return False


def load_detector(cfg: Config, service: str, model: Optional[str] = None):
    """The learned detector this service runs (mmbev.model.detector.Detector), or None for the classical path: when the
    config asks for it (detector.kind = classical) or when the weights cannot be loaded, which is logged with the
    reason — the mesh keeps running on the classical proposer rather than not at all."""
    dc = cfg.detector
    if dc.kind == "classical":
        log.info("%s: classical detector (voxel proposer + camera IPM), as configured", service)
        return None
    from mmbev.model.detector import Detector
    from mmbev.model.weights import WeightsError
    model = model or dc.model
    if (service, model) in _preloaded:  # a standby that took over: loaded and warmed up already
        return _preloaded.pop((service, model))
    path = os.path.join(dc.weights_dir, f"{model}.pt") if dc.weights_dir else None
    from mmbev.model.backends import BackendError
    # what the config asks for, then what still runs when that cannot here (each fallback logged with its reason):
    # PyTorch instead of an unavailable backend, the CPU instead of a missing CUDA device
    tries = [dict(device=dc.device, precision=dc.precision, backend=dc.backend)]
    if dc.backend != "torch":
        tries.append(dict(tries[-1], backend="torch", precision="auto" if dc.precision == "int8" else dc.precision))
    if dc.device not in ("auto", "cpu"):
        tries.append(dict(tries[-1], device="cpu", precision="fp32"))
    try:
        for k, place in enumerate(tries):
            try:
                det = Detector(model, path, threads=dc.threads, engine_dir=dc.engine_dir,
                               gpu_memory_fraction=dc.gpu_memory_fraction, **place)
                break
            except BackendError as err:
                if k == len(tries) - 1:
                    raise
                log.error("%s: %s; trying %s", service, err, tries[k + 1])
        log.info("%s: detector %s", service, det.describe())
    except (WeightsError, OSError, ValueError, RuntimeError) as err:
        log.error("%s: cannot load the learned %s detector (%s); falling back to the classical one",
                  service, model, err)
        return None
    from mmbev.core.sensors import load_rig
    det.warm_up(load_rig() if service == "camera_encoder" else None)
    log.info("%s: learned %s detector (%s)", service, model, path or "shipped weights")
    return det


def _last_frame(sub) -> Optional[int]:
    header = sub.last_header or {}
    frame = (header.get("m") or {}).get("frame")
    return frame if isinstance(frame, int) else None


RIG_RETRY_S = 1.0  # how often a stage asks for the calibration until a source answers


def wait_for_rig(node):
    """The sensor rig from the calibration topic's latest value (asked again every second until a source answers),
    or None when the node is stopped first."""
    from mmbev.core.sensors import rig_from_dict
    from mmbev.transport import topics
    from mmbev.mesh.inputs import decode_calibration
    while node.ok():
        t0 = time.monotonic()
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
        yield Stage(cfg, counter, detector, node, live, status, wait_for_rig(node))
