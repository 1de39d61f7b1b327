"""`mmbev up`: the whole mesh on this machine (mesh.processes' table), supervised, until its source ends; then the
run's summary, results documents and frame records (mesh.results), its CPU and memory (mesh.meters).
"""
from __future__ import annotations

import json
import logging
import os
import signal
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from pydantic import BaseModel, ConfigDict, Field

from mmbev.config.schema import schema_default

from mmbev.mesh.supervisor import Child, Supervisor, python_argv
from mmbev.mesh.meters import CpuMeter, MemoryPeaks, cpu_summary
from mmbev.mesh.processes import PROCESSES, RECORDER_NICE, free_port, port_free, python_argv_module
from mmbev.mesh.results import RunCollector, lane_summary, live_misses_of, summarize
from mmbev.mesh.watch import ConfigFallback, StatusWatch, live_status_line, observer_session

log = logging.getLogger("mmbev.up")


@dataclass
class RunHandle:
    """What run_up's on_run hook gets: the supervisor, the run's collector (mesh.results.RunCollector), the stall
    watch, the control plane's URL."""
    sup: object
    collector: object
    stall_watch: object
    control_url: str
    cfg: object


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


class UpOptions(BaseModel):
    """One `mmbev up` run: what it plays, how, and where its outputs go (every caller builds one of these)."""
    model_config = ConfigDict(extra="forbid", frozen=True)

    source: str = Field(description="sim:SCENARIO, nuscenes:DIR or mcap:FILE")
    seed: int = Field(schema_default("sim.seed"), ge=0, le=2**31 - 1, description="the world's seed (sim sources)")
    mode: Optional[str] = Field(None, description="pipeline.mode override (async | sync)")
    profile: Optional[str] = Field(None, description="a config profile (dense, scheduler-only, mmbev, ...)")
    config: Optional[str] = Field(None, description="a config file under the profile")
    duration_s: float = Field(0.0, ge=0, description="source seconds to play (0: all of it)")
    rate: float = Field(1.0, gt=0, description="replay rate (1: real time)")
    loop: int = Field(1, ge=0, description="passes of the source (0: until stopped)")
    results_path: Optional[str] = Field(None, description="nuScenes results JSON (both documents: see run_up)")
    tracking_results_path: Optional[str] = Field(None, description="the same documents in tracking format, each "
                                                 "box's tracking_id its fusion-head track")
    frames_path: Optional[str] = Field(None, description="one JSON line per processed frame (and .lane.jsonl)")
    port: Optional[int] = Field(None, ge=1, le=65535, description="the router's port (default transport.router_port)")
    log_dir: Optional[str] = Field(None, description="one log file per process here")
    drain_timeout_s: float = Field(900.0, gt=0, description="the longest the drain waits after the source ends")
    status_every_s: float = Field(5.0, ge=0, description="a live status line this often (0: never)")
    record_path: Optional[str] = Field(None, description="record the run into this MCAP file (a `mmbev record` "
                                       "process of its own at RECORDER_NICE, started before the source streams)")
    record_topics: Optional[tuple[str, ...]] = Field(None, description="its topics (default "
                                                     "mmbev.record.mcap_writer.DEFAULT_TOPICS)")
    view_port: Optional[int] = Field(None, ge=1, le=65535, description="serve the run live to Foxglove on "
                                     "ws://127.0.0.1:<view_port> (a `mmbev view` process, not restarted)")


def _children(opts: UpOptions, cfg, endpoint: str, record_summary: Optional[str]) -> list:
    """The router, every service of the process table, and the recorder / viewer the options ask for."""
    common = []
    if opts.config:
        common += ["--config", str(opts.config)]
    if opts.profile:
        common += ["--profile", opts.profile]
    if opts.mode:
        common += ["--mode", opts.mode]
    children = [Child("router", python_argv_module("mmbev.transport.router", "--listen", endpoint, "--robot", cfg.robot,
                                                   "--heartbeat-s", str(cfg.watchdog.heartbeat_s)))]
    for spec in PROCESSES:
        argv = python_argv("service", spec.name, *common)
        if spec.source:
            argv += ["--source", opts.source, "--seed", str(opts.seed), "--duration", str(opts.duration_s),
                     "--rate", str(opts.rate), "--linger-s", "86400", "--loop", str(opts.loop),
                     # Stream only once every stage is up (the model services load their weights before they
                     # declare liveliness), so the first seconds of a scene are not lost to start-up.
                     "--wait-for", ",".join(p.name for p in PROCESSES if not p.source)]
        children.append(Child(spec.name, argv, restart=spec.restart, standby=spec.name in cfg.watchdog.standby,
                              dumps_stacks=True))
    config = ["--config", str(opts.config)] if opts.config else []
    if record_summary is not None:  # its own process (the run's measurements share no GIL or core time with it),
        # not restarted: a second recorder would start the file anew; killed, the file still reads up to its last flush
        argv = python_argv("record", "--out", str(opts.record_path), "--connect", endpoint, "--robot", cfg.robot,
                           "--summary", record_summary, "--nice", str(RECORDER_NICE), *config)
        argv += ["--topics", *opts.record_topics] if opts.record_topics else []
        children.insert(1, Child("recorder", argv, restart=False))
    if opts.view_port is not None:  # like the recorder: its own process, before the source streams
        argv = python_argv("view", "--port", str(opts.view_port), "--connect", endpoint, "--robot", cfg.robot,
                           "--nice", str(RECORDER_NICE), *config)
        children.insert(1, Child("viewer", argv, restart=False))
    return children


def run_up(opts: UpOptions, on_started=None, on_run=None, until: Optional[threading.Event] = None) -> dict:
    """Run the mesh until the source ends (or opts.duration_s of source time), drain, stop; return the summary.
    on_started(sup, collector) and on_run(RunHandle): called once everything is started (the fault suite and the soak
    drive the run from on_run); until: an event that ends the run early (no drain). summary["recording"] says what
    a recording holds. The results documents: see _write_outputs."""
    from mmbev.config.schema import load_config
    from mmbev.stages.ingest.sources import check_source, open_source

    cfg = load_config(opts.config, profile=opts.profile,
                      overrides={"pipeline": {"mode": opts.mode}} if opts.mode else {})
    check_source(opts.source)  # a source that does not exist stops the run before anything starts
    endpoint = f"tcp/127.0.0.1:{opts.port or cfg.transport.router_port}"
    env = dict(os.environ, MMBEV_ZENOH_CONNECT=endpoint)
    env.pop("MMBEV_ZENOH_LISTEN", None)
    control_port = cfg.control.port
    if not port_free(cfg.control.host, control_port):  # e.g. a second run on this machine
        control_port = free_port()
        log.warning("control port %d is in use: this run's control plane listens on %s:%d",
                    cfg.control.port, cfg.control.host, control_port)
        env["MMBEV_CONTROL__PORT"] = str(control_port)
    control_url = f"http://{cfg.control.host}:{control_port}"
    record_summary = None
    if opts.record_path:
        fd, record_summary = tempfile.mkstemp(prefix="mmbev-record-", suffix=".json")
        os.close(fd)
    sup = Supervisor(_children(opts, cfg, endpoint, record_summary), env=env, log_dir=opts.log_dir,
                     spare_delay_s=cfg.watchdog.standby_delay_s)
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    session = collector = config_owner = stall_watch = memory = None
    try:
        # The control plane first; then the source (a sim scene not cached yet: its world is built here once and
        # kept for ingest's render workers, seconds the control plane does not wait for); then the pipeline.
        sup.start(["router", "control"])
        src = open_source(opts.source, opts.seed, opts.duration_s, cfg.sim.cache_dir, sim=cfg.sim, stream=True)
        src.close()
        log.info("source: %s", src.description)
        sup.start([c for c in sup.children if c != "ingest"])
        # the hot spares load now, before the source plays (ingest waits for the stages' liveliness), so none
        # takes CPU from the running stages while the scene is live: the first seconds are the steady state
        warm_spares(sup, SPARE_WAIT_S)
        sup.start()
        session = observer_session(cfg.transport.zenoh_profile, endpoint)
        collector = RunCollector(session, cfg.robot)
        collector.start()
        # The control plane owns the run's config; until it is alive (and whenever it is not), the supervisor
        # answers the config as a latest value: the one it loaded, then the last version the control plane announced.
        config_owner = ConfigFallback(session, cfg)
        stall_watch = StatusWatch(session, cfg.robot, sup, watchdog=cfg.watchdog)
        if on_started:
            on_started(sup, collector)
        if on_run:
            on_run(RunHandle(sup, collector, stall_watch, control_url, cfg))
        memory = MemoryPeaks(sup)
        memory.start()
        cpu = CpuMeter(sup)
        slow_steps = _supervise(opts, cfg, sup, collector, config_owner, stall_watch, cpu, stop, until)
    finally:
        if memory is not None:
            memory.stop()
        alive_at_end = sup.alive()
        codes = sup.stop()
        for part in (collector and collector.stop, config_owner and config_owner.close,
                     stall_watch and stall_watch.close, session and session.close):
            if part:
                part()
        for s, h in previous.items():
            signal.signal(s, h)
    if sup.fatal:
        from mmbev.config.schema import ConfigError
        if record_summary is not None:
            Path(record_summary).unlink(missing_ok=True)
        raise ConfigError(f"a service refused its configuration: {sup.fatal}")
    summary = summarize(collector.frames, collector.mandatory_latency_s)
    end_wall = (collector.source_end or {}).get("end_wall_ns")
    # frames out while the scene was still playing: what a consumer gets live, not after the drive is over
    summary["frames_live"] = (sum(1 for f in collector.frames if f["arrival_wall_ns"] <= end_wall)
                              if isinstance(end_wall, int) else None)
    summary.update(cpu_summary(cpu, collector.frames, end_wall))
    # a scene rendered as it played: how far its clock slipped behind real time (0 when it kept up or was cached)
    summary["source_streamed"] = src.streaming
    summary["source_clock_slip_s"] = (collector.source_end or {}).get("clock_slip_s")
    summary["source_errors"] = (collector.source_end or {}).get("source_errors", {})  # a recording's skipped messages
    # Live runs are scored the way a planner sees them; the sync baseline (every bundle, no time pressure) by each
    # keyframe's own frame, which is how offline accuracy is checked. Both documents are written.
    live_scored = cfg.pipeline.mode != "sync"
    coverage, live_coverage = _write_outputs(opts, cfg, collector, live_scored)
    summary.update(lane_summary(collector.lane_records, opts.duration_s))
    summary.update(scoring="live" if live_scored else "frames", live_coverage=live_coverage,
                   lane_enabled=bool(cfg.lane.enabled and cfg.detector.kind == "learned"))
    summary.update(mode=cfg.pipeline.mode, source=opts.source, seed=opts.seed, keyframes=len(collector.keyframes),
                   keyframes_processed=coverage["own"], keyframe_coverage=coverage,
                   restarts={c.name: c.restarts for c in sup.children.values()}, exit_codes=codes,
                   standby_takeovers={c.name: c.takeovers for c in sup.children.values() if c.standby},
                   stalls=stall_watch.stalls if stall_watch else [],
                   transport_silences=stall_watch.watch.transport_silences if stall_watch else [],
                   stalls_held=stall_watch.held if stall_watch else [],
                   slow_loop_steps_s=slow_steps,
                   heartbeat_max_gap_s=stall_watch.watch.heartbeat_gaps() if stall_watch else {},
                   alive_at_end=alive_at_end, dataset=str(src.dataroot), control_url=control_url,
                   peak_rss_mb={n: round(v / 2**20, 1) for n, v in memory.rss.items()},
                   peak_pss_mb={n: round(v / 2**20, 1) for n, v in memory.pss.items()},
                   peak_pss_total_mb=round(memory.total / 2**20, 1))
    if live_scored and src.dataroot:
        summary["live_misses"] = live_misses_of(collector, str(src.dataroot), cfg)
    if record_summary is not None:
        summary["recording"] = _recording_summary(record_summary, opts.record_path, codes.get("recorder"))
    summary["use_camera"] = collector.used_camera()
    return summary


def _supervise(opts: UpOptions, cfg, sup, collector, config_owner, stall_watch, cpu, stop, until) -> dict:
    """run_up's loop, from the source's start to the end of the drain (or a stop, or a fatal refusal): the supervisor,
    the config fallback and the stall watch polled, the status line logged. Returns the loop's slow steps
    ({step: the longest it took, s}, over a second: the watch was blind meanwhile)."""
    ingest = sup.children["ingest"]
    source_done = False
    started = next_status = time.monotonic()
    slow_steps: dict = {}
    while not stop.is_set() and not (until is not None and until.is_set()):
        t_step = time.monotonic()
        cpu.poll(force=not source_done and collector.source_end is not None)
        sup.poll()
        t_step = _timed(slow_steps, "supervisor.poll", t_step)
        if sup.fatal:  # a service refused its configuration: the run cannot be what was asked for
            break
        config_owner.poll()
        t_step = _timed(slow_steps, "config_owner.poll", t_step)
        stall_watch.poll()
        t_step = _timed(slow_steps, "stall_watch.poll", t_step)
        if opts.status_every_s > 0 and time.monotonic() >= next_status + opts.status_every_s:
            next_status = time.monotonic()
            log.info("%s", live_status_line(collector, stall_watch.latest, next_status - started))
        # (a clean exit, not one the supervisor made restarting it: it leaves no process behind)
        # (the end of the running ingest's source: one stopped to be restarted also says "done" as it goes)
        ended = (collector.source_end is not None and not ingest.restarting
                 and collector.source_end.get("pid") in (None, sup.pid("ingest")))
        if not source_done and (ended or (ingest.exit_codes and ingest.exit_codes[-1] == 0 and ingest.proc is None)):
            source_done, done_at = True, time.monotonic()
        if source_done:
            # Drain. The sync baseline owes one frame per sweep and may work through a long backlog: wait for all of
            # them (or for output to stall). Async owes nothing: stop once output has ceased.
            owed = (collector.source_end or {}).get("lidar_sweeps") if cfg.pipeline.mode == "sync" else None
            idle = time.monotonic() - max(collector.last_detection_wall, done_at)
            if owed is not None and len(collector.frames) >= owed:
                break
            if idle > (15.0 if owed is not None else 3.0) or time.monotonic() - done_at > opts.drain_timeout_s:
                break
        stop.wait(0.2)
    return slow_steps


def _write_outputs(opts: UpOptions, cfg, collector, live_scored: bool) -> tuple[dict, dict]:
    """The results documents (opts.results_path: the live one, or the frames one for the sync baseline, the other
    beside it as .frames.json / .live.json; opts.tracking_results_path the same two in tracking format) and the frame
    records (opts.frames_path, and .lane.jsonl). Returns (keyframe coverage, live coverage)."""
    frames_doc, frames_tracks, coverage = collector.results_document(cfg.eval.carry_max_age_s)
    live_doc, live_tracks, live_coverage = collector.live_results_document(cfg.eval.live_max_age_s)
    other_suffix = ".frames.json" if live_scored else ".live.json"
    for path, (live, frames) in ((opts.results_path, (live_doc, frames_doc)),
                                 (opts.tracking_results_path, (live_tracks, frames_tracks))):
        if path:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            Path(path).write_text(json.dumps(live if live_scored else frames))
            Path(path).with_suffix(other_suffix).write_text(json.dumps(frames if live_scored else live))
    if opts.frames_path:
        Path(opts.frames_path).parent.mkdir(parents=True, exist_ok=True)
        with open(opts.frames_path, "w") as f:
            for fr in collector.frames:
                f.write(json.dumps(fr) + "\n")
        with open(Path(opts.frames_path).with_suffix(".lane.jsonl"), "w") as f:
            for rec in collector.lane_records:
                f.write(json.dumps(rec) + "\n")
    return coverage, live_coverage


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


def _timed(slow: dict, step: str, since: float) -> float:
    """Note a step of run_up's loop that took over a second (logged: the stall watch was blind meanwhile)."""
    now = time.monotonic()
    if now - since > 1.0:
        log.warning("run loop: %s took %.1f s", step, now - since)
        slow[step] = round(max(slow.get(step, 0.0), now - since), 2)
    return now
