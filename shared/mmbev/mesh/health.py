"""A service's health as a container runtime can read it: its heartbeat written to a file, and the check of that
file (`python3 -m mmbev.mesh.health`, the image's HEALTHCHECK) -- the same three judgements as `mmbev up`'s stall
watch (mesh.supervisor.StallWatch), with the same watchdog section:

- silent: the file is older than watchdog.silent_s -- the process is hung or stopped as a whole (SIGSTOP);
- stuck: the loop has not turned for watchdog.stuck_s;
- idle: its primary input (mesh.processes.PRIMARY_INPUT: the one a stage works on, not the ego states beside
  it) keeps arriving while none of its counters moved for watchdog.stuck_s (it receives, yet does nothing);

none of them judged in the first watchdog.grace_s after the process started (its first frames warm the model up).
A process that serves /metrics but does no work is unhealthy, not alive.

The writer is the heartbeat's (mesh.heartbeat.StatusReporter, when MMBEV_HEALTH_FILE names the file): an atomic
replace every heartbeat_s, with the watchdog times of the config the service runs. The check exits 0 (healthy) or
1 with the reason on stdout, and imports nothing but the standard library: every container runs it every few
seconds, and a check that loaded the config schema cost the 2-core machine a third of a core.
"""
from __future__ import annotations

import json
import os
import sys
import time
from typing import Optional

HEALTH_ENV = "MMBEV_HEALTH_FILE"
DEFAULT_LIMITS = {"silent_s": 2.5, "stuck_s": 10.0, "grace_s": 10.0}  # the schema's watchdog defaults (a unit test)


def _inputs_received(service: str, meta: dict) -> int:
    """What the stall watch counts as its input: the primary input's received messages (0 for the source and the
    heartbeat-only services)."""
    from mmbev.mesh.processes import PRIMARY_INPUT
    rec = (meta.get("inputs") or {}).get(PRIMARY_INPUT.get(service, ""))
    return int(rec.get("received") or 0) if isinstance(rec, dict) else 0


def _work(counters: dict) -> tuple:
    """What counts as work done: every numeric counter (frames, outcomes), not the live scores beside them."""
    return tuple(sorted((k, v) for k, v in counters.items() if isinstance(v, (int, float)) and not isinstance(v, bool)))


class HealthWriter:
    """Writes one service's heartbeat to `path` (atomically), with when its counters last moved and whether its
    inputs moved since."""

    def __init__(self, path: str, service: str, watchdog=None):
        """watchdog: the config's watchdog section (its times go into the file for the check)."""
        self.path, self.service = path, service
        self.limits = {k: float(getattr(watchdog, k)) for k in ("silent_s", "stuck_s", "grace_s")} if watchdog \
            else dict(DEFAULT_LIMITS)
        self.started_wall = time.time()
        self._work: Optional[tuple] = None
        self._work_wall = self.started_wall
        self._inputs_at_work = 0

    def write(self, meta: dict) -> None:
        now = time.time()
        work, received = _work(meta.get("counters") or {}), _inputs_received(self.service, meta)
        if work != self._work:
            self._work, self._work_wall, self._inputs_at_work = work, now, received
        doc = {"service": self.service, "pid": os.getpid(), "wall": now, "started_wall": self.started_wall,
               "loop_age_s": meta.get("loop_age_s"), "work_age_s": round(now - self._work_wall, 3),
               "inputs_since_work": received - self._inputs_at_work, **self.limits}
        tmp = f"{self.path}.tmp"
        try:
            with open(tmp, "w") as f:
                json.dump(doc, f)
            os.replace(tmp, self.path)
        except OSError:  # a full or read-only /tmp must not stop the heartbeat: the check then reports it silent
            pass


class _Limits:
    def __init__(self, doc: dict):
        for k, v in DEFAULT_LIMITS.items():
            setattr(self, k, float(doc.get(k, v)))


def judge(doc: Optional[dict], now: float, watchdog=None) -> Optional[str]:
    """None when healthy, else why not (watchdog: times to judge by; default: the ones the file carries)."""
    if doc is None:
        return "no heartbeat file yet"
    watchdog = watchdog or _Limits(doc)
    age = now - float(doc.get("wall", 0.0))
    if age > watchdog.silent_s:
        return f"silent: the last heartbeat is {age:.1f} s old (watchdog.silent_s {watchdog.silent_s:g})"
    if now - float(doc.get("started_wall", now)) < watchdog.grace_s:
        return None
    loop_age = doc.get("loop_age_s")
    if loop_age is not None and float(loop_age) > watchdog.stuck_s:
        return f"stuck: the loop has not turned for {float(loop_age):.1f} s (watchdog.stuck_s {watchdog.stuck_s:g})"
    if int(doc.get("inputs_since_work") or 0) > 0 and float(doc.get("work_age_s") or 0.0) > watchdog.stuck_s:
        return (f"idle: {doc['inputs_since_work']} inputs arrived and no counter moved for "
                f"{float(doc['work_age_s']):.1f} s (watchdog.stuck_s {watchdog.stuck_s:g})")
    return None


def read(path: str) -> Optional[dict]:
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def main(argv=None) -> int:
    path = os.environ.get(HEALTH_ENV)
    if not path:
        print(f"{HEALTH_ENV} is not set: this process writes no heartbeat file")
        return 1
    why = judge(read(path), time.time())
    print(why or "healthy")
    return 0 if why is None else 1


if __name__ == "__main__":
    sys.exit(main())
