"""The process table and `mmbev up`: every service as its own process on this machine, supervised, plus a recorder
that writes the run's detections (nuScenes results JSON, one entry per keyframe sample) and one JSON line per
processed frame.

Like openpilot's process_config, the whole topology is one table: which processes run, in which order, how they
restart. The services find each other through a local rendezvous router (configs/zenoh/workstation.json5).
"""
from __future__ import annotations

import json
import logging
import os
import signal
import socket
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from mmbev.core.classes import default_attribute
from mmbev.core.geometry import yaw_to_quat
from mmbev.evaluation.live import publication_of
from mmbev.mesh import inputs
from mmbev.mesh.supervisor import Child, StallWatch, Supervisor, python_argv

log = logging.getLogger("mmbev.up")


def _up_queue(name: str) -> dict:
    """The queue `mmbev up` reads a topic with, from the topic table (topics.SUBSCRIPTIONS, service "up")."""
    from mmbev.transport import topics
    queue, depth = topics.subscription("up", name)
    return {"queue": queue, "depth": depth}


@dataclass(frozen=True)
class ProcessSpec:
    name: str
    restart: bool = True  # restart when it exits with an error
    source: bool = False  # the data source: its clean exit means the run's input has ended


# Start order: the router first, consumers before producers, the source last (it also waits for sync).
PROCESSES: tuple[ProcessSpec, ...] = (
    ProcessSpec("control"),  # first: the config owner, so the services find the current version at start
    ProcessSpec("coordinator"),
    ProcessSpec("mandatory_lane"),  # beside the full frame: the braking cone and mandatory objects at sensor rate
    ProcessSpec("fusion_head"),
    ProcessSpec("lidar_encoder"),
    ProcessSpec("camera_encoder"),
    ProcessSpec("sync"),
    ProcessSpec("ingest", source=True),
)
# `mmbev up --record` / `--view`: the recorder and the live viewer at the lowest priority, below the optional full
# frame (lane.optional_nice), so they take only the CPU the mesh leaves and catch up from their queues (at the full
# frame's level they slowed a 2-core machine's mesh: e2e p50 x1.16, p95 x1.32; `make bench-record`)
RECORDER_NICE = 19
MEMORY_POLL_S = 2.0  # how often run_up samples the children's memory (peak RSS / PSS in the summary)
# What the stall watch reads as each pipeline stage's own input (a stage whose input flows must make progress).
PRIMARY_INPUT = {"sync": "sensor/lidar/LIDAR_TOP", "lidar_encoder": "bundle", "camera_encoder": "bundle",
                 "fusion_head": "feature/lidar", "coordinator": "detections",
                 "mandatory_lane": "sensor/lidar/LIDAR_TOP"}
# Watched on their heartbeat alone (no pipeline input): the control plane and the rendezvous router.
HEARTBEAT_ONLY = ("control", "router")
# (producer, its output counter, consumer): when the producer's output flows, the consumer's input must too.
PIPELINE_EDGES = (("ingest", "lidar_sweeps", "sync"), ("ingest", "lidar_sweeps", "mandatory_lane"),
                  ("sync", "bundles", "lidar_encoder"), ("lidar_encoder", "frames", "fusion_head"),
                  ("fusion_head", "frames", "coordinator"))


@dataclass
class RunHandle:
    """What run_up's on_run hook gets: the supervisor, the recorder, the stall watch, the control plane's URL."""
    sup: object
    recorder: object
    stall_watch: object
    control_url: str
    cfg: object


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
        self.subs = {name: TopicSubscriber(session, topics.status_topic(name), robot, **_up_queue(f"status/{name}"),
                                           decoder=inputs.decode_status)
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


def live_status_line(recorder, latest: dict, elapsed_s: float, window_s: float = 5.0) -> str:
    """The one-line live status `mmbev up` prints every few seconds: full frames out (LiDAR-only among them) and
    their end-to-end p50/p95, the mandatory lane's rate over the last window and its latency p50/p95, live recall
    per bucket as the coordinator scores it (when the source has truth), and a streaming source's clock slip."""
    frames = list(recorder.frames)
    lane = list(recorder.lane_records)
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


def observer_session(profile, endpoint: str):
    """The supervisor's own zenoh session (recorder, config fallback, stall watch), without shared memory.

    Zenoh maps a peer's SHM pool (transport.shared_memory, 256 MiB in the workstation profile) into every process
    that receives a buffer from it, and keeps it mapped for the life of the process, after the peer is gone. A
    supervisor outlives the services of many runs (a bench, a soak with restarts), so each run's publishers would
    add their pools to its memory and keep their /dev/shm segments alive: a 72-run bench filled the 24 GB tmpfs
    and was OOM-killed. What the supervisor takes (detections, status, lane meta) is small; over TCP it costs
    nothing that matters."""
    from mmbev.transport.runtime import open_session
    return open_session(profile, connect=[endpoint], shared_memory=False)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def box_to_result(sample_token: str, box) -> dict:
    v = np.nan_to_num(np.asarray(box.velocity, dtype=float))
    speed = float(np.hypot(*v[:2]))
    return {
        "sample_token": sample_token,
        "translation": [float(x) for x in box.center],
        "size": [float(max(x, 1e-3)) for x in box.size_wlh],
        "rotation": [float(x) for x in yaw_to_quat(box.yaw)],
        "velocity": [float(v[0]), float(v[1])],
        "detection_name": box.class_name,
        "detection_score": float(np.clip(box.score, 0.0, 1.0)),
        "attribute_name": default_attribute(box.class_name, speed > 0.5),
    }


class Recorder:
    """Subscribes to detections (FIFO: every frame counts) and ground truth; writes results and frame records."""

    def __init__(self, session, robot: str):
        from mmbev.transport import topics
        from mmbev.transport.runtime import TopicSubscriber
        self.det_sub = TopicSubscriber(session, topics.topic("detections"), robot, **_up_queue("detections"),
                                       decoder=inputs.decode_detections)
        self.mandatory_sub = TopicSubscriber(session, topics.topic("detections/mandatory"), robot,
                                             **_up_queue("detections/mandatory"), decoder=inputs.decode_detections)
        self.truth_sub = TopicSubscriber(session, topics.topic("truth"), robot, **_up_queue("truth"))
        self.source_sub = TopicSubscriber(session, topics.status_topic("ingest"), robot, **_up_queue("status/ingest"),
                                          decoder=inputs.decode_status)
        self.source_end: Optional[dict] = None  # ingest's end-of-source counters, once it has published them
        self.frames: list = []
        self.processed: list = []  # (sensor stamp ns, sample token or "", global boxes) per processed frame
        self.keyframes: list = []  # (sample token, stamp ns) of every keyframe the source published, in order
        self.last_detection_wall = time.monotonic()
        self.mandatory_latency_s: dict = {}
        self.mandatory_arrival_ns: dict = {}  # frame -> wall ns the mandatory set arrived here
        self.mandatory_output_ns: dict = {}  # frame -> wall ns the fusion head published the mandatory set
        self.mandatory_counts: dict = {}
        self.keyframe_wall_ns: dict = {}  # sample token -> the keyframe's exposure instant on the wall clock
        self.full_pubs: list = []  # evaluation.Publication of every full frame (live scoring)
        self.lane_pubs: list = []  # evaluation.Publication of every mandatory-lane output
        self.lane_records: list = []  # one dict per mandatory-lane output: stamps, latency, stages, objects
        self.lane_regions: dict = {}  # lane output stamp -> its pose, decoded region rows, first_seen_ns (misses)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="recorder", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.is_set():
            det = self.det_sub.recv(timeout=0.2)
            while (m := self.mandatory_sub.poll()) is not None:
                if m.meta.get("lane") == "mandatory":  # the mandatory lane (its own numbering, sensor rate)
                    self._lane_output(m)
                    continue
                # the fusion head's own stamp when it has one (the publish instant), else the arrival here
                lat = m.meta.get("mandatory_latency_s")
                if lat is None:
                    lat = (time.time_ns() - m.meta["exposure_wall_ns"]) * 1e-9
                self.mandatory_latency_s[m.meta.get("frame")] = float(lat)
                self.mandatory_arrival_ns[m.meta.get("frame")] = time.time_ns()
                self.mandatory_output_ns[m.meta.get("frame")] = m.meta.get("output_wall_ns")
                self.mandatory_counts[m.meta.get("frame")] = len(m.boxes)
            while (st := self.source_sub.poll()) is not None:
                counters = st.meta.get("counters", {})
                if counters.get("done"):
                    self.source_end = dict(counters, pid=st.meta.get("pid"))
            while (t := self.truth_sub.poll()) is not None:
                if t.sample_token:
                    self.keyframes.append((t.sample_token, int(t.stamp_ns)))
                    wall = (self.truth_sub.last_header or {}).get("m", {}).get("exposure_wall_ns")
                    self.keyframe_wall_ns[t.sample_token] = int(wall) if isinstance(wall, int) else time.time_ns()
            if det is None:
                continue
            self.last_detection_wall = time.monotonic()
            m = det.meta
            self.frames.append({
                "frame": m.get("frame"), "sensor_stamp_ns": det.stamp_ns, "output_stamp_ns": m.get("output_wall_ns"),
                "exposure_wall_ns": m.get("exposure_wall_ns"), "e2e_latency_s": m.get("e2e_latency_s"),
                "keyframe": bool(m.get("keyframe")), "sample_token": m.get("sample_token", ""),
                "sweeps": m.get("sweeps"), "resolution": m.get("resolution"),
                "lidar_only": bool(m.get("lidar_only")), "camera_age_s": m.get("camera_age_s"),
                "cameras": sorted(m.get("cameras", {})),
                "objects": len(det.boxes), "stage_s": m.get("stage_s", {}),
                "arrival_wall_ns": time.time_ns(),
                "mandatory_latency_s": m.get("mandatory_latency_s"),
                "mandatory_arrival_wall_ns": self.mandatory_arrival_ns.get(m.get("frame")),
                "mandatory_output_wall_ns": self.mandatory_output_ns.get(m.get("frame")),
                "mandatory_objects": self.mandatory_counts.get(m.get("frame")),
                # the coordinator's plan the frame ran under (mmbev.coordinator.coordination.plan_record)
                "plan_id": m.get("plan_id"), "plan_keyframe": bool(m.get("plan_keyframe")),
                "plan_full_frame": bool(m.get("plan_full_frame", True)),
                "lidar_roi_count": m.get("lidar_roi_count", 0), "mandatory_roi_count": m.get("mandatory_roi_count", 0),
                "camera_roi_count": m.get("camera_roi_count", 0), "roi_cameras": m.get("roi_cameras", []),
                "lidar_points": m.get("lidar_points"), "lidar_points_kept": m.get("lidar_points_kept"),
                "camera_pixels_fraction": m.get("camera_pixels_fraction"), "slop_s": m.get("slop_s"),
                "decode_fraction": m.get("decode_fraction"), "coasted": m.get("coasted", 0),
                "coasted_age_max_s": m.get("coasted_age_max_s"), "lidar_cell_fraction": m.get("lidar_cell_fraction"),
                "roi_point_fraction": m.get("roi_point_fraction"),
                "walls": m.get("walls", {}),  # stage -> [arrival, pickup, publish] (mmbev.evaluation.latency)
            })
            self.processed.append((int(det.stamp_ns), m.get("sample_token") or "", list(det.boxes)))
            self.full_pubs.append(publication_of(det, time.time_ns()))

    def _lane_output(self, m) -> None:
        now = time.time_ns()
        meta = m.meta
        self.lane_pubs.append(publication_of(m, time.time_ns()))
        self.lane_regions[int(m.stamp_ns)] = {
            "t": meta.get("t"), "q": meta.get("q"), "rows": list(meta.get("region") or []) + list(meta.get("corridor") or []),
            "first_seen_ns": meta.get("first_seen_ns") if isinstance(meta.get("first_seen_ns"), dict) else {}}
        self.lane_records.append({
            "sensor_stamp_ns": int(m.stamp_ns), "exposure_wall_ns": meta.get("exposure_wall_ns"),
            "output_wall_ns": meta.get("output_wall_ns"), "arrival_wall_ns": now,
            "mandatory_latency_s": meta.get("mandatory_latency_s"), "stage_s": meta.get("stage_s", {}),
            "objects": len(m.boxes), "windows": meta.get("windows"), "decode_fraction": meta.get("decode_fraction"),
            "mandatory_objects_followed": meta.get("mandatory_objects_followed")})

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        for s in (self.det_sub, self.mandatory_sub, self.truth_sub, self.source_sub):
            s.close()

    def used_camera(self) -> bool:
        """Whether any full frame of the run fused camera features: False for a LiDAR-only model or profile, or a
        run whose every frame fell back to LiDAR-only (the results' meta.use_camera)."""
        return any(not f["lidar_only"] for f in self.frames)

    def live_results_document(self, max_age_s: float) -> tuple[dict, dict, dict]:
        """The live score's results document (evaluation.live_detections): at each keyframe's exposure instant, the
        newest full frame and mandatory set published by then, moved by v*dt, merged; the same boxes as a
        tracking-results document; the coverage."""
        from mmbev.evaluation.nuscenes import live_detections
        kf = [(tok, stamp, self.keyframe_wall_ns.get(tok, 0)) for tok, stamp in self.keyframes]
        boxes, coverage = live_detections(kf, self.full_pubs, self.lane_pubs, max_age_s)
        return (*results_documents(boxes, self.used_camera()), coverage)

    def results_document(self, carry_max_age_s: float) -> tuple[dict, dict, dict]:
        """The nuScenes results document, one entry per keyframe sample the source published, the same boxes as a
        tracking-results document, and how each was covered (evaluation.keyframe_detections). A keyframe whose own
        frame freshest-wins skipped is scored from what the system knew then: the latest processed frame at most
        carry_max_age_s older, moved by v * dt; with none, an empty list, and the score says so."""
        from mmbev.evaluation.nuscenes import keyframe_detections
        boxes, coverage = keyframe_detections(self.keyframes, self.processed, carry_max_age_s)
        if coverage.own < len(self.keyframes):
            log.info("keyframes: %d processed themselves, %d carried from an earlier frame, %d with nothing",
                     coverage.own, coverage.carried, coverage.none)
        return (*results_documents(boxes, self.used_camera()), coverage.as_dict())


def _results_doc(results: dict, use_camera: bool) -> dict:
    return {"meta": {"use_camera": bool(use_camera), "use_lidar": True, "use_radar": False, "use_map": False,
                     "use_external": False}, "results": results}


def results_documents(boxes: dict, use_camera: bool) -> tuple[dict, dict]:
    """{sample_token: tracked Box3D list (global)} -> (nuScenes detection results, nuScenes tracking results: the
    same boxes with their track ids, evaluation.tracking.tracking_document)."""
    from mmbev.evaluation.tracking import tracking_document, tracking_id_of
    entries = {t: [(box_to_result(t, b), tracking_id_of(b)) for b in bs] for t, bs in boxes.items()}
    detection = _results_doc({t: [e for e, _ in es] for t, es in entries.items()}, use_camera)
    return detection, tracking_document(entries, detection["meta"])


def lane_summary(records: list, duration_s: Optional[float]) -> dict:
    """The mandatory lane's figures: outputs, rate over the scene, latency sensor exposure -> publish."""
    lat = np.array([r["mandatory_latency_s"] for r in records if r.get("mandatory_latency_s") is not None], float)
    if not lat.size:
        return {"lane_frames": 0}
    walls = sorted(r["output_wall_ns"] for r in records if isinstance(r.get("output_wall_ns"), int))
    span = (walls[-1] - walls[0]) * 1e-9 if len(walls) > 1 else 0.0
    gaps = np.diff(walls) * 1e-9 if len(walls) > 1 else np.zeros(0)
    stamps = sorted(int(r["sensor_stamp_ns"]) for r in records if isinstance(r.get("sensor_stamp_ns"), int))
    sensor_span = (stamps[-1] - stamps[0]) * 1e-9 if len(stamps) > 1 else 0.0
    stages: dict = {}
    for r in records:
        for k, v in (r.get("stage_s") or {}).items():
            stages.setdefault(k, []).append(v)
    return {"lane_frames": int(lat.size), "lane_rate_hz": (len(walls) - 1) / span if span > 0 else None,
            # per second of sensor time: the same as lane_rate_hz at real time, what to judge by when the world
            # played slower than real time (a scene rendered as it played)
            "lane_rate_sensor_hz": (len(stamps) - 1) / sensor_span if sensor_span > 0 else None,
            "lane_latency_mean_s": float(lat.mean()), "lane_latency_p50_s": float(np.percentile(lat, 50)),
            "lane_latency_p95_s": float(np.percentile(lat, 95)), "lane_latency_max_s": float(lat.max()),
            "lane_gap_p95_s": float(np.percentile(gaps, 95)) if gaps.size else None,
            "lane_gap_max_s": float(gaps.max()) if gaps.size else None,
            "lane_stage_median_s": {k: float(np.median(v)) for k, v in sorted(stages.items())},
            "lane_stage_p95_s": {k: float(np.percentile(v, 95)) for k, v in sorted(stages.items())}}


def summarize(frames: list, mandatory_latency: Optional[dict] = None) -> dict:
    from mmbev.evaluation.latency import summarize_breakdown
    lat = np.array([f["e2e_latency_s"] for f in frames if f.get("e2e_latency_s") is not None], dtype=float)
    stages: dict = {}
    for f in frames:
        for k, v in (f.get("stage_s") or {}).items():
            stages.setdefault(k, []).append(v)
    out = {
        "frames": len(frames),
        "lidar_only_frames": int(sum(f["lidar_only"] for f in frames)),
        "roi_frames": int(sum(not f.get("plan_full_frame", True) for f in frames)),
        "plan_keyframes": int(sum(bool(f.get("plan_keyframe")) for f in frames)),
        "e2e_mean_s": float(lat.mean()) if lat.size else None,
        "e2e_p50_s": float(np.percentile(lat, 50)) if lat.size else None,
        "e2e_p95_s": float(np.percentile(lat, 95)) if lat.size else None,
        "e2e_max_s": float(lat.max()) if lat.size else None,
        "stage_median_s": {k: float(np.median(v)) for k, v in sorted(stages.items())},
        "stage_p95_s": {k: float(np.percentile(v, 95)) for k, v in sorted(stages.items())},
        "breakdown": summarize_breakdown(frames),
    }
    if mandatory_latency:
        ml = np.array(list(mandatory_latency.values()), dtype=float)
        out["mandatory_mean_s"], out["mandatory_p95_s"] = float(ml.mean()), float(np.percentile(ml, 95))
    return out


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


SPARE_WAIT_S = 240.0  # the longest a run waits for its hot spares to load before the source plays


def warm_spares(sup, timeout_s: float, poll_s: float = 0.2) -> list:
    """Start every hot spare now and wait until each has loaded its model (or timeout_s passed; logged, the run
    goes on). Restarts the supervisor does meanwhile are handled (sup.poll). Returns the spares still loading."""
    if not sup.start_spares():
        return []
    t0 = time.monotonic()
    log.info("hot spares loading before the source plays: %s", ", ".join(sup.spares_pending()))
    while (pending := sup.spares_pending()) and time.monotonic() - t0 < timeout_s:
        sup.poll()
        if sup.fatal:
            return pending
        time.sleep(poll_s)
    if pending:
        log.warning("hot spares of %s not loaded after %.0f s: the source plays anyway", ", ".join(pending),
                    timeout_s)
    else:
        log.info("hot spares loaded in %.1f s", time.monotonic() - t0)
    return pending


def run_up(source: str, seed: int, mode: Optional[str], profile: Optional[str], duration_s: float, rate: float,
           results_path: Optional[str], frames_path: Optional[str], port: Optional[int], log_dir: Optional[str],
           config: Optional[str] = None, drain_timeout_s: float = 900.0, on_started=None,
           status_every_s: float = 5.0, loop: int = 1, until: Optional[threading.Event] = None,
           on_run=None, record_path: Optional[str] = None, record_topics=None,
           view_port: Optional[int] = None, tracking_results_path: Optional[str] = None) -> dict:
    """Run the mesh until the source ends (or duration_s of source time), drain, stop; return the summary.
    loop: passes of the source (0: until stopped); until: an event that ends the run early (no drain);
    on_run(RunHandle): called once everything is started (the fault suite and the soak drive the run from it);
    record_path: record the run into this MCAP file (a `mmbev record` process of its own at RECORDER_NICE: every
    stage preempts it, it takes what the mesh leaves and catches up from its queues), started before the source
    streams; record_topics:
    its topics, default mmbev.record.mcap_writer.DEFAULT_TOPICS), summary["recording"] says what it holds;
    view_port: serve the run live to Foxglove on ws://127.0.0.1:<view_port> (a `mmbev view` process of its own, at
    the same nice level, not restarted); tracking_results_path: the results (both documents, like results_path)
    in nuScenes tracking format too, each box's tracking_id its fusion-head track."""
    from mmbev.config.schema import load_config
    from mmbev.stages.ingest.sources import check_source, open_source

    overrides = {"pipeline": {"mode": mode}} if mode else {}
    cfg = load_config(config, profile=profile, overrides=overrides)
    check_source(source)  # a source that does not exist stops the run before anything starts
    port = port or cfg.transport.router_port
    endpoint = f"tcp/127.0.0.1:{port}"
    env = dict(os.environ, MMBEV_ZENOH_CONNECT=endpoint)
    env.pop("MMBEV_ZENOH_LISTEN", None)
    control_port = cfg.control.port
    if not port_free(cfg.control.host, control_port):  # e.g. a second run on this machine
        control_port = free_port()
        log.warning("control port %d is in use: this run's control plane listens on %s:%d",
                    cfg.control.port, cfg.control.host, control_port)
        env["MMBEV_CONTROL__PORT"] = str(control_port)
    common = []
    if config:
        common += ["--config", str(config)]
    if profile:
        common += ["--profile", profile]
    if mode:
        common += ["--mode", mode]
    children = [Child("router", python_argv_module("mmbev.transport.router", "--listen", endpoint, "--robot", cfg.robot,
                                                   "--heartbeat-s", str(cfg.watchdog.heartbeat_s)))]
    for spec in PROCESSES:
        argv = python_argv("service", spec.name, *common)
        if spec.source:
            argv += ["--source", source, "--seed", str(seed), "--duration", str(duration_s), "--rate", str(rate),
                     "--linger-s", "86400", "--loop", str(loop),
                     # Stream only once every stage is up (the model services load their weights before they
                     # declare liveliness), so the first seconds of a scene are not lost to start-up.
                     "--wait-for", ",".join(p.name for p in PROCESSES if not p.source)]
        children.append(Child(spec.name, argv, restart=spec.restart, standby=spec.name in cfg.watchdog.standby,
                              dumps_stacks=True))
    record_summary = None
    if record_path:  # its own process (the run's measurements share no GIL or core time with it), not restarted: a
        # second recorder would start the file anew; killed, the file still reads up to its last flush
        fd, record_summary = tempfile.mkstemp(prefix="mmbev-record-", suffix=".json")
        os.close(fd)
        argv = python_argv("record", "--out", str(record_path), "--connect", endpoint, "--robot", cfg.robot,
                           "--summary", record_summary, "--nice", str(RECORDER_NICE))
        argv += ["--config", str(config)] if config else []
        argv += ["--topics", *record_topics] if record_topics else []
        children.insert(1, Child("recorder", argv, restart=False))
    if view_port is not None:  # like the recorder: its own process, before the source streams
        argv = python_argv("view", "--port", str(view_port), "--connect", endpoint, "--robot", cfg.robot,
                           "--nice", str(RECORDER_NICE))
        argv += ["--config", str(config)] if config else []
        children.insert(1, Child("viewer", argv, restart=False))
    sup = Supervisor(children, env=env, log_dir=log_dir, spare_delay_s=cfg.watchdog.standby_delay_s)
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    session = None
    recorder = None
    config_owner = None
    stall_watch = None
    memory = None
    try:
        # The control plane first; then the source (a sim scene not cached yet: its world is built here once and
        # kept for ingest's render workers, seconds the control plane does not wait for); then the pipeline.
        sup.start(["router", "control"])
        src = open_source(source, seed, duration_s, cfg.sim.cache_dir, sim=cfg.sim, stream=True)
        src.close()
        log.info("source: %s", src.description)
        sup.start([c for c in sup.children if c != "ingest"])
        # the hot spares load now, before the source plays (ingest waits for the stages' liveliness), so none
        # takes CPU from the running stages while the scene is live: the first seconds are the steady state
        warm_spares(sup, SPARE_WAIT_S)
        sup.start()
        session = observer_session(cfg.transport.zenoh_profile, endpoint)
        recorder = Recorder(session, cfg.robot)
        recorder.start()
        # The control plane owns the run's config; until it is alive (and whenever it is not), the supervisor
        # answers the config as a latest value: the one it loaded, then the last version the control plane announced.
        config_owner = ConfigFallback(session, cfg)
        stall_watch = StatusWatch(session, cfg.robot, sup, watchdog=cfg.watchdog)
        if on_started:
            on_started(sup, recorder)
        if on_run:
            on_run(RunHandle(sup, recorder, stall_watch, f"http://{cfg.control.host}:{control_port}", cfg))
        ingest = sup.children["ingest"]
        source_done = False
        memory = MemoryPeaks(sup)
        memory.start()
        cpu = CpuMeter(sup)
        started = next_status = time.monotonic()
        slow_steps: dict = {}  # step -> the longest it took (s), when over a second: the watch was blind meanwhile
        while not stop.is_set() and not (until is not None and until.is_set()):
            t_step = time.monotonic()
            cpu.poll(force=not source_done and recorder.source_end is not None)
            sup.poll()
            t_step = _timed(slow_steps, "supervisor.poll", t_step)
            if sup.fatal:  # a service refused its configuration: the run cannot be what was asked for
                break
            config_owner.poll()
            t_step = _timed(slow_steps, "config_owner.poll", t_step)
            stall_watch.poll()
            t_step = _timed(slow_steps, "stall_watch.poll", t_step)
            if status_every_s > 0 and time.monotonic() >= next_status + status_every_s:
                next_status = time.monotonic()
                log.info("%s", live_status_line(recorder, stall_watch.latest, next_status - started))
            # (a clean exit, not one the supervisor made restarting it: it leaves no process behind)
            # (the end of the running ingest's source: one stopped to be restarted also says "done" as it goes)
            ended = (recorder.source_end is not None and not ingest.restarting
                     and recorder.source_end.get("pid") in (None, sup.pid("ingest")))
            if not source_done and (ended or
                                    (ingest.exit_codes and ingest.exit_codes[-1] == 0 and ingest.proc is None)):
                source_done, done_at = True, time.monotonic()
            if source_done:
                # Drain. The sync baseline owes one frame per sweep and may work through a long backlog: wait for
                # all of them (or for output to stall). Async owes nothing: stop once output has ceased.
                owed = (recorder.source_end or {}).get("lidar_sweeps") if cfg.pipeline.mode == "sync" else None
                idle = time.monotonic() - max(recorder.last_detection_wall, done_at)
                if owed is not None and len(recorder.frames) >= owed:
                    break
                if idle > (15.0 if owed is not None else 3.0) or time.monotonic() - done_at > drain_timeout_s:
                    break
            stop.wait(0.2)
    finally:
        if memory is not None:
            memory.stop()
        alive_at_end = sup.alive()
        codes = sup.stop()
        if recorder:
            recorder.stop()
        if config_owner:
            config_owner.close()
        if stall_watch:
            stall_watch.close()
        if session is not None:
            session.close()
        for s, h in previous.items():
            signal.signal(s, h)
    if sup.fatal:
        from mmbev.config.schema import ConfigError
        if record_summary is not None:
            Path(record_summary).unlink(missing_ok=True)
        raise ConfigError(f"a service refused its configuration: {sup.fatal}")
    summary = summarize(recorder.frames, recorder.mandatory_latency_s)
    end_wall = (recorder.source_end or {}).get("end_wall_ns")
    # frames out while the scene was still playing: what a consumer gets live, not after the drive is over
    summary["frames_live"] = (sum(1 for f in recorder.frames if f["arrival_wall_ns"] <= end_wall)
                              if isinstance(end_wall, int) else None)
    summary.update(cpu_summary(cpu, recorder.frames, end_wall))
    # a scene rendered as it played: how far its clock slipped behind real time (0 when it kept up or was cached)
    summary["source_streamed"] = src.streaming
    summary["source_clock_slip_s"] = (recorder.source_end or {}).get("clock_slip_s")
    summary["source_errors"] = (recorder.source_end or {}).get("source_errors", {})  # a recording's skipped messages
    frames_doc, frames_tracks, coverage = recorder.results_document(cfg.eval.carry_max_age_s)
    live_doc, live_tracks, live_coverage = recorder.live_results_document(cfg.eval.live_max_age_s)
    # Live runs are scored the way a planner sees them; the sync baseline (every bundle, no time pressure) by each
    # keyframe's own frame, which is how offline accuracy is checked. Both documents are written.
    live_scored = cfg.pipeline.mode != "sync"
    document = live_doc if live_scored else frames_doc
    summary.update(lane_summary(recorder.lane_records, duration_s))
    summary.update(scoring="live" if live_scored else "frames", live_coverage=live_coverage,
                   lane_enabled=bool(cfg.lane.enabled and cfg.detector.kind == "learned"))
    summary.update(mode=cfg.pipeline.mode, source=source, seed=seed, keyframes=len(recorder.keyframes),
                   keyframes_processed=coverage["own"], keyframe_coverage=coverage,
                   restarts={c.name: c.restarts for c in sup.children.values()}, exit_codes=codes,
                   standby_takeovers={c.name: c.takeovers for c in sup.children.values() if c.standby},
                   stalls=stall_watch.stalls if stall_watch else [],
                   transport_silences=stall_watch.watch.transport_silences if stall_watch else [],
                   stalls_held=stall_watch.held if stall_watch else [],
                   slow_loop_steps_s=slow_steps,
                   heartbeat_max_gap_s=stall_watch.watch.heartbeat_gaps() if stall_watch else {},
                   alive_at_end=alive_at_end, dataset=str(src.dataroot),
                   control_url=f"http://{cfg.control.host}:{control_port}",
                   peak_rss_mb={n: round(v / 2**20, 1) for n, v in memory.rss.items()},
                   peak_pss_mb={n: round(v / 2**20, 1) for n, v in memory.pss.items()},
                   peak_pss_total_mb=round(memory.total / 2**20, 1))
    if live_scored and src.dataroot:
        summary["live_misses"] = _live_misses(recorder, str(src.dataroot), cfg)
    if record_summary is not None:
        summary["recording"] = _recording_summary(record_summary, record_path, codes.get("recorder"))
    if results_path:
        Path(results_path).parent.mkdir(parents=True, exist_ok=True)
        Path(results_path).write_text(json.dumps(document))
        other = frames_doc if live_scored else live_doc
        Path(results_path).with_suffix(".frames.json" if live_scored else ".live.json").write_text(json.dumps(other))
    if tracking_results_path:  # the same two documents in nuScenes tracking format (mmbev eval --tracking)
        Path(tracking_results_path).parent.mkdir(parents=True, exist_ok=True)
        Path(tracking_results_path).write_text(json.dumps(live_tracks if live_scored else frames_tracks))
        Path(tracking_results_path).with_suffix(".frames.json" if live_scored else ".live.json").write_text(
            json.dumps(frames_tracks if live_scored else live_tracks))
    summary["use_camera"] = recorder.used_camera()
    if frames_path:
        Path(frames_path).parent.mkdir(parents=True, exist_ok=True)
        with open(frames_path, "w") as f:
            for fr in recorder.frames:
                f.write(json.dumps(fr) + "\n")
        with open(Path(frames_path).with_suffix(".lane.jsonl"), "w") as f:
            for rec in recorder.lane_records:
                f.write(json.dumps(rec) + "\n")
    return summary


def _live_misses(recorder, dataroot: str, cfg) -> Optional[dict]:
    """Every mandatory instance the live run missed, named with its cause (evaluation.misses); None when the
    dataset cannot be read (logged)."""
    from mmbev.evaluation.misses import live_misses
    from mmbev.evaluation.nuscenes import EvaluationError, load_nuscenes, load_velocity_sidecar
    try:
        nusc = load_nuscenes(dataroot)
        kf = [(tok, stamp, recorder.keyframe_wall_ns.get(tok, 0)) for tok, stamp in recorder.keyframes]
        return live_misses(nusc, kf, recorder.full_pubs, recorder.lane_pubs, cfg, recorder.lane_regions,
                           load_velocity_sidecar(dataroot))
    except (EvaluationError, OSError, ValueError, KeyError) as err:
        log.warning("naming the live misses failed: %s", err)
        return None


def _recording_summary(path: str, record_path: str, exit_code) -> dict:
    """What the run's recorder process said it wrote (mmbev record --summary), and its exit code."""
    try:
        out = json.loads(Path(path).read_text() or "null")
    except (OSError, ValueError):
        out = None
    finally:
        Path(path).unlink(missing_ok=True)
    if not isinstance(out, dict):
        out = {"path": str(record_path), "failed": f"the recorder left no summary (exit code {exit_code}); the file "
                                                   f"reads up to its last flush"}
    out["exit_code"] = exit_code
    return out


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


def _timed(slow: dict, step: str, since: float) -> float:
    """Note a step of run_up's loop that took over a second (logged: the stall watch was blind meanwhile)."""
    now = time.monotonic()
    if now - since > 1.0:
        log.warning("run loop: %s took %.1f s", step, now - since)
        slow[step] = round(max(slow.get(step, 0.0), now - since), 2)
    return now


def port_free(host: str, port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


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
        self._updates = TopicSubscriber(session, topics.topic("config/update"), cfg.robot, **_up_queue("config/update"))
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


def python_argv_module(module: str, *args: str) -> list:
    import sys
    return [sys.executable, "-m", module, *args]
