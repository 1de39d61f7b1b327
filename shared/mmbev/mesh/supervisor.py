"""Process supervision for `mmbev up`: start every service as its own process, restart one that crashes, stop them
all cleanly on Ctrl-C / SIGTERM. Knows nothing of Zenoh; it runs argv lists.

A child that exits with EXIT_CONFIG (2: a usage or configuration error, e.g. a bad control.token_file) is not
restarted: the same arguments would fail the same way. The supervisor records why (`fatal`), and `mmbev up` stops
with that message. Restarts are budgeted per window: at most max_restarts within restart_window_s, so a child that
crashed a few times early on may still be restarted an hour later.
"""
from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from typing import Optional

log = logging.getLogger("mmbev.supervisor")

EXIT_CONFIG = 2  # `mmbev service` exits 2 on a ConfigError, argparse on a usage error


@dataclass
class Child:
    name: str
    argv: list
    restart: bool = True
    max_restarts: int = 5
    restart_window_s: float = 300.0
    proc: Optional[subprocess.Popen] = None
    restarts: int = 0  # over the whole run
    started_at: float = 0.0
    exit_codes: list = field(default_factory=list)
    restart_times: list = field(default_factory=list)  # monotonic instants of the restarts still in the window

    def may_restart(self, now: float) -> bool:
        self.restart_times = [t for t in self.restart_times if now - t < self.restart_window_s]
        return len(self.restart_times) < self.max_restarts

    def count_restart(self, now: float) -> None:
        self.restarts += 1
        self.restart_times.append(now)


class Supervisor:
    def __init__(self, children: list, env: Optional[dict] = None, log_dir: Optional[str] = None,
                 backoff_s: float = 0.5):
        self.children = {c.name: c for c in children}
        self.env = dict(os.environ if env is None else env)
        self.log_dir = log_dir
        self.backoff_s = backoff_s
        self._stopping = False
        self.fatal: Optional[str] = None  # why the run cannot go on: a child's configuration error

    def _spawn(self, c: Child) -> None:
        out = None
        if self.log_dir:
            os.makedirs(self.log_dir, exist_ok=True)
            out = open(os.path.join(self.log_dir, f"{c.name}.log"), "ab")
        c.proc = subprocess.Popen(c.argv, env=self.env, stdout=out or None, stderr=subprocess.STDOUT if out else None,
                                  start_new_session=True)
        c.started_at = time.monotonic()
        log.info("started %s (pid %d)", c.name, c.proc.pid)

    def start(self, names=None) -> None:
        """Start the children named (default: every one not started yet)."""
        for c in self.children.values():
            if (names is None or c.name in names) and c.proc is None and not c.exit_codes:
                self._spawn(c)

    def poll(self) -> list:
        """Restart children that exited; returns the names restarted in this call."""
        restarted = []
        for c in self.children.values():
            if self._stopping or c.proc is None or c.proc.poll() is None:
                continue
            code = c.proc.returncode
            c.exit_codes.append(code)
            if code == 0:
                log.info("%s finished (exit 0)", c.name)  # a clean exit is the process's own decision
                c.proc = None
            elif code == EXIT_CONFIG:
                reason = self._last_words(c) or "see its output above"
                log.error("%s exited with a configuration error (exit %d): %s; not restarting", c.name, code, reason)
                self.fatal = self.fatal or f"{c.name}: {reason}"
                c.proc = None
            elif c.restart and c.may_restart(time.monotonic()):
                log.warning("%s exited with %s; restarting (%d of %d within %.0f s)", c.name, code,
                            len(c.restart_times) + 1, c.max_restarts, c.restart_window_s)
                c.count_restart(time.monotonic())
                time.sleep(self.backoff_s)
                self._spawn(c)
                restarted.append(c.name)
            else:
                log.error("%s exited with %s; not restarting", c.name, code)
                c.proc = None
        return restarted

    def _last_words(self, c: Child) -> str:
        """The child's error line from its log file (the last line naming it), when it writes to one."""
        if not self.log_dir:
            return ""
        try:
            with open(os.path.join(self.log_dir, f"{c.name}.log"), "rb") as f:
                f.seek(0, os.SEEK_END)
                f.seek(max(0, f.tell() - 8192))
                lines = [ln.strip() for ln in f.read().decode(errors="replace").splitlines() if ln.strip()]
        except OSError:
            return ""
        for ln in reversed(lines):
            if "error" in ln.lower() or f"service {c.name}" in ln:
                return ln
        return lines[-1] if lines else ""

    def alive(self) -> dict:
        return {n: (c.proc is not None and c.proc.poll() is None) for n, c in self.children.items()}

    def memory_bytes(self) -> dict:
        """{child: (rss, pss)} of each running child now (Linux /proc). RSS counts shared pages (the Zenoh
        shared-memory pools, libraries) in every process that maps them; PSS splits them among their users, so
        the PSS of all children adds up to the memory the mesh really holds."""
        out = {}
        for n, c in self.children.items():
            if c.proc is None or c.proc.poll() is not None:
                continue
            fields = {}
            try:
                with open(f"/proc/{c.proc.pid}/smaps_rollup") as f:
                    for line in f:
                        key, _, rest = line.partition(":")
                        if key in ("Rss", "Pss"):
                            fields[key] = int(rest.split()[0]) * 1024
            except OSError:
                pass
            out[n] = (fields.get("Rss", 0), fields.get("Pss", 0))
        return out

    def rss_bytes(self) -> dict:
        return {n: rss for n, (rss, _) in self.memory_bytes().items()}

    def restart(self, name: str, reason: str) -> bool:
        """Kill a running child that has stopped making progress (SIGKILL: a stopped or hung process ignores
        SIGTERM) and start it again; counted like a crash restart. False when it is not running or out of
        restarts."""
        c = self.children[name]
        if self._stopping or c.proc is None or c.proc.poll() is not None:
            return False
        if not c.may_restart(time.monotonic()):
            log.error("%s stalled (%s); out of restarts (%d within %.0f s)", name, reason, c.max_restarts,
                      c.restart_window_s)
            return False
        log.error("%s stalled (%s); killing and restarting it (%d of %d within %.0f s)", name, reason,
                  len(c.restart_times) + 1, c.max_restarts, c.restart_window_s)
        try:
            os.killpg(c.proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            c.proc.kill()
        c.exit_codes.append(c.proc.wait())
        c.count_restart(time.monotonic())
        self._spawn(c)
        return True

    def pid(self, name: str) -> Optional[int]:
        c = self.children[name]
        return c.proc.pid if c.proc is not None else None

    def stop(self, timeout_s: float = 5.0) -> dict:
        """SIGTERM every child, then SIGKILL what is left after timeout_s. Returns exit codes."""
        self._stopping = True
        for c in self.children.values():
            if c.proc is not None and c.proc.poll() is None:
                try:
                    c.proc.send_signal(signal.SIGTERM)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + timeout_s
        codes = {}
        for c in self.children.values():
            if c.proc is None:
                continue
            try:
                codes[c.name] = c.proc.wait(max(0.05, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.error("%s did not stop within %.1fs; killing", c.name, timeout_s)
                c.proc.kill()
                codes[c.name] = c.proc.wait()
        return codes


def python_argv(*args: str) -> list:
    return [sys.executable, "-m", "mmbev.cli", *args]


@dataclass
class _Progress:
    first_status: float  # when its first status arrived (monotonic s)
    last_status: float
    work: int  # sum of its counters: every frame, skip and error it counted
    last_work_change: float
    inputs: int  # messages received on its inputs
    last_input_change: float
    counters: dict = field(default_factory=dict)
    counter_changed: dict = field(default_factory=dict)  # counter -> when it last moved
    counter_started: dict = field(default_factory=dict)  # counter -> when it first moved (first seen: not yet)
    stalled_since: Optional[float] = None
    inputs_since_work: Optional[float] = None  # when inputs first moved after the last work (None: not since)


class StallWatch:
    """Sees a stage that stops making progress while it should (DESIGN: no silent stall), from the 1 Hz status each
    service publishes (its counters and its inputs' received counts):
    - silent: no status for silent_s although it published before (a hung loop, SIGSTOP, a stuck call);
    - stuck: its inputs keep arriving but none of its counters moved for stuck_s (it receives, yet does nothing);
    - starved: along an edge (producer, output counter, consumer) the producer's output counter kept moving but the
      consumer received nothing for stuck_s (a lost subscription or link: restarting the consumer re-declares it).
    A process that restarts starts a fresh record (forget()). Pure: fed by the caller, times in monotonic seconds."""

    def __init__(self, silent_s: float = 8.0, stuck_s: float = 10.0, grace_s: float = 10.0, edges=()):
        self.silent_s, self.stuck_s, self.grace_s = silent_s, stuck_s, grace_s
        self.edges = tuple(edges)  # (producer, its output counter, consumer)
        self._seen: dict = {}
        self.events: list = []  # (time, service, reason) of every stall reported

    def observe(self, service: str, counters: dict, inputs_received: int, now: float) -> None:
        work = int(sum(v for v in counters.values() if isinstance(v, (int, float)) and not isinstance(v, bool)))
        p = self._seen.get(service)
        if p is None:
            self._seen[service] = _Progress(now, now, work, now, int(inputs_received), now, dict(counters),
                                            {k: now for k in counters})
            return
        p.last_status = now
        for k, v in counters.items():
            if p.counters.get(k) != v:
                p.counters[k], p.counter_changed[k] = v, now
                p.counter_started.setdefault(k, now)
        if work != p.work:
            p.work, p.last_work_change, p.stalled_since, p.inputs_since_work = work, now, None, None
        if int(inputs_received) != p.inputs:
            p.inputs, p.last_input_change = int(inputs_received), now
            if p.inputs_since_work is None and work == p.work and now > p.last_work_change:
                p.inputs_since_work = now

    def _starved(self, name: str, p: _Progress, now: float) -> Optional[str]:
        for producer, counter, consumer in self.edges:
            q = self._seen.get(producer)
            if consumer != name or q is None or now - q.last_status > self.silent_s:
                continue
            moved = now - q.counter_changed.get(counter, -1e18) < self.stuck_s / 2
            started = q.counter_started.get(counter)
            if not moved or started is None:
                continue
            # silent since the later of its last input and the producer's first output: a consumer that waited
            # before the pipeline began to flow (stages load their models, the source waits) is not starved
            silent_s = now - max(p.last_input_change, started)
            if silent_s > self.stuck_s and now - q.first_status > self.stuck_s:
                return f"{producer} kept publishing ({counter}) but nothing arrived for {silent_s:.1f} s"
        return None

    def observe_producer(self, service: str, counters: dict, now: float) -> None:
        """A producer that is only watched as the source of an edge (ingest): never reported itself."""
        self.observe(service, counters, 0, now)
        self._seen[service].stalled_since = now  # excluded from stalled(); its counters still feed the edges

    def forget(self, service: str) -> None:
        self._seen.pop(service, None)

    def stalled(self, now: float) -> list:
        """(service, reason) of every stage stalled now and not reported yet (each stall is reported once)."""
        out = []
        for name, p in self._seen.items():
            if p.stalled_since is not None or now - p.first_status < self.grace_s:
                continue
            reason = None
            if now - p.last_status > self.silent_s:
                reason = f"no status for {now - p.last_status:.1f} s (hung or stopped)"
            elif (now - p.last_work_change > self.stuck_s and now - p.last_input_change < self.stuck_s / 2
                  and p.inputs_since_work is not None and now - p.inputs_since_work > self.stuck_s / 2):
                # inputs have kept arriving for a while with no work: not a stage idle until its first input
                # (whose status shows the input a beat before the frame it then counts)
                reason = (f"inputs arriving for {now - p.inputs_since_work:.1f} s but no progress for "
                          f"{now - p.last_work_change:.1f} s")
            else:
                reason = self._starved(name, p, now)
            if reason:
                p.stalled_since = now
                self.events.append((now, name, reason))
                out.append((name, reason))
        return out
