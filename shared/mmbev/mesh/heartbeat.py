"""A service's heartbeat: its counters, inputs and config version on status/<service>, on a period of its own."""
from __future__ import annotations

import logging
import os
import threading
import time
from typing import Optional

from mmbev import __version__
from mmbev.config.live import LiveConfig
from mmbev.mesh import counters as process_counters
from mmbev.mesh.health import HEALTH_ENV, HealthWriter
from mmbev.mesh.resources import HeapTrimmer

log = logging.getLogger("mmbev.service")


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
        # in a container: the heartbeat also goes to a file its healthcheck reads (mesh.health)
        health_path = os.environ.get(HEALTH_ENV)
        self._health = HealthWriter(health_path, service,
                                    live.config.watchdog if live is not None else None) if health_path else None

    def maybe_publish(self, counters: dict, subscribers=(), force: bool = False) -> None:
        """The loop's turn: hand over its counters (published by the heartbeat; now when force) and its inputs
        (the live config's config/update subscriber is added here), each with what arrived, what was skipped unread
        and what was rejected, per reason."""
        updates = getattr(self._live, "_updates", None)
        if updates is not None and hasattr(updates, "topic") and all(s is not updates for s in subscribers):
            subscribers = [*subscribers, updates]
        process_metrics = process_counters.metrics()
        if process_metrics is not None:  # the scrape reads these subscribers' own counters
            process_metrics.watch_subscribers(subscribers)
        with self._lock:
            self._counters, self._subscribers, self._tick = dict(counters), tuple(subscribers), time.monotonic()
        self.heap.maybe_trim()  # between frames, so no frame waits for it
        if force:
            self._publish()
        if self._thread is None:
            self._publish()  # the first status goes out at once: the watch's grace starts here
            self._thread = threading.Thread(target=self._beat, name=f"{self._service}-heartbeat", daemon=True)
            self._thread.start()

    def linger(self, node, seconds: float, counters: dict) -> None:
        """Publish `counters` at once, then wait `seconds` (or until the node stops) with the loop's turn going on: a
        process whose work is done and that waits (ingest after its source ends) is idle, not stuck."""
        self.maybe_publish(counters, force=True)
        end = time.monotonic() + float(seconds)
        while node.ok() and (left := end - time.monotonic()) > 0:
            if node.wait(min(1.0, left)):
                return
            self.maybe_publish(counters)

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
        if self._health is not None:
            self._health.write(meta)


def _last_frame(sub) -> Optional[int]:
    header = sub.last_header or {}
    frame = (header.get("m") or {}).get("frame")
    return frame if isinstance(frame, int) else None
