"""A run's resource meters: the CPU each stage took per frame (CpuMeter) and the children's peak memory
(MemoryPeaks), sampled beside `mmbev up`'s loop.
"""
from __future__ import annotations

import logging
import os
import threading
import time
from typing import Optional

log = logging.getLogger("mmbev.up")


FULL_FRAME_STAGES = ("sync", "camera_encoder", "lidar_encoder", "fusion_head")  # the full frame's CPU


class CpuMeter:
    """Every process's CPU over the run (Supervisor.cpu_ticks every period_s, from the run's loop): cores(t0, t1)
    gives each process's mean cores between two wall instants, from the samples nearest them (a process counts
    only where the same pid spans the interval)."""

    def __init__(self, sup, period_s: float = 1.0):
        self.sup, self.period_s = sup, period_s
        self.samples: list = []  # (wall_ns, {name: (pid, ticks)})
        self._due = 0.0
        self.tick_s = 1.0 / os.sysconf("SC_CLK_TCK")

    def poll(self, force: bool = False) -> None:
        now = time.monotonic()
        if force or now >= self._due:
            self._due = now + self.period_s
            self.samples.append((time.time_ns(), self.sup.cpu_ticks()))

    def cores(self, t0_ns: Optional[int], t1_ns: Optional[int]) -> dict:
        if not isinstance(t0_ns, int) or not isinstance(t1_ns, int) or len(self.samples) < 2:
            return {}
        a = min(self.samples, key=lambda x: abs(x[0] - t0_ns))
        b = min(self.samples, key=lambda x: abs(x[0] - t1_ns))
        span = (b[0] - a[0]) * 1e-9
        if span <= 0:
            return {}
        return {n: round((tb - a[1][n][1]) * self.tick_s / span, 3) for n, (pid, tb) in sorted(b[1].items())
                if n in a[1] and a[1][n][0] == pid}


def cpu_summary(meter: "CpuMeter", frames: list, end_wall_ns: Optional[int]) -> dict:
    """Per-process CPU (cores) from the first full frame out to the source's end (the steady state the planner
    sees), and the full frame's CPU per frame out in that window (its four stages' CPU seconds / frames)."""
    if not frames or not isinstance(end_wall_ns, int):
        return {}
    t0 = min(f["arrival_wall_ns"] for f in frames)
    cores = meter.cores(t0, end_wall_ns)
    if not cores:
        return {}
    window_s = (end_wall_ns - t0) * 1e-9
    n = sum(1 for f in frames if t0 <= f["arrival_wall_ns"] <= end_wall_ns)
    full = sum(cores.get(k, 0.0) for k in FULL_FRAME_STAGES)
    return {"cpu_cores": cores, "cpu_cores_total": round(sum(cores.values()), 3), "cpu_window_s": round(window_s, 2),
            "cpu_full_frame_cores": round(full, 3),
            "cpu_s_per_full_frame": round(full * window_s / n, 4) if n else None}


MEMORY_POLL_S = 2.0  # how often run_up samples the children's memory (peak RSS / PSS in the summary)


class MemoryPeaks:
    """The children's peak RSS / PSS, sampled every MEMORY_POLL_S from a thread of its own: reading smaps_rollup
    walks each process's page tables, which took 1-6 s for the whole mesh with its spares on a loaded 2-core
    machine, and the run's loop (the stall watch) must never wait for it."""

    def __init__(self, sup):
        self.sup, self.rss, self.pss, self.total = sup, {}, {}, 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="memory", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)

    def _run(self) -> None:
        while True:
            mem = self.sup.memory_bytes()
            for n, (rss, pss) in mem.items():
                self.rss[n] = max(self.rss.get(n, 0), rss)
                self.pss[n] = max(self.pss.get(n, 0), pss)
            self.total = max(self.total, sum(pss for _, pss in mem.values()))
            if self._stop.wait(MEMORY_POLL_S):
                return
