"""The fault suite behind `mmbev faults`: every process of a running mesh in turn gets each fault, and the run
measures what a car would notice.

Faults:
- kill: SIGKILL (a crash); the supervisor restarts the process.
- stop: SIGSTOP for stop_s, then SIGCONT (a hung process); the stall watch should restart it before the SIGCONT.
- restart: an operator's restart (SIGTERM, then start again: Supervisor.restart(graceful=True)).

For each fault, from the run collector's arrival instants (what a subscriber to detections saw) and the supervisor:
whether any other process exited or was restarted, how long until full detections (and fused ones) came back after
the recovery point (the restart, or the SIGCONT), the longest gap of full frames and of the mandatory lane around
the fault, the frames lost against the rate before it, and what GET /v1/status said meanwhile.

`analyse` is pure (instants in, figures out); `FaultInjector` drives a RunHandle (mmbev.mesh.run.run_up's
on_run hook) from its own thread and only touches processes and HTTP.
"""
from __future__ import annotations

import json
import logging
import os
import signal
import threading
import time
import urllib.error
import urllib.request
from dataclasses import asdict, dataclass, field
from typing import Optional

import numpy as np

log = logging.getLogger("mmbev.faults")

FAULTS = ("kill", "stop", "restart")
# Every process `mmbev up` runs, the router and the control plane included, in the order the suite visits them.
TARGETS = ("camera_encoder", "lidar_encoder", "fusion_head", "mandatory_lane", "coordinator", "sync", "ingest",
           "control", "router")


@dataclass
class FaultResult:
    service: str
    fault: str
    at_s: float  # when it was injected, seconds since the suite began
    recovery_at_s: Optional[float]  # the restart (or the SIGCONT) after it, seconds after the fault
    restarted_by: str  # "supervisor" (it exited), "watchdog" (a stall), "operator" (the restart fault), "" (none)
    detected_s: Optional[float]  # stop: how long the stall watch took to see it
    others_exited: list  # other processes that exited or were restarted meanwhile
    full_resume_s: Optional[float]  # first full detections after the recovery point (None: none in the window)
    own_resume_s: Optional[float]  # first full detections carrying the new process's own work (its publish instant
    # in the frame's walls is after the recovery): for a stage of the full frame, when it is really back
    full_gap_s: float  # the longest gap between full detections in the window
    lane_gap_s: Optional[float]  # the longest gap between mandatory-lane outputs in the window
    lane_during: Optional[int]  # mandatory-lane outputs between the fault and the recovery point
    frames_expected: int  # the rate before the fault, over the window
    frames_out: int
    frames_lost: int
    status_said: list = field(default_factory=list)  # distinct answers of GET /v1/status in the window

    def row(self) -> dict:
        return asdict(self)


def _gap(instants_ns, t0_ns: int, t1_ns: int) -> float:
    """The longest wait (s) between t0 and t1 for the next instant: the gaps between consecutive instants in the
    window, and from t0 to the first / from the last to t1."""
    pts = sorted(int(t) for t in instants_ns if t0_ns <= t <= t1_ns)
    edges = [t0_ns, *pts, t1_ns]
    return float(max(np.diff(edges)) * 1e-9) if len(edges) > 1 else 0.0


def _first_after(instants_ns, t_ns: Optional[int], limit_ns: int) -> Optional[float]:
    if t_ns is None:
        return None
    later = [int(t) for t in instants_ns if t_ns <= t <= limit_ns]
    return (min(later) - t_ns) * 1e-9 if later else None


def analyse(service: str, fault: str, at_s: float, t0_ns: int, t1_ns: int, recovery_ns: Optional[int],
            restarted_by: str, detected_s: Optional[float], others_exited: list, full_ns: list, own_ns: Optional[list],
            lane_ns: Optional[list], baseline_hz: float, status_said: list) -> FaultResult:
    """The figures of one fault from the arrival instants of full detections (full_ns), those among them that carry
    the restarted process's own work (own_ns; None: not a stage of the full frame) and mandatory-lane outputs
    (lane_ns; None: no lane), over the window [t0, t1]."""
    out = sum(1 for t in full_ns if t0_ns <= t <= t1_ns)
    expected = int(round(baseline_hz * (t1_ns - t0_ns) * 1e-9))
    return FaultResult(
        service, fault, round(at_s, 1),
        None if recovery_ns is None else round((recovery_ns - t0_ns) * 1e-9, 2), restarted_by,
        None if detected_s is None else round(detected_s, 2), list(others_exited),
        _round(_first_after(full_ns, recovery_ns, t1_ns)),
        None if own_ns is None else _round(_first_after(own_ns, recovery_ns, t1_ns)),
        round(_gap(full_ns, t0_ns, t1_ns), 2), None if lane_ns is None else round(_gap(lane_ns, t0_ns, t1_ns), 2),
        None if lane_ns is None else sum(1 for t in lane_ns if t0_ns <= t <= (recovery_ns or t1_ns)),
        expected, out, max(0, expected - out), list(status_said))


def _round(v):
    return None if v is None else round(v, 2)


def status_line(doc) -> str:
    """One line of what GET /v1/status said: its health and reasons, or why it gave nothing."""
    if isinstance(doc, str):
        return doc
    reasons = doc.get("degraded_reasons") or []
    return f"{doc.get('health', '?')}" + (": " + "; ".join(reasons) if reasons else "")


def get_status(url: str, timeout_s: float = 1.0):
    try:
        with urllib.request.urlopen(f"{url}/v1/status", timeout=timeout_s) as r:
            return json.loads(r.read())
    except urllib.error.HTTPError as e:
        return f"HTTP {e.code}"
    except (OSError, ValueError) as e:
        return f"unreachable ({type(e).__name__})"


class FaultInjector:
    """Runs the plan [(service, fault), ...] against a RunHandle from a thread; `done` is set at the end."""

    def __init__(self, handle, plan: list, stop_s: float = 4.0, window_s: float = 12.0, warmup_s: float = 240.0,
                 baseline_s: float = 8.0, settle_s: float = 2.0):
        self.h, self.plan = handle, list(plan)
        self.stop_s, self.window_s, self.warmup_s, self.baseline_s, self.settle_s = (stop_s, window_s, warmup_s,
                                                                                     baseline_s, settle_s)
        self.results: list = []
        self.baseline_hz: float = 0.0
        self.lane_baseline_hz: Optional[float] = None
        self.notes: list = []
        self.done = threading.Event()
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="faults", daemon=True)

    def start(self) -> None:
        self._thread.start()

    # ---- what the run's collector saw
    def _full(self):
        frames = list(self.h.collector.frames)
        return ([f["arrival_wall_ns"] for f in frames], [f["arrival_wall_ns"] for f in frames if not f["lidar_only"]])

    def _own(self, service: str, since_ns: Optional[int]) -> Optional[list]:
        """Arrivals of full frames whose `service` step was published after since_ns (None: not a full-frame
        stage, or nothing to compare with)."""
        frames = list(self.h.collector.frames)
        if not any(service in (f.get("walls") or {}) for f in frames[-50:]):
            return None
        if since_ns is None:
            return []
        return [f["arrival_wall_ns"] for f in frames
                if len((f.get("walls") or {}).get(service) or ()) == 3 and f["walls"][service][2] >= since_ns]

    def _lane(self):
        return [r["arrival_wall_ns"] for r in list(self.h.collector.lane_records)]

    def _steady(self, timeout_s: float) -> bool:
        """Full detections, fused ones (with a camera model) and lane outputs (with a lane) arrived lately: the
        mesh has recovered from the fault before, so the next one starts from a whole system."""
        deadline = time.monotonic() + timeout_s
        cfg = self.h.cfg
        lane_on = bool(cfg.lane.enabled and cfg.detector.kind == "learned")
        camera_on = cfg.detector.model == "fusion" or cfg.detector.kind == "classical"
        while time.monotonic() < deadline and not self.done.is_set():
            now = time.time_ns()
            full, fused = self._full()
            lane = self._lane()
            if (full and now - full[-1] < 1.5e9 and (not camera_on or (fused and now - fused[-1] < 3e9))
                    and (not lane_on or (lane and now - lane[-1] < 1e9))):
                return True
            time.sleep(0.2)
        return False

    def _run(self) -> None:
        try:
            if not self._steady(self.warmup_s):
                self.notes.append(f"no steady output within {self.warmup_s:g} s of start: the suite did not run")
                return
            t0 = time.time_ns()
            time.sleep(self.baseline_s)
            t1 = time.time_ns()
            full, _ = self._full()
            lane = self._lane()
            self.baseline_hz = sum(1 for t in full if t0 <= t <= t1) / ((t1 - t0) * 1e-9)
            self.lane_baseline_hz = sum(1 for t in lane if t0 <= t <= t1) / ((t1 - t0) * 1e-9)
            log.info("faults: baseline %.2f full frames/s, lane %.1f Hz", self.baseline_hz, self.lane_baseline_hz)
            for service, fault in self.plan:
                if self.done.is_set():
                    break
                if not self._steady(60.0):
                    self.notes.append(f"before {fault} {service}: output (fused, lane) had not all come back "
                                      f"within 60 s of the fault before")
                self.results.append(self._one(service, fault))
                time.sleep(self.settle_s)
        except Exception as e:  # the suite must end the run, not hang it
            log.exception("fault suite failed")
            self.notes.append(f"the suite failed: {e!r}")
        finally:
            self.done.set()

    def _one(self, service: str, fault: str) -> FaultResult:
        sup, watch = self.h.sup, self.h.stall_watch
        pid = sup.pid(service)
        before = {n: (len(c.exit_codes), c.restarts) for n, c in sup.children.items()}
        stalls_before = len(watch.stalls)
        said: list = []
        t0 = time.time_ns()
        at_s = time.monotonic() - self._t0
        log.info("faults: %s %s (pid %s)", fault, service, pid)
        recovery_ns, restarted_by, detected_s = None, "", None
        if pid is None:
            said.append(f"{service} was not running")
        elif fault == "kill":
            os.killpg(pid, signal.SIGKILL)
        elif fault == "stop":
            os.killpg(pid, signal.SIGSTOP)
        elif fault == "restart":
            # from this thread: Supervisor.restart waits for the exit, the run's loop keeps polling meanwhile
            if sup.restart(service, "fault suite: operator restart", graceful=True):
                recovery_ns, restarted_by = time.time_ns(), "operator"
        cont_at = t0 + int(self.stop_s * 1e9)
        end = t0 + int(self.window_s * 1e9)
        next_status = 0.0
        while time.time_ns() < end:
            now = time.time_ns()
            if fault == "stop" and cont_at is not None and now >= cont_at:
                if sup.pid(service) == pid:  # the watch did not restart it: let it go on
                    try:
                        os.killpg(pid, signal.SIGCONT)
                    except ProcessLookupError:
                        pass
                    if recovery_ns is None:
                        recovery_ns, restarted_by = now, ""
                cont_at = None
            if recovery_ns is None and sup.pid(service) not in (pid, None):
                recovery_ns = now
                restarted_by = "watchdog" if len(watch.stalls) > stalls_before else "supervisor"
            if time.monotonic() >= next_status:
                next_status = time.monotonic() + 0.5
                line = status_line(get_status(self.h.control_url))
                if line not in said:
                    said.append(line)
            time.sleep(0.05)
        if fault == "stop" and sup.pid(service) == pid:
            try:
                os.killpg(pid, signal.SIGCONT)  # never leave a process stopped behind
            except ProcessLookupError:
                pass
        for st in watch.stalls[stalls_before:]:
            if st["service"] == service and detected_s is None:
                detected_s = (st["wall_ns"] - t0) * 1e-9
        others = []
        for n, c in sup.children.items():
            if n != service and (len(c.exit_codes), c.restarts) != before[n]:
                why = [s["reason"] for s in watch.stalls[stalls_before:] if s["service"] == n]
                others.append(f"{n} ({'stall: ' + why[0] if why else 'exit ' + str(c.exit_codes[-1:])})")
        full, _ = self._full()
        lane_on = bool(self.lane_baseline_hz)
        own = self._own(service, recovery_ns)
        lane = self._lane() if lane_on else None
        if service == "mandatory_lane" and lane is not None:  # the lane's own work is its outputs
            own = [t for t in lane if recovery_ns is not None and t >= recovery_ns]
        return analyse(service, fault, at_s, t0, end, recovery_ns, restarted_by, detected_s, others, full, own,
                       lane, self.baseline_hz, said)


def report(results: list, baseline_hz: float, lane_hz: Optional[float], notes: list, header: str) -> str:
    """The fault table as Markdown."""
    lines = [header, "", f"Before the first fault: {baseline_hz:.2f} full frames/s"
             + (f", mandatory lane {lane_hz:.1f} Hz." if lane_hz else "."), "",
             "| service | fault | others exited | restarted by | stall seen after (s) | recovery at (s) | "
             "full detections back after recovery (s) | its own work back (s) | longest full gap (s) | mandatory-lane gap (s) "
             "| lane outputs until recovery | frames lost / expected | /v1/status said |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]

    def f(v):
        return "-" if v is None else f"{v:g}"
    for r in results:
        r = r if isinstance(r, dict) else r.row()
        lines.append(f"| {r['service']} | {r['fault']} | {', '.join(r['others_exited']) or 'none'} | "
                     f"{r['restarted_by'] or '-'} | {f(r['detected_s'])} | {f(r['recovery_at_s'])} | "
                     f"{f(r['full_resume_s'])} | {f(r['own_resume_s'])} | {f(r['full_gap_s'])} | "
                     f"{f(r['lane_gap_s'])} | {f(r['lane_during'])} | {r['frames_lost']} / {r['frames_expected']} | "
                     f"{' → '.join(s.replace('|', '/') for s in r['status_said'])} |")
    if notes:
        lines += ["", "Notes:", ""] + [f"- {n}" for n in notes]
    return "\n".join(lines) + "\n"
