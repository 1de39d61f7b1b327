"""The Zenoh runtime every mm-bev service uses — the ONLY module of the project that imports zenoh.

    with Node("coordinator", robot=cfg.robot) as node:
        detections = node.subscriber(topics.topic("detections"))
        plan_out = node.publisher(topics.topic("plan"))        # queryable topic: also answers late joiners
        while node.ok():
            det = detections.recv(timeout=0.2)                  # None on timeout; bad messages counted + dropped
            if det is not None:
                plan_out.put(make_plan(det, valid=detections.all_checks()))

Threads: zenoh delivers into a RingChannel(LATEST_SLACK) (latest-only topics) or FifoChannel(depth) (FIFO
topics); one reader thread per subscriber blocks in the channel's recv() (which releases the GIL), stamps the
arrival, keeps the ring of one of a latest-only topic (counting what it supersedes) and hands the raw
sample to the consumer. Decoding happens in the consumer's recv(), so skipped stale samples cost nothing and no
Python work ever runs on zenoh's network threads except the microsecond-sized queryable/liveliness callbacks.

Shutdown: SIGTERM/SIGINT set `node.stop_event`; leaving the `with` block undeclares everything and closes the
session (DESIGN 7: a process with subscribers that exits without session.close() can hang).
"""
from __future__ import annotations

import collections
import dataclasses
import json
import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Callable, Optional, Sequence, Union

import zenoh

from mmbev.core.sensors import CONFIG_DIR
from mmbev.transport import messages
from mmbev.transport import topics
from mmbev.transport.messages import DecodeError, Encoded
from mmbev.transport.topics import Topic

log = logging.getLogger("mmbev.transport")

ZENOH_CONFIG_DIR = CONFIG_DIR / "zenoh"
DEFAULT_PROFILE = "workstation"
ENV_PROFILE = "MMBEV_ZENOH_CONFIG"  # profile name (configs/zenoh/<name>.json5) or a path to a json5 file
ENV_LISTEN = "MMBEV_ZENOH_LISTEN"  # comma-separated endpoints replacing listen/endpoints
ENV_CONNECT = "MMBEV_ZENOH_CONNECT"  # comma-separated endpoints replacing connect/endpoints
ENV_CERTS = "MMBEV_ZENOH_CERTS"  # the folder a profile's relative TLS file names are in (deploy/make-certs.sh)
TLS_FILES = ("root_ca_certificate", "listen_certificate", "listen_private_key", "connect_certificate",
             "connect_private_key")

# DESIGN 7: a busy pure-Python thread delays delivery by the 5 ms default switch interval; 0.5 ms keeps it < 1 ms.
SWITCH_INTERVAL_S = 0.0005
# Samples zenoh may hold for a latest-only subscriber whose reader thread has not pulled them yet (see
# TopicSubscriber): every one of them is still counted, received and skipped; only beyond it does zenoh drop (a DROP
# topic) or hold the sender back (a BLOCK topic).
LATEST_SLACK = 64


def config_path(profile: Union[str, Path, None] = None) -> Path:
    profile = profile or os.environ.get(ENV_PROFILE) or DEFAULT_PROFILE
    path = Path(profile)
    if path.suffix != ".json5":
        path = ZENOH_CONFIG_DIR / f"{profile}.json5"
    if not path.is_file():
        known = sorted(p.stem for p in ZENOH_CONFIG_DIR.glob("*.json5"))
        raise FileNotFoundError(f"zenoh config {path} not found; profiles: {known}")
    return path


def _endpoints(value: Union[str, Sequence[str], None]) -> Optional[list]:
    if value is None:
        return None
    items = [e.strip() for e in value.split(",")] if isinstance(value, str) else [str(e).strip() for e in value]
    items = [e for e in items if e]
    for e in items:
        if "/" not in e:
            raise ValueError(f"zenoh endpoint {e!r} must look like tcp/127.0.0.1:7447")
    return items


def _tls_files(cfg: zenoh.Config, source: Path, certs: Union[str, Path, None]) -> None:
    """Make the config's TLS file names absolute and check the files are there: a relative name is in the
    certificate folder (`certs`, else MMBEV_ZENOH_CERTS). zenoh itself would report a missing or unreadable file
    only as a connect timeout, or not at all until a client dials in."""
    folder = None
    for name in TLS_FILES:
        value = json.loads(cfg.get_json(f"transport/link/tls/{name}"))
        if value is None:
            continue
        where = f"transport.link.tls.{name} of {source}"
        path = Path(value).expanduser()
        if not path.is_absolute():
            if folder is None:
                raw = str(certs) if certs is not None else os.environ.get(ENV_CERTS, "")
                if not raw:
                    raise ValueError(f"{where} is {value!r}, a file in the certificate folder: set {ENV_CERTS}="
                                     f"<folder> (deploy/make-certs.sh makes a test CA and the certificates)")
                folder = Path(raw).expanduser()
                if not folder.is_dir():
                    raise FileNotFoundError(f"certificate folder {folder} ({ENV_CERTS}) not found")
            path = folder / path
        if not path.is_file():
            raise FileNotFoundError(f"zenoh TLS file {path} not found ({where}); deploy/make-certs.sh makes one")
        with open(path, "rb") as f:  # unreadable (a key's mode 600 for another user) fails here, naming the file
            pem = f.read(1 << 16)
        if b"-----BEGIN " not in pem:
            raise ValueError(f"zenoh TLS file {path} ({where}) is not PEM (no -----BEGIN line)")
        cfg.insert_json5(f"transport/link/tls/{name}", json.dumps(str(path.resolve())))


def zenoh_config(profile: Union[str, Path, None] = None, *, listen: Union[str, Sequence[str], None] = None,
                 connect: Union[str, Sequence[str], None] = None, mode: Optional[str] = None,
                 shared_memory: Optional[bool] = None, overrides: Optional[dict] = None,
                 certs: Union[str, Path, None] = None) -> zenoh.Config:
    """A zenoh Config from configs/zenoh/<profile>.json5, then the environment, then the arguments.

    listen/connect replace the file's endpoint lists (arguments win over MMBEV_ZENOH_LISTEN/_CONNECT);
    `overrides` maps zenoh config paths ("transport/link/tx/lease") to JSON-able values; `certs` is the folder
    relative TLS file names are in (default MMBEV_ZENOH_CERTS; the two-host profiles orin/laptop need one).
    """
    source = config_path(profile)
    cfg = zenoh.Config.from_file(str(source))
    listen = _endpoints(listen) if listen is not None else _endpoints(os.environ.get(ENV_LISTEN))
    connect = _endpoints(connect) if connect is not None else _endpoints(os.environ.get(ENV_CONNECT))
    if mode is not None:
        if mode not in ("peer", "router", "client"):
            raise ValueError(f"zenoh mode must be peer, router or client, got {mode!r}")
        cfg.insert_json5("mode", json.dumps(mode))
    if listen is not None:
        cfg.insert_json5("listen/endpoints", json.dumps(listen))
    if connect is not None:
        cfg.insert_json5("connect/endpoints", json.dumps(connect))
    if shared_memory is not None:
        cfg.insert_json5("transport/shared_memory/enabled", json.dumps(bool(shared_memory)))
    for key, value in (overrides or {}).items():
        cfg.insert_json5(key, json.dumps(value))
    _tls_files(cfg, source, certs)
    return cfg


def open_session(profile: Union[str, Path, None] = None, **kwargs) -> zenoh.Session:
    """Open a session (use it as a context manager so it is closed). kwargs as in zenoh_config."""
    return _open(zenoh_config(profile, **kwargs))


def shared_memory_on(cfg: zenoh.Config) -> bool:
    """Whether sessions of this config send big payloads to the peers of their host through shared memory."""
    return bool(json.loads(cfg.get_json("transport/shared_memory/enabled") or "false"))


def _open(cfg: zenoh.Config) -> zenoh.Session:
    try:
        return zenoh.open(cfg)
    except zenoh.ZError:
        # A refused TLS handshake reads like an unreachable router ("Unable to connect ... Timeout!"): say what to
        # check.
        endpoints = json.loads(cfg.get_json("connect/endpoints") or "[]")
        if isinstance(endpoints, dict):  # zenoh also takes {mode: [endpoints]}
            endpoints = [e for per_mode in endpoints.values() for e in per_mode]
        tls = [e for e in endpoints if str(e).startswith("tls/")]
        if tls:
            cert = json.loads(cfg.get_json("transport/link/tls/connect_certificate"))
            log.error("no zenoh session over TLS to %s: check that the router runs there, that its certificate's "
                      "SANs name that host, and that this client's certificate comes from the router's CA (%s)",
                      ", ".join(tls), cert or "this client presents none: transport.link.tls.connect_certificate")
        raise


_PRIORITY = {name: getattr(zenoh.Priority, name.upper()) for name in topics.PRIORITIES}
_CONGESTION = {"drop": zenoh.CongestionControl.DROP, "block": zenoh.CongestionControl.BLOCK}


# ------------------------------------------------------------------------------------------------- publish

class TopicPublisher:
    """Publishes one topic with the table's QoS; a queryable topic also answers `get` with its latest value."""

    def __init__(self, session: zenoh.Session, topic: Topic, robot: str):
        self.topic = topic
        self.key = topic.key(robot)
        self._codec = messages.CODECS[topic.payload]
        self._latest: Optional[Encoded] = None
        self._publisher = session.declare_publisher(
            self.key, congestion_control=_CONGESTION[topic.congestion], priority=_PRIORITY[topic.priority],
            express=topic.express)
        # complete=True: this queryable holds the whole key, so a get() need not wait for anyone else.
        self._queryable = (session.declare_queryable(self.key, self._answer_query, complete=True)
                           if topic.queryable else None)
        self.published = 0

    def put(self, obj) -> Encoded:
        """Encode `obj` with the topic's codec and publish it; returns what was sent."""
        encoded = self._codec.encode(obj)
        self.put_encoded(encoded)
        return encoded

    def put_encoded(self, encoded: Encoded) -> None:
        self._latest = encoded  # one reference swap: the queryable callback reads it without a lock
        self._publisher.put(encoded.payload, attachment=encoded.header)
        self.published += 1

    def _answer_query(self, query: zenoh.Query) -> None:  # runs on a zenoh thread: keep it tiny
        latest = self._latest
        if latest is not None:
            query.reply(self.key, latest.payload, attachment=latest.header)

    def close(self) -> None:
        if self._queryable is not None:
            self._queryable.undeclare()
        self._publisher.undeclare()


# ----------------------------------------------------------------------------------------------- subscribe

class TopicSubscriber:
    """One topic, latest-only or FIFO per the table, with SubMaster-style health.

    - recv(timeout) returns the next decoded message (latest-only: the newest one; older unread ones are skipped
      and counted in `skipped`) or None on timeout / close. Messages that fail to decode are counted per reason in
      `decode_errors`, logged once per reason, and dropped.
    - alive: something arrived within `alive_window_s` (default 5 periods); rate_hz: measured over the last 2 s;
      freq_ok: measured rate within ±`rate_tolerance` of the table's; valid: the producer's flag on the last
      message; all_checks(): all three.
    """

    RATE_WINDOW_S = 2.0

    def __init__(self, session: zenoh.Session, topic: Topic, robot: str, *, queue: Optional[str] = None,
                 depth: Optional[int] = None, alive_window_s: Optional[float] = None, rate_tolerance: float = 0.35,
                 condition: Optional[threading.Condition] = None, decoder: Optional[Callable] = None):
        self.topic = topic
        self.key = topic.key(robot)
        self.queue = queue or topic.queue
        if self.queue not in topics.QUEUES:
            raise ValueError(f"queue must be one of {topics.QUEUES}, got {self.queue!r}")
        self.depth = 1 if self.queue == "latest" else int(depth or topic.depth)
        if self.depth < 1:
            raise ValueError(f"FIFO depth must be >= 1, got {self.depth}")
        self.alive_window_s = alive_window_s or (5.0 / topic.rate_hz if topic.rate_hz else float("inf"))
        self.rate_tolerance = rate_tolerance
        self._codec = messages.CODECS[topic.payload]
        # decoder(header, payload) replaces the codec's decode, e.g. a camera consumer decoding JPEG at 1/4 scale.
        self._decode_fn = decoder or self._codec.decode
        # A shared condition lets one consumer wait on several subscribers (wait_any).
        self._cond = condition or threading.Condition()
        self._pending: collections.deque = collections.deque()
        self._pending_walls: collections.deque = collections.deque()  # arrival wall ns of each pending sample
        self._popped_wall: Optional[int] = None
        # wall-clock ns the last decoded message arrived on this process (its reader thread), before the service
        # picked it up: transport = arrival - the sender's publish stamp, queueing = pickup - arrival
        self.last_arrival_wall_ns: Optional[int] = None
        self._arrivals: collections.deque = collections.deque(maxlen=int(4 * (topic.rate_hz or 1)) + 8)
        self._closed = False
        self.received = 0
        self.skipped = 0
        self.decode_errors: collections.Counter = collections.Counter()
        self.last_header: Optional[dict] = None
        self.valid = True
        # "latest": the ring of one is kept here (the reader thread below), so a burst that arrives before the reader
        # thread runs is counted (received, skipped) instead of overwritten inside zenoh unseen. Below it, zenoh's
        # own channel of LATEST_SLACK: a ring for a DROP topic (a starved reader never stalls the link; past
        # LATEST_SLACK unread samples zenoh drops), a FIFO for a BLOCK topic (config/update: nothing of it is lost,
        # a starved reader back-pressures the sender, as the FIFO of a BLOCK topic does).
        if self.queue == "latest":
            channel = (zenoh.handlers.FifoChannel(LATEST_SLACK) if topic.congestion == "block"
                       else zenoh.handlers.RingChannel(LATEST_SLACK))
        else:
            channel = zenoh.handlers.FifoChannel(self.depth)
        self._subscriber = session.declare_subscriber(self.key, channel)
        self._reader = threading.Thread(target=self._read_loop, name=f"sub:{topic.name}", daemon=True)
        self._reader.start()

    def _read_loop(self) -> None:
        handler = self._subscriber.handler
        while True:
            try:
                sample = handler.recv()  # blocks with the GIL released; raises once the subscriber is gone
            except zenoh.ZError as err:
                if not self._closed:
                    log.warning("%s: subscriber channel ended: %s", self.key, err)
                break
            now = time.monotonic()
            wall = time.time_ns()
            if self.queue == "fifo":
                # A queued sample may wait long (the sync baseline's backlog); holding it would pin the publisher's
                # shared-memory buffer, and a drained pool sends later messages over TCP where DROP topics lose
                # them. One copy out of shared memory now releases the buffer.
                sample = _materialize(sample)
            with self._cond:
                if self._closed:
                    break
                self._arrivals.append(now)
                self.received += 1
                if self.queue == "latest":
                    self.skipped += len(self._pending)
                    self._pending.clear()
                    self._pending_walls.clear()
                elif self.topic.congestion == "block":
                    # FIFO of a BLOCK topic (commands, config): wait for room, so backpressure reaches zenoh's
                    # FifoChannel and the sender — nothing of it may be lost.
                    while len(self._pending) >= self.depth and not self._closed:
                        self._cond.wait(0.1)
                elif len(self._pending) >= self.depth:
                    # FIFO of a DROP topic (sensor streams): full, the oldest goes. Waiting here would block zenoh's
                    # reader for the whole link, so every other topic from that peer would stop arriving too — the
                    # sync stall: camera queues full while sync waited for a LiDAR sweep stuck behind them.
                    self._pending.popleft()
                    if self._pending_walls:
                        self._pending_walls.popleft()
                    self.skipped += 1
                self._pending.append(sample)
                self._pending_walls.append(wall)
                self._cond.notify_all()
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def _pop(self):
        if self._pending:
            sample = self._pending.popleft()
            self._popped_wall = self._pending_walls.popleft() if self._pending_walls else None
            self._cond.notify_all()
            return sample
        return None

    def poll(self):
        """The next decoded message if one is waiting, else None (never blocks)."""
        while True:
            with self._cond:
                sample = self._pop()
            if sample is None:
                return None
            decoded = self._decode(sample)
            if decoded is not None:
                return decoded

    def recv(self, timeout: Optional[float] = None):
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            with self._cond:
                while not self._pending and not self._closed:
                    remaining = None if deadline is None else deadline - time.monotonic()
                    if remaining is not None and remaining <= 0:
                        return None
                    self._cond.wait(remaining if remaining is not None else 0.5)
                sample = self._pop()
            if sample is None:
                return None  # closed
            decoded = self._decode(sample)
            if decoded is not None:
                return decoded

    def _decode(self, sample):
        header, payload = sample if isinstance(sample, tuple) else _materialize(sample)
        try:
            decoded = self._decode_fn(header, payload)
            self.last_header = messages.decode_header(header)
            self.last_arrival_wall_ns = self._popped_wall
        except DecodeError as err:
            self._count_error(err)
            return None
        self.valid = bool(self.last_header["ok"])
        return decoded

    def _count_error(self, err: DecodeError) -> None:
        self.decode_errors[err.reason] += 1
        if self.decode_errors[err.reason] == 1:
            log.warning("%s: dropped a message (%s): %s — further '%s' errors are only counted",
                        self.key, err.reason, err.detail, err.reason)

    @property
    def pending(self) -> int:
        """Samples received and not yet read (decoded) by the consumer."""
        return len(self._pending)

    @property
    def alive(self) -> bool:
        with self._cond:
            last = self._arrivals[-1] if self._arrivals else None
        return last is not None and time.monotonic() - last <= self.alive_window_s

    @property
    def rate_hz(self) -> Optional[float]:
        with self._cond:
            arrivals = list(self._arrivals)
        now = time.monotonic()
        recent = [t for t in arrivals if now - t <= self.RATE_WINDOW_S]
        if len(recent) < 2 or recent[-1] <= recent[0]:
            return None
        return (len(recent) - 1) / (recent[-1] - recent[0])

    @property
    def freq_ok(self) -> bool:
        if self.topic.rate_hz is None:
            return True
        rate = self.rate_hz
        return rate is not None and abs(rate - self.topic.rate_hz) <= self.rate_tolerance * self.topic.rate_hz

    def all_checks(self) -> bool:
        return self.alive and self.freq_ok and self.valid

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._subscriber.undeclare()
        self._reader.join(timeout=2.0)


def _materialize(sample: zenoh.Sample) -> tuple[bytes, bytes]:
    attachment = sample.attachment
    return (attachment.to_bytes() if attachment is not None else b""), sample.payload.to_bytes()


def wait_any(subscribers: Sequence[TopicSubscriber], timeout: float) -> bool:
    """Block until one of `subscribers` (created with one shared `condition`) has a message, or timeout."""
    if not subscribers:
        raise ValueError("wait_any needs at least one subscriber")
    cond = subscribers[0]._cond
    if any(s._cond is not cond for s in subscribers):
        raise ValueError("wait_any: create the subscribers with the same `condition`")
    with cond:
        return cond.wait_for(lambda: any(s._pending or s._closed for s in subscribers), timeout)


# ---------------------------------------------------------------------------------------------- liveliness

class AliveWatcher:
    """The set of services whose liveliness token is up, kept current by a liveliness subscriber."""

    def __init__(self, session: zenoh.Session, robot: str):
        self.robot = robot
        self._alive: set = set()
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        # history=True: tokens declared before this subscriber are reported too.
        self._subscriber = session.liveliness().declare_subscriber(
            topics.alive_key("*", robot), self._on_change, history=True)

    def _on_change(self, sample: zenoh.Sample) -> None:  # zenoh thread: tiny
        service = topics.service_of_alive_key(str(sample.key_expr), self.robot)
        with self._changed:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(service)
            else:
                self._alive.discard(service)
            self._changed.notify_all()

    @property
    def alive(self) -> frozenset:
        with self._lock:
            return frozenset(self._alive)

    def wait_for(self, predicate, timeout: float) -> bool:
        """Wait until predicate(alive_set) holds; e.g. wait_for(lambda s: "sync" not in s, 2.0)."""
        with self._changed:
            return self._changed.wait_for(lambda: predicate(frozenset(self._alive)), timeout)

    def close(self) -> None:
        self._subscriber.undeclare()


def collect_alive(session: zenoh.Session, robot: str, timeout: float = 1.0, settle_s: float = 0.5,
                  max_wait_s: float = 3.0) -> set:
    """The services whose liveliness token is up, asked both ways: a liveliness subscriber with history (what
    ingest waits on) and liveliness gets. A session that has just opened, or a loaded machine, may not see every
    token at once and a get can even come back empty, so this collects until the set has not grown for settle_s
    (and is not empty), or for max_wait_s at most."""
    watcher = AliveWatcher(session, robot)
    try:
        alive: set = set()
        start = last_change = time.monotonic()
        while time.monotonic() - start < max_wait_s:
            before = len(alive)
            for reply in session.liveliness().get(topics.alive_key("*", robot), timeout=timeout):
                if reply.ok is not None:
                    alive.add(topics.service_of_alive_key(str(reply.ok.key_expr), robot))
            alive |= set(watcher.alive)
            if len(alive) != before:
                last_change = time.monotonic()
            elif alive and time.monotonic() - last_change >= settle_s:
                break
            time.sleep(0.1)
        return alive
    finally:
        watcher.close()


# ------------------------------------------------------------------------------------------- shared memory

# Zenoh sets up a session's shared-memory pool (transport.shared_memory.transport_optimization.pool_size) when the
# session first sends a payload through it, and that costs time in proportion to the pool: measured on this 2-core
# VM, idle, 25 ms for 16 MiB, 57 ms for 64 MiB, 220-290 ms for the workstation profile's 256 MiB, whatever the
# payload's size; 0.8 s for sync's first bundle at the mesh's start-up, when every stage starts at once. Paid inside
# a service's first big put, it stalled that service's loop then: sync's pacer declared bundle 0 lost in 16 of 36
# MM-BEV runs. prime_shared_memory pays it before a service of topics.BULK_PAYLOADS says it is alive, with one payload
# of PRIME_BYTES to a peer of this host that subscribes to topics.shm_prime_key (every node does, and the rendezvous
# router). On zenoh 1.10 a payload of 100 kB did not set the pool up, one of 140 kB did. The pool is written whole
# then (it shows in the process's RssShmem); sometimes the put returns at once and zenoh finishes that in the
# background, well before the source streams (it waits for every stage).
PRIME_BYTES = 1 << 20
PRIME_WAIT_S = 2.0  # how long to wait for a peer to prime against (the router is up before any service)


def declare_prime_sink(session: zenoh.Session, robot: str = "*"):
    """A subscriber of the priming key that drops what it gets: what other sessions prime their pools against."""
    return session.declare_subscriber(topics.shm_prime_key(robot), lambda _sample: None)


def prime_shared_memory(session: zenoh.Session, robot: str, wait_s: float = PRIME_WAIT_S,
                        stop: Optional[threading.Event] = None) -> Optional[float]:
    """Set up this session's shared-memory pool now (see PRIME_BYTES): one put of PRIME_BYTES to another session's
    prime sink, once one matches (up to wait_s). The seconds that put took, or None when no peer matched in time
    (the session's first big message pays for the pool then)."""
    pub = session.declare_publisher(topics.shm_prime_key(robot), allowed_destination=zenoh.Locality.REMOTE,
                                    congestion_control=zenoh.CongestionControl.BLOCK,
                                    priority=zenoh.Priority.BACKGROUND)
    try:
        deadline = time.monotonic() + wait_s
        while not pub.matching_status.matching:
            if time.monotonic() > deadline or (stop is not None and stop.is_set()):
                return None
            time.sleep(0.01)
        t0 = time.perf_counter()
        pub.put(bytes(PRIME_BYTES))
        return time.perf_counter() - t0
    finally:
        pub.undeclare()


# ---------------------------------------------------------------------------------------------------- node

class Node:
    """One service's connection to the mm-bev network: session, liveliness token, signals, its entities."""

    def __init__(self, service: str, *, robot: str = topics.DEFAULT_ROBOT, profile: Union[str, Path, None] = None,
                 listen=None, connect=None, overrides: Optional[dict] = None, shared_memory: Optional[bool] = None,
                 handle_signals: bool = True, announce: bool = True):
        """announce=False: the liveliness token waits for announce(), so a service can say "alive" only once its
        subscribers are declared (a source that streams as soon as it sees the token then loses nothing)."""
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        self.service = service
        self.robot = robot
        self.stop_event = threading.Event()
        self._entities: list = []
        self._previous_handlers: dict = {}
        self.query_errors: collections.Counter = collections.Counter()  # get_latest replies dropped, per topic+reason
        alive_key = topics.alive_key(service, robot)  # validates both names before anything opens
        cfg = zenoh_config(profile, listen=listen, connect=connect, overrides=overrides, shared_memory=shared_memory)
        self.session = _open(cfg)
        self._alive_key = alive_key
        self._token = None
        self.shared_memory = shared_memory_on(cfg)
        self.shm_prime_s: Optional[float] = None  # what setting up the shared-memory pool took (announce)
        # every node is a peer the others prime their pools against
        self._prime_sink = declare_prime_sink(self.session, robot) if self.shared_memory else None
        if announce:
            self.announce()
        if handle_signals and threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGTERM, signal.SIGINT):
                self._previous_handlers[signum] = signal.signal(signum, self._on_signal)

    def announce(self) -> None:
        """Declare this service's liveliness token (once), its shared-memory pool set up first (PRIME_BYTES), so
        the first message after it is not the one that pays for the pool."""
        if self._token is None:
            if self.shared_memory and topics.publishes_bulk(self.service):
                self.shm_prime_s = prime_shared_memory(self.session, self.robot, stop=self.stop_event)
                if self.shm_prime_s is None:
                    log.info("%s: no peer of this host answered within %g s to set up the shared-memory pool "
                             "against; the first big message will", self.service, PRIME_WAIT_S)
                else:
                    log.info("%s: shared-memory pool set up in %.0f ms", self.service, self.shm_prime_s * 1e3)
            self._token = self.session.liveliness().declare_token(self._alive_key)

    def _on_signal(self, signum, _frame) -> None:
        if self.stop_event.is_set():  # second signal: the loop did not stop in time
            raise KeyboardInterrupt
        log.info("%s: %s received, stopping", self.service, signal.Signals(signum).name)
        self.stop_event.set()

    def ok(self) -> bool:
        return not self.stop_event.is_set()

    def wait(self, timeout: float) -> bool:
        """Sleep up to `timeout` s; True when a stop was requested."""
        return self.stop_event.wait(timeout)

    def publisher(self, topic: Topic, mode: Optional[str] = None) -> TopicPublisher:
        """A publisher of `topic` with the table's QoS, and its congestion in pipeline `mode`
        (topics.congestion: the sync baseline's bundles block instead of dropping)."""
        congestion = topics.congestion(topic.name, mode)
        if congestion != topic.congestion:
            topic = dataclasses.replace(topic, congestion=congestion)
        return self._keep(TopicPublisher(self.session, topic, self.robot))

    def subscriber(self, topic: Topic, mode: Optional[str] = None, backlog: Optional[int] = None,
                   **kwargs) -> TopicSubscriber:
        """This service's subscription to `topic`, queued as the topic table says for it in pipeline `mode`
        (topics.subscription; `backlog` resolves a depth the table takes from the config). kwargs: queue/depth
        (a tool's own override, e.g. a FIFO for a recorder), alive_window_s, rate_tolerance, condition (shared
        with other subscribers for wait_any), decoder."""
        if "queue" not in kwargs:
            queue, depth = topics.subscription(self.service, topic.name, mode)
            if depth == topics.SYNC_BACKLOG:
                if backlog is None:
                    raise ValueError(f"{self.service} reads {topic.name} with the configured backlog; pass backlog")
                depth = backlog
            kwargs.update(queue=queue, depth=depth)
        return self._keep(TopicSubscriber(self.session, topic, self.robot, **kwargs))

    def get_latest(self, topic: Topic, timeout: float = 1.0, decoder: Optional[Callable] = None):
        """Fetch a queryable topic's latest value (late joiners); None when nobody answers within timeout.
        decoder(header, payload) replaces the codec's decode (mmbev.mesh.decoders: the topic's full check). A reply
        that does not decode is counted in `query_errors` ({"topic: reason": n}, on the status record), logged
        once per topic and reason, and skipped."""
        if not topic.queryable:
            raise ValueError(f"topic {topic.name!r} is not queryable")
        decode = decoder or messages.CODECS[topic.payload].decode
        best, best_stamp = None, None
        for reply in self.session.get(topic.key(self.robot), timeout=timeout):
            sample = reply.ok
            if sample is None:
                continue
            header = sample.attachment.to_bytes() if sample.attachment is not None else b""
            try:
                decoded = decode(header, sample.payload.to_bytes())
                stamp = messages.decode_header(header)["p"]
            except DecodeError as err:
                kind = f"{topic.name}: {err.reason}"
                self.query_errors[kind] += 1
                if self.query_errors[kind] == 1:
                    log.warning("%s: latest-value reply dropped (%s): %s — further ones are only counted",
                                topic.key(self.robot), err.reason, err.detail)
                continue
            if best_stamp is None or stamp > best_stamp:
                best, best_stamp = decoded, stamp
        return best

    def alive_services(self, timeout: float = 1.0) -> set:
        """Services whose liveliness token is up now (collect_alive; use watch_alive() to follow changes)."""
        return collect_alive(self.session, self.robot, timeout=timeout)

    def watch_alive(self) -> AliveWatcher:
        return self._keep(AliveWatcher(self.session, self.robot))

    def _keep(self, entity):
        self._entities.append(entity)
        return entity

    def close(self) -> None:
        for entity in reversed(self._entities):
            try:
                entity.close()
            except zenoh.ZError as err:  # already gone with a closed session: nothing left to release
                log.debug("closing %r: %s", entity, err)
        self._entities.clear()
        if not self.session.is_closed():
            if self._prime_sink is not None:
                self._prime_sink.undeclare()
            if self._token is not None:
                self._token.undeclare()
            self.session.close()
        for signum, handler in self._previous_handlers.items():
            signal.signal(signum, handler)
        self._previous_handlers.clear()

    def __enter__(self) -> "Node":
        return self

    def __exit__(self, *_exc) -> None:
        self.close()
