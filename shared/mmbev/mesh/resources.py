"""What a service process asks of the OS: its CPU priority (with the mandatory lane on, the lane and the sensor
side first, the optional stages low) and its heap handed back between frames."""
from __future__ import annotations

import logging
import os
import time

from mmbev.config.schema import Config

log = logging.getLogger("mmbev.service")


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


def can_return_to(nice: int) -> bool:
    """Whether this process may lower its nice value back to `nice` after raising it (root, or RLIMIT_NICE)."""
    import resource
    if os.geteuid() == 0:
        return True
    soft, _ = resource.getrlimit(resource.RLIMIT_NICE)
    return soft == resource.RLIM_INFINITY or 20 - soft <= nice


def renice(nice: int) -> bool:
    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)
        return True
    except OSError:
        return False
