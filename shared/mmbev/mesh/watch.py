"""What `mmbev up`'s own Zenoh session does while the mesh runs, besides recording: the stall watch over the
services' status (StatusWatch), the live status line, and the config served as a latest value while no control plane
holds it (ConfigFallback).
"""
from __future__ import annotations

import logging
import time
from typing import Optional

import numpy as np

from mmbev.mesh import decoders
from mmbev.mesh.supervisor import StallWatch
from mmbev.mesh.processes import HEARTBEAT_ONLY, PIPELINE_EDGES, PRIMARY_INPUT, up_queue

log = logging.getLogger("mmbev.up")


def observer_session(profile, endpoint: str):
    """The supervisor's own zenoh session (run collector, config fallback, stall watch), without shared memory.

    Zenoh maps a peer's SHM pool (transport.shared_memory, 256 MiB in the workstation profile) into every process
    that receives a buffer from it, and keeps it mapped for the life of the process, after the peer is gone. A
    supervisor outlives the services of many runs (a bench, a soak with restarts), so each run's publishers would
    add their pools to its memory and keep their /dev/shm segments alive: a 72-run bench filled the 24 GB tmpfs
    and was OOM-killed. What the supervisor takes (detections, status, lane meta) is small; over TCP it costs
    nothing that matters."""
    from mmbev.transport.runtime import open_session
    return open_session(profile, connect=[endpoint], shared_memory=False)


class StatusWatch:
    """run_up's stall detector: the services' status messages into a StallWatch; a stalled stage is logged,
    counted and restarted by the supervisor (mmbev.mesh.supervisor.Supervisor.restart)."""

    def __init__(self, session, robot: str, sup, watch: Optional[StallWatch] = None, watchdog=None):
        from mmbev.transport import topics
        from mmbev.transport.runtime import TopicSubscriber
        wd = watchdog
        self.sup = sup
        self.watch = watch or (StallWatch(wd.silent_s, wd.stuck_s, wd.grace_s, edges=PIPELINE_EDGES) if wd else
                               StallWatch(edges=PIPELINE_EDGES))
        self.subs = {name: TopicSubscriber(session, topics.status_topic(name), robot, **up_queue(f"status/{name}"),
                                           decoder=decoders.decode_status)
                     for name in (*PRIMARY_INPUT, *HEARTBEAT_ONLY, "ingest")}
        self.stalls: list = []  # {"service", "reason", "at_s", "restarted"}
        self.held: list = []  # silent stages found running (starved, not hung): not restarted then
        self._ticks: dict = {}  # service -> (pid, CPU ticks) when its newest status arrived
        self.latest: dict = {}  # service -> the counters of its newest status (the live status line reads them)
        self.latest_inputs: dict = {}  # service -> its newest status's inputs (received, skipped, decode errors)
        self._pids: dict = {}
        self._t0 = time.monotonic()

    def poll(self) -> None:
        now = time.monotonic()
        for name, sub in self.subs.items():
            running = self.sup.pid(name)
            if self._pids.get(name) != running:  # a new process (restarted after a crash, or by us): fresh record
                self.watch.forget(name)
                self._pids[name] = running
            while (st := sub.poll()) is not None:
                if st.meta.get("pid") != running:  # an old process's last words, or not ours
                    continue
                self.latest[name] = st.meta.get("counters") or {}
                self.latest_inputs[name] = st.meta.get("inputs") or {}
                self._ticks[name] = (running, self._cpu(name))
                if name in HEARTBEAT_ONLY:  # no pipeline input: judged on its heartbeat (and its loop) only
                    self.watch.observe(name, st.meta.get("counters") or {}, 0, now, st.meta.get("loop_age_s"))
                    continue
                if name not in PRIMARY_INPUT:  # the source (ingest): no input of its own
                    counters = st.meta.get("counters") or {}
                    if counters.get("done"):  # its scene has ended (its heartbeat may end with it): a producer only
                        self.watch.observe_producer(name, counters, now)
                    else:  # while it plays, a silent source is hung like any stage: judged on its heartbeat
                        self.watch.observe(name, counters, 0, now, None)
                    continue
                primary = (st.meta.get("inputs") or {}).get(PRIMARY_INPUT[name])
                if primary is None:  # not subscribed to its input (an idle stage: lane off, LiDAR-only model)
                    continue
                self.watch.observe(name, st.meta.get("counters") or {}, int(primary.get("received") or 0), now,
                                   st.meta.get("loop_age_s"))
        for name, reason in self.watch.stalled(now):
            if getattr(self.sup.children.get(name), "restarting", False):  # an operator's restart under way
                self.watch.forget(name)
                continue
            if reason.startswith("no status") and "kept running" not in reason and self._running(name):
                self.watch.hold(name)  # silent but working: a starved stage, not a hung one
                self.held.append({"service": name, "at_s": round(now - self._t0, 1)})
                log.warning("%s: %s, but it is running (%s): CPU-starved, not hung; judged again at %.0f s of "
                            "silence", name, reason, self._ticks.get(name), self.watch.stuck_s)
                continue
            restarted = self.sup.restart(name, f"stalled ({reason})")
            self.stalls.append({"service": name, "reason": reason, "at_s": round(now - self._t0, 1),
                                "wall_ns": time.time_ns(), "restarted": restarted})
            if restarted:
                self.watch.forget(name)

    def _cpu(self, name: str) -> Optional[int]:
        stat = getattr(self.sup, "proc_stat", lambda _n: None)(name)
        return stat[1] if stat else None

    def _running(self, name: str) -> bool:
        """Whether a silent stage is still working: runnable now, or it used CPU (> 20 ms) since its last status.
        A stopped (SIGSTOP), dead, or idle-asleep process is not: that one is hung."""
        stat = getattr(self.sup, "proc_stat", lambda _n: None)(name)
        if stat is None:
            return False
        state, ticks = stat
        if state in "TtZXx":
            return False
        pid, before = self._ticks.get(name, (None, None))
        return state == "R" or (before is not None and pid == self.sup.pid(name) and ticks - before > 2)

    def close(self) -> None:
        for s in self.subs.values():
            s.close()


def _p50_p95(values) -> str:
    v = np.asarray([x for x in values if isinstance(x, (int, float))], dtype=float)
    if not len(v):
        return "-"
    return f"{1e3 * np.percentile(v, 50):.0f}/{1e3 * np.percentile(v, 95):.0f} ms"


def live_status_line(collector, latest: dict, elapsed_s: float, window_s: float = 5.0) -> str:
    """The one-line live status `mmbev up` prints every few seconds: full frames out (LiDAR-only among them) and
    their end-to-end p50/p95, the mandatory lane's rate over the last window and its latency p50/p95, live recall
    per bucket as the coordinator scores it (when the source has truth), and a streaming source's clock slip."""
    frames = list(collector.frames)
    lane = list(collector.lane_records)
    now = time.time_ns()
    recent = [r for r in lane if now - int(r.get("arrival_wall_ns") or 0) <= window_s * 1e9]
    if not (latest.get("ingest") or {}).get("messages"):
        return f"{elapsed_s:5.0f} s | starting: the stages load their models, the source waits for them"
    parts = [f"{elapsed_s:5.0f} s", f"full {len(frames)} frames ({sum(f['lidar_only'] for f in frames)} LiDAR-only) "
             f"e2e {_p50_p95(f['e2e_latency_s'] for f in frames)}"]
    if lane:
        parts.append(f"mandatory {len(recent) / window_s:.1f} Hz {_p50_p95(r['mandatory_latency_s'] for r in lane)}")
    recall = (latest.get("coordinator") or {}).get("live_recall") or {}
    scored = {b: v for b, v in recall.items() if isinstance(v, (list, tuple)) and len(v) == 2 and v[0]}
    if scored:
        bits = [f"{'all' if b == 'all' else b.split('_')[0]} {v[1]}/{v[0]}" for b, v in scored.items()
                if b in ("all", "geometry_critical", "safety_critical")]
        parts.append("live recall " + ", ".join(bits))
    slip = (latest.get("ingest") or {}).get("clock_slip_s")
    if slip:
        parts.append(f"world clock slip {slip:.1f} s")
    return " | ".join(parts)


class ConfigFallback:
    """The supervisor's share of config ownership: serve the config as a latest value only while no control plane
    holds its liveliness token, so exactly one answers. It follows config/update, so after a control-plane crash a
    restarted service still gets the last announced version, not the startup one."""

    def __init__(self, session, cfg):
        from mmbev.transport import messages
        from mmbev.transport import topics
        from mmbev.transport.runtime import AliveWatcher, TopicSubscriber
        self._session, self._robot = session, cfg.robot
        self._messages, self._topics = messages, topics
        self._watcher = AliveWatcher(session, cfg.robot)
        self._updates = TopicSubscriber(session, topics.topic("config/update"), cfg.robot, **up_queue("config/update"))
        self._meta = {"version": 1, "store": None, "config": cfg.model_dump(mode="json")}
        self._pub = None
        self.handovers = 0
        self.poll()

    def poll(self) -> None:
        from mmbev.transport.runtime import TopicPublisher
        while (update := self._updates.poll()) is not None:  # every update since the last poll: keep the newest
            self._meta = update.meta
        control_alive = "control" in self._watcher.alive
        if control_alive and self._pub is not None:
            self._pub.close()
            self._pub = None
            self.handovers += 1
        elif not control_alive and self._pub is None:
            self._pub = TopicPublisher(self._session, self._topics.topic("config"), self._robot)
            self._pub.put(self._messages.Message("config", time.time_ns(), "", meta=self._meta))

    def close(self) -> None:
        if self._pub is not None:
            self._pub.close()
        self._updates.close()
        self._watcher.close()
