"""A recorder on a running mesh: FIFO subscribers to the topics to record (every message counts), one thread writing
what arrives into an McapRecorder with its arrival instant as the log time. `mmbev record` runs one against a mesh
it joins; `mmbev up --record` runs one inside the run. The same subscribers feed the live view (`mmbev view`:
LiveRecorder with a sink of mmbev.record.view in place of the MCAP file). The network is reached only through
mmbev.transport.runtime's subscribers (and the session's latest-value get for the calibration a late joiner missed).
"""
from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Optional

from mmbev.record.mcap_writer import DEFAULT_TOPICS, McapRecorder, expand_topics
from mmbev.transport import messages, topics

log = logging.getLogger("mmbev.record")

QUEUE_DEPTH = 256  # per topic: the writer falls behind for a moment (a chunk's compression) without losing any
CATCH_UP_EVERY_S = 2.0
QUIET_S = 0.5  # close(): recording goes on until nothing arrived for this long ...
CLOSE_WAIT_S = 3.0  # ... or this long at most (mmbev up SIGKILLs a child 5 s after its SIGTERM)
BUNDLE_DEPTH = 16  # a bundle arrives with its images and points (megabytes) though only its record is kept


def _raw(header, payload) -> tuple:
    """The subscriber's decoder: keep the bytes as they came (the subscriber checks the header itself)."""
    return bytes(header), payload


class LiveRecorder:
    """Records `names` (project topics, family wildcards allowed) of robot `robot` on `session` into `path`; or,
    given a `sink` (write(name, header, payload, log_time_ns), maybe_flush(), close(), counts, errors, describe()),
    feeds that instead (path None)."""

    def __init__(self, session, robot: str, path, cfg, names=DEFAULT_TOPICS, depth: int = QUEUE_DEPTH, sink=None):
        from mmbev.transport.runtime import TopicSubscriber
        self.path = Path(path) if path is not None else None
        self.names = expand_topics(names)
        self.recorder = sink if sink is not None else McapRecorder(self.path, cfg.criticality)
        self._cond = threading.Condition()
        self.subs = {name: TopicSubscriber(session, topics.topic(name), robot, queue="fifo",
                                           depth=BUNDLE_DEPTH if name == "bundle" else depth, condition=self._cond,
                                           decoder=_raw) for name in self.names}
        self._session, self._robot = session, robot
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="mcap-recorder", daemon=True)
        self.started_ns: Optional[int] = None
        self._last_catch_up = 0.0
        self.failed: Optional[str] = None  # why the recording stopped early, if it did

    def start(self) -> "LiveRecorder":
        self.started_ns = time.time_ns()
        self._catch_up()
        self._thread.start()
        return self

    def _catch_up(self) -> None:
        """The latest values a late joiner missed that later messages need: the calibration (the sensor frames).
        Asked again every CATCH_UP_EVERY_S until one is recorded (a recorder may start before the source)."""
        self._last_catch_up = time.monotonic()
        for name in ("calibration",):
            if name not in self.subs or self.recorder.counts[name]:
                continue
            t = topics.topic(name)
            for reply in self._session.get(t.key(self._robot), timeout=1.0):
                sample = reply.ok
                if sample is None:
                    continue
                header = sample.attachment.to_bytes() if sample.attachment is not None else b""
                self.recorder.write(name, header, sample.payload.to_bytes())

    def _loop(self) -> None:
        from mmbev.transport.runtime import wait_any
        subs = list(self.subs.items())
        try:
            while not self._stop.is_set():
                wait_any([s for _, s in subs], 0.2)
                self._drain(subs)
                if time.monotonic() - self._last_catch_up >= CATCH_UP_EVERY_S:
                    self._catch_up()
                self.recorder.maybe_flush()
            self._drain(subs)
        except OSError as err:  # the disk: the recording ends here, the run goes on (what was flushed stays)
            self.failed = f"{type(err).__name__}: {err}"
            log.error("recording into %s stopped: %s", self.path, self.failed)

    def _drain(self, subs) -> None:
        for name, sub in subs:
            while (got := sub.poll()) is not None:
                self.recorder.write(name, got[0], got[1], sub.last_arrival_wall_ns)

    def close(self, quiet_s: float = QUIET_S, max_wait_s: float = CLOSE_WAIT_S) -> dict:
        """Stop, finish the file (its summary) and return what was recorded. Until nothing has arrived for quiet_s
        (at most max_wait_s) it keeps recording first: a recorder at a low priority may be behind the mesh when it
        is told to stop, with the run's last messages still on their way to it."""
        deadline = time.monotonic() + max_wait_s
        last = sum(self.recorder.counts.values())
        quiet_since = time.monotonic()
        while self._thread.is_alive() and time.monotonic() < deadline:
            time.sleep(0.05)
            now = sum(self.recorder.counts.values())
            if now != last:
                last, quiet_since = now, time.monotonic()
            elif time.monotonic() - quiet_since >= quiet_s:
                break
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=10)
        for sub in self.subs.values():
            sub.close()
        try:
            self.recorder.close()
        except OSError as err:
            self.failed = self.failed or f"{type(err).__name__}: {err}"
        return self.summary()

    def summary(self) -> dict:
        skipped = {n: s.skipped for n, s in self.subs.items() if s.skipped}
        bad = {n: dict(s.decode_errors) for n, s in self.subs.items() if s.decode_errors}
        where = ({"path": str(self.path), "bytes": self.path.stat().st_size if self.path.exists() else 0}
                 if self.path is not None else self.recorder.describe())
        return {**where, "messages": dict(sorted(self.recorder.counts.items())), "queue_dropped": skipped,
                "header_errors": bad, "conversion_errors": dict(self.recorder.errors),
                "schema_version": messages.SCHEMA_VERSION, "failed": self.failed}
