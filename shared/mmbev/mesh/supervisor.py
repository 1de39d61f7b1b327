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
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from typing import Optional

log = logging.getLogger("mmbev.supervisor")

# `mmbev service` registers faulthandler for this signal (SIGUSR1 is a hot spare's go): a service that does not stop
# within its timeout is asked to write every thread's stack to its log before it is killed (a hang past where
# faulthandler reaches, as in the 4 kills of the issue-25 threat bench, writes nothing).
STACK_SIGNAL = signal.SIGUSR2
STACK_DUMP_S = 0.5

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
    restarting: bool = False  # a restart is under way (restart(): stopping the old process, spawning the new)
    standby: bool = False  # keep a hot spare (argv + --standby: loaded, off the network) to take over at once
    spare: Optional[subprocess.Popen] = None
    spare_due: float = 0.0  # monotonic instant the next spare may be started
    takeovers: int = 0  # restarts a spare took
    dumps_stacks: bool = False  # an `mmbev service` process: STACK_SIGNAL writes its threads' stacks (else kills it)

    def may_restart(self, now: float) -> bool:
        self.restart_times = [t for t in self.restart_times if now - t < self.restart_window_s]
        return len(self.restart_times) < self.max_restarts

    def count_restart(self, now: float) -> None:
        self.restarts += 1
        self.restart_times.append(now)


class Supervisor:
    def __init__(self, children: list, env: Optional[dict] = None, log_dir: Optional[str] = None,
                 backoff_s: float = 0.5, spare_delay_s: float = 20.0, spare_stagger_s: float = 5.0):
        self.children = {c.name: c for c in children}
        # a spare starts spare_delay_s after the process it stands in for (so it does not compete with the mesh's
        # own start or a restarted stage's warm-up), and spares start spare_stagger_s apart
        self.spare_delay_s, self.spare_stagger_s = spare_delay_s, spare_stagger_s
        self._next_spare = 0.0
        # each spare writes <ready_dir>/<pid>.ready once its model is loaded (detectors.standby), so a run can
        # hold its source until every spare is warm (spares_ready)
        self.ready_dir = tempfile.mkdtemp(prefix="mmbev-spares-")
        self.env = dict(os.environ if env is None else env)
        self.log_dir = log_dir
        self.backoff_s = backoff_s
        self._stopping = False
        self.fatal: Optional[str] = None  # why the run cannot go on: a child's configuration error
        # poll() runs in the run's loop, restart() also from others (the stall watch, the fault suite): one at a time
        self._lock = threading.RLock()

    def _popen(self, c: Child, argv: list) -> subprocess.Popen:
        env = self.env if "--standby" not in argv else dict(self.env, MMBEV_STANDBY_READY_DIR=self.ready_dir)
        out = None
        if self.log_dir:
            os.makedirs(self.log_dir, exist_ok=True)
            out = open(os.path.join(self.log_dir, f"{c.name}.log"), "ab")
        return subprocess.Popen(argv, env=env, stdout=out or None, stderr=subprocess.STDOUT if out else None,
                                start_new_session=True)

    def _spawn(self, c: Child) -> None:
        """Start c: its hot spare takes over when it has one waiting (SIGUSR1), else a new process."""
        spare, c.spare = c.spare, None
        if spare is not None and spare.poll() is None:
            spare.send_signal(signal.SIGUSR1)
            c.proc, c.takeovers = spare, c.takeovers + 1
            log.info("%s: its standby (pid %d) takes over", c.name, spare.pid)
        else:
            c.proc = self._popen(c, c.argv)
            log.info("started %s (pid %d)", c.name, c.proc.pid)
        c.started_at = time.monotonic()
        c.spare_due = c.started_at + self.spare_delay_s

    def _tend_spares(self) -> None:
        """Start the spares that are due, one at a time; replace one that died while waiting."""
        now = time.monotonic()
        for c in self.children.values():
            if not c.standby or c.proc is None or c.proc.poll() is not None:
                continue
            if c.spare is not None and c.spare.poll() is not None:
                log.warning("%s: its standby exited with %s; starting another later", c.name, c.spare.returncode)
                c.spare, c.spare_due = None, now + self.spare_delay_s
            if c.spare is None and now >= c.spare_due and now >= self._next_spare:
                c.spare = self._popen(c, [*c.argv, "--standby"])
                self._next_spare = now + self.spare_stagger_s
                log.info("%s: standby started (pid %d)", c.name, c.spare.pid)

    def start_spares(self) -> list:
        """Start every standby child's spare now (due or not, none staggered): before the source plays, so no spare
        loads its model while the scene runs. Returns the names whose spare started."""
        started = []
        with self._lock:
            for c in self.children.values():
                if c.standby and c.proc is not None and c.proc.poll() is None and c.spare is None:
                    c.spare = self._popen(c, [*c.argv, "--standby"])
                    log.info("%s: standby started (pid %d)", c.name, c.spare.pid)
                    started.append(c.name)
        return started

    def spares_pending(self) -> list:
        """The standby children whose spare is running but has not said it is loaded yet."""
        return [c.name for c in self.children.values()
                if c.spare is not None and c.spare.poll() is None
                and not os.path.exists(os.path.join(self.ready_dir, f"{c.spare.pid}.ready"))]

    def cpu_ticks(self) -> dict:
        """{child (and "<child>.standby"): CPU ticks (utime + stime) used so far} of every running process: sampled
        twice, the difference is each process's CPU over the interval (os.sysconf("SC_CLK_TCK") ticks a second)."""
        out = {}
        procs = [(n, c.proc) for n, c in self.children.items()]
        procs += [(f"{n}.standby", c.spare) for n, c in self.children.items() if c.spare is not None]
        for n, proc in procs:
            if proc is None:
                continue
            try:
                with open(f"/proc/{proc.pid}/stat") as f:
                    rest = f.read().rsplit(")", 1)[1].split()
                out[n] = (proc.pid, int(rest[11]) + int(rest[12]))
            except (OSError, IndexError, ValueError):
                continue
        return out

    def start(self, names=None) -> None:
        """Start the children named (default: every one not started yet)."""
        for c in self.children.values():
            if (names is None or c.name in names) and c.proc is None and not c.exit_codes:
                self._spawn(c)

    def poll(self) -> list:
        """Restart children that exited; returns the names restarted in this call."""
        with self._lock:
            return self._poll()

    def _poll(self) -> list:
        if not self._stopping:
            self._tend_spares()
        restarted = []
        for c in self.children.values():
            if self._stopping or c.restarting or c.proc is None or c.proc.poll() is None:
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
                if c.spare is None or c.spare.poll() is not None:
                    time.sleep(self.backoff_s)  # a spare is loaded already: no crash loop to slow down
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
        procs = [(n, c.proc) for n, c in self.children.items()]
        procs += [(f"{n}.standby", c.spare) for n, c in self.children.items() if c.spare is not None]
        for n, proc in procs:
            if proc is None or proc.poll() is not None:
                continue
            fields = {}
            try:
                with open(f"/proc/{proc.pid}/smaps_rollup") as f:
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

    def restart(self, name: str, reason: str, graceful: bool = False, timeout_s: float = 5.0) -> bool:
        """Stop a running child and start it again; counted like a crash restart. By default SIGKILL (a child
        that stopped making progress: a stopped or hung process ignores SIGTERM); graceful: SIGTERM, then SIGKILL
        after timeout_s (an operator's restart). False when it is not running or out of restarts."""
        c = self.children[name]
        with self._lock:
            if self._stopping or c.restarting or c.proc is None or c.proc.poll() is not None:
                return False
            if not c.may_restart(time.monotonic()):
                log.error("%s: %s; out of restarts (%d within %.0f s)", name, reason, c.max_restarts,
                          c.restart_window_s)
                return False
            log.error("%s: %s; %s and restarting it (%d of %d within %.0f s)", name, reason,
                      "stopping" if graceful else "killing", len(c.restart_times) + 1, c.max_restarts,
                      c.restart_window_s)
            c.restarting = True
            proc = c.proc
        code = None  # the wait happens outside the lock: the run's poll() goes on meanwhile
        try:
            if graceful:
                try:
                    proc.send_signal(signal.SIGTERM)
                    code = proc.wait(timeout_s)
                except subprocess.TimeoutExpired:
                    log.error("%s did not stop within %.1f s; killing%s", name, timeout_s,
                              self._dump_stacks(c, proc))
                except ProcessLookupError:
                    pass
            if code is None:
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    proc.kill()
                code = proc.wait()
            with self._lock:
                c.exit_codes.append(code)
                c.count_restart(time.monotonic())
                if not self._stopping:
                    self._spawn(c)
        finally:
            c.restarting = False
        return True

    def proc_stat(self, name: str) -> Optional[tuple]:
        """(state, CPU ticks used) of a running child from /proc/<pid>/stat: state R running or runnable, S
        sleeping, D in an uninterruptible wait, T stopped (SIGSTOP), t traced, Z zombie. None when not running."""
        c = self.children[name]
        if c.proc is None:
            return None
        try:
            with open(f"/proc/{c.proc.pid}/stat") as f:
                rest = f.read().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            return None
        return rest[0], int(rest[11]) + int(rest[12])  # state; utime + stime

    def pid(self, name: str) -> Optional[int]:
        c = self.children[name]
        return c.proc.pid if c.proc is not None else None

    def _dump_stacks(self, c: Child, proc) -> str:
        """Ask a service process that ignored SIGTERM to write its threads' stacks (STACK_SIGNAL: faulthandler, set
        up by `mmbev service`) before it is killed; what to add to the log line about where they went."""
        if not c.dumps_stacks:
            return ""
        try:
            proc.send_signal(STACK_SIGNAL)
            proc.wait(STACK_DUMP_S)  # the dump is written at once; this only gives it the time
        except (ProcessLookupError, subprocess.TimeoutExpired):
            pass
        return f" (asked for its threads' stacks: the end of {os.path.join(self.log_dir, c.name + '.log')})" \
            if self.log_dir else " (asked for its threads' stacks, on its stderr)"

    def stop(self, timeout_s: float = 5.0) -> dict:
        """SIGTERM every child, then SIGKILL what is left after timeout_s. Returns exit codes."""
        with self._lock:
            self._stopping = True
        for c in self.children.values():
            if c.spare is not None and c.spare.poll() is None:
                c.spare.send_signal(signal.SIGTERM)  # a waiting spare exits at once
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
                log.error("%s did not stop within %.1fs; killing%s", c.name, timeout_s,
                          self._dump_stacks(c, c.proc))
                c.proc.kill()
                codes[c.name] = c.proc.wait()
        for c in self.children.values():
            if c.spare is not None:
                try:
                    c.spare.wait(max(0.05, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    c.spare.kill()
                    c.spare.wait()
        shutil.rmtree(self.ready_dir, ignore_errors=True)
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
    max_gap: float = 0.0  # the longest wait between two of its statuses (s)
    loop_age: float = 0.0  # its newest status: how long since its loop last turned (s)
    max_gap_at: float = 0.0  # when that longest gap ended
    held: bool = False  # silent but running (CPU-starved, or its status held up): judged on silence at stuck_s


class StallWatch:
    """Sees a stage that stops making progress while it should (DESIGN: no silent stall), from the 1 Hz status each
    service publishes (its counters and its inputs' received counts):
    - silent: no status for silent_s although it published before (a hung process, SIGSTOP): the heartbeat
      thread of a live process publishes every watchdog.heartbeat_s whatever its frames cost;
    - busy: the heartbeat goes on but the loop has not turned for stuck_s (stuck inside one call);
    - stuck: its inputs keep arriving but none of its counters moved for stuck_s (it receives, yet does nothing);
    - starved: along an edge (producer, output counter, consumer) the producer's output counter kept moving but the
      consumer received nothing for stuck_s (a lost subscription or link: restarting the consumer re-declares it).
    A process that restarts starts a fresh record (forget()). Pure: fed by the caller, times in monotonic seconds."""

    def __init__(self, silent_s: float = 8.0, stuck_s: float = 10.0, grace_s: float = 10.0, edges=(),
                 common_silent: int = 3):
        self.silent_s, self.stuck_s, self.grace_s = silent_s, stuck_s, grace_s
        # this many services silent at once is the transport (a router or link outage) or this watcher, not them:
        # restarting them all would only lose their warm state; it is recorded in transport_silences instead
        self.common_silent = common_silent
        self.transport_silences: list = []  # (time, [services]) of each episode
        self._common_since: Optional[float] = None
        self.edges = tuple(edges)  # (producer, its output counter, consumer)
        self._seen: dict = {}
        self.events: list = []  # (time, service, reason) of every stall reported
        self.gaps: dict = {}  # service -> longest status gap of its earlier processes (forgotten records)

    def observe(self, service: str, counters: dict, inputs_received: int, now: float,
                loop_age_s: Optional[float] = None) -> None:
        work = int(sum(v for v in counters.values() if isinstance(v, (int, float)) and not isinstance(v, bool)))
        p = self._seen.get(service)
        if p is None:
            self._seen[service] = _Progress(now, now, work, now, int(inputs_received), now, dict(counters),
                                            {k: now for k in counters})
            return
        if isinstance(loop_age_s, (int, float)) and loop_age_s == loop_age_s:
            p.loop_age = float(loop_age_s)
        if now - p.last_status > p.max_gap:
            p.max_gap, p.max_gap_at = now - p.last_status, now
        p.held = False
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

    def hold(self, service: str) -> None:
        """The caller found the silent service running (it used CPU, or is runnable): a busy machine starves it,
        it is not hung; its silence is judged again at stuck_s. Its next status ends the hold."""
        p = self._seen.get(service)
        if p is not None:
            p.stalled_since, p.held = None, True
        for i in range(len(self.events) - 1, -1, -1):  # the stall just reported was not one
            if self.events[i][1] == service:
                del self.events[i]
                break

    def forget(self, service: str) -> None:
        p = self._seen.pop(service, None)
        if p is not None:
            self.gaps[service] = max(self.gaps.get(service, 0.0), p.max_gap)

    def heartbeat_gaps(self) -> dict:
        """{service: the longest wait between two statuses of one process of it} (s): how close a run came to
        the silent_s threshold."""
        out = dict(self.gaps)
        for name, p in self._seen.items():
            out[name] = round(max(out.get(name, 0.0), p.max_gap), 3)
        return out

    def stalled(self, now: float) -> list:
        """(service, reason) of every stage stalled now and not reported yet (each stall is reported once)."""
        out = []
        silent = [n for n, p in self._seen.items() if p.stalled_since is None and now - p.last_status > self.silent_s]
        common = self.common_silent and len(silent) >= self.common_silent
        if common and self._common_since is None:
            self._common_since = now
            self.transport_silences.append((now, sorted(silent)))
        elif not common:
            self._common_since = None
        for name, p in self._seen.items():
            if p.stalled_since is not None:
                continue
            reason = None
            if now - p.last_status > (self.stuck_s if p.held else self.silent_s):
                # no grace: the heartbeat thread beats from the first status on, whatever the frames cost
                if common:
                    continue
                reason = (f"no status for {now - p.last_status:.1f} s although it kept running (starved or stuck)"
                          if p.held else f"no status for {now - p.last_status:.1f} s (hung or stopped)")
            elif now - p.last_status > self.silent_s:
                continue  # held: silent, but running
            elif now - p.first_status < self.grace_s:
                continue  # its first frames warm the model up: slow loops and quiet outputs are not judged yet
            elif p.loop_age > self.stuck_s:
                reason = f"its heartbeat goes on but its loop has not turned for {p.loop_age:.1f} s (stuck in a call)"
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
