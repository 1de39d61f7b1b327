"""The soak behind `mmbev soak`: the mesh on a looping scene for N minutes, sampled as it runs.

Every sample_s: each process's RSS and PSS (Supervisor.memory_bytes) and, from the services' status heartbeats,
their input counters (received, skipped by freshest-wins, decode errors) and their own error counters. Per minute:
full-frame and mandatory-lane latency percentiles and rates from the run collector's records. `summarise` is pure: the
growth of each process's RSS from the end of the warm-up to the end, and the drift of e2e p95 between the first and
the last minutes after warm-up.
"""
from __future__ import annotations

import threading
import time
from typing import Optional

import numpy as np


class SoakSampler:
    def __init__(self, handle, sample_s: float = 10.0, until: Optional[threading.Event] = None):
        self.h, self.sample_s, self.until = handle, sample_s, until  # no samples once the run is told to end
        self.samples: list = []  # {"t_s", "rss_mb": {svc: MB}, "pss_mb", "inputs": {svc: {...}}, "counters"}
        self.t0_ns = time.time_ns()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="soak", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    def _run(self) -> None:
        while not self._stop.wait(self.sample_s):
            if self.until is not None and self.until.is_set():
                return
            mem = self.h.sup.memory_bytes()
            watch = self.h.stall_watch
            inputs = {}
            for svc, ins in dict(getattr(watch, "latest_inputs", {})).items():
                inputs[svc] = {
                    "received": sum(int(v.get("received") or 0) for v in ins.values() if isinstance(v, dict)),
                    "skipped": sum(int(v.get("skipped") or 0) for v in ins.values() if isinstance(v, dict)),
                    "decode_errors": sum(sum((v.get("decode_errors") or {}).values()) for v in ins.values()
                                         if isinstance(v, dict))}
            self.samples.append({
                "t_s": round((time.time_ns() - self.t0_ns) * 1e-9, 1),
                "rss_mb": {n: round(r / 2**20, 1) for n, (r, _) in mem.items()},
                "pss_mb": {n: round(p / 2**20, 1) for n, (_, p) in mem.items()},
                "inputs": inputs,
                "restarts": {n: c.restarts for n, c in self.h.sup.children.items()},
            })


def per_minute(frames: list, lane: list, t0_ns: int, minutes: int) -> list:
    """[{minute, frames, e2e p50/p95/max, lane outputs, lane latency p95}] from frame and lane records."""
    rows = []
    for m in range(minutes):
        a, b = t0_ns + int(m * 60e9), t0_ns + int((m + 1) * 60e9)
        e2e = np.array([f["e2e_latency_s"] for f in frames if a <= f["arrival_wall_ns"] < b
                        and isinstance(f.get("e2e_latency_s"), (int, float))], float)
        ll = np.array([r["mandatory_latency_s"] for r in lane if a <= r["arrival_wall_ns"] < b
                       and isinstance(r.get("mandatory_latency_s"), (int, float))], float)
        rows.append({"minute": m + 1, "frames": int(len(e2e)),
                     "e2e_p50_ms": _pct(e2e, 50), "e2e_p95_ms": _pct(e2e, 95),
                     "e2e_max_ms": round(float(e2e.max()) * 1e3, 1) if len(e2e) else None,
                     "lane_outputs": int(len(ll)), "lane_p95_ms": _pct(ll, 95)})
    return rows


def _pct(v: np.ndarray, q: float) -> Optional[float]:
    return round(float(np.percentile(v, q)) * 1e3, 1) if len(v) else None


def summarise(samples: list, minutes_rows: list, warmup_s: float = 120.0, edge_minutes: int = 5) -> dict:
    """RSS growth per process (%) after warm-up three ways: the last sample against the first (what a glance at
    two `ps` readings gives), and the median and the peak of the last edge_minutes' samples against those of the
    first edge_minutes. A model stage's RSS swings by tens of MB within a minute (heap trims, transient crop
    buffers), so one sample at each end measures where in a swing they fell; the window medians and peaks measure
    a trend. A process restarted meanwhile is flagged (its memory started over). e2e p95 drift (%): the median of
    the last edge_minutes' p95 against the first edge_minutes' after warm-up."""
    samples = [s for s in samples if s.get("rss_mb")]  # (one taken while the mesh was stopping has no processes)
    after = [s for s in samples if s["t_s"] >= warmup_s] or samples
    growth = {}
    if after:
        first, last = after[0], after[-1]
        span = edge_minutes * 60.0
        early = [s for s in after if s["t_s"] < after[0]["t_s"] + span]
        late = [s for s in after if s["t_s"] > last["t_s"] - span]
        pct = lambda a, b: round(100.0 * (b - a) / a, 1)
        for n, v in last["rss_mb"].items():
            base = first["rss_mb"].get(n)
            if not base:
                continue
            e = [s["rss_mb"][n] for s in early if n in s["rss_mb"]]
            l_ = [s["rss_mb"][n] for s in late if n in s["rss_mb"]]
            em, lm, ep, lp = float(np.median(e)), float(np.median(l_)), max(e), max(l_)
            growth[n] = {"start_mb": base, "end_mb": v, "growth_pct": pct(base, v),
                         "early_median_mb": round(em, 1), "late_median_mb": round(lm, 1),
                         "median_growth_pct": pct(em, lm), "early_peak_mb": ep, "late_peak_mb": lp,
                         "peak_growth_pct": pct(ep, lp), "minutes_each": edge_minutes,
                         "restarted": last["restarts"].get(n, 0) != first["restarts"].get(n, 0)}
    warm_min = int(np.ceil(warmup_s / 60.0))
    p95 = [r["e2e_p95_ms"] for r in minutes_rows[warm_min:] if r["e2e_p95_ms"] is not None]
    drift = None
    if len(p95) >= 2:
        k = max(1, min(edge_minutes, len(p95) // 2))
        early, late = float(np.median(p95[:k])), float(np.median(p95[-k:]))
        drift = {"early_p95_ms": round(early, 1), "late_p95_ms": round(late, 1),
                 "drift_pct": round(100.0 * (late - early) / early, 1), "minutes_each": k}
    return {"rss": growth, "e2e_p95_drift": drift}


def figure(samples: list, minutes_rows: list, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (a, b) = plt.subplots(2, 1, figsize=(9, 6.5), sharex=False)
    names = sorted({n for s in samples for n in s["rss_mb"]})
    for n in names:
        t = [s["t_s"] / 60 for s in samples if n in s["rss_mb"]]
        a.plot(t, [s["rss_mb"][n] for s in samples if n in s["rss_mb"]], label=n, lw=1)
    a.set_xlabel("minutes")
    a.set_ylabel("RSS (MB)")
    a.legend(fontsize=7, ncol=3)
    a.grid(alpha=0.3)
    m = [r["minute"] for r in minutes_rows]
    b.plot(m, [r["e2e_p50_ms"] for r in minutes_rows], ".-", label="full frame e2e p50")
    b.plot(m, [r["e2e_p95_ms"] for r in minutes_rows], ".-", label="full frame e2e p95")
    b.plot(m, [r["lane_p95_ms"] for r in minutes_rows], ".-", label="mandatory lane p95")
    b.set_xlabel("minute")
    b.set_ylabel("ms")
    b.legend(fontsize=8)
    b.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
