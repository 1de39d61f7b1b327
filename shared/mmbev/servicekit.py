"""What every service process shares: its command line, config, logging, the wall clock of exposures, and the
per-frame metadata that rides along with a frame from sync to the fusion head. No algorithm lives here.
"""
from __future__ import annotations

import argparse
import logging
import os
import time
from typing import Optional

from .config import Config, load_config

log = logging.getLogger("mmbev.service")


def add_service_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=None, help="config YAML (default configs/default.yaml)")
    p.add_argument("--profile", default=os.environ.get("MMBEV_PROFILE"), help="configs/profiles/NAME.yaml on top")
    p.add_argument("--mode", choices=("sync", "async"), default=None, help="override pipeline.mode")
    p.add_argument("--robot", default=None, help="override the robot id")


def service_config(args) -> Config:
    overrides: dict = {}
    if getattr(args, "mode", None):
        overrides.setdefault("pipeline", {})["mode"] = args.mode
    if getattr(args, "robot", None):
        overrides["robot"] = args.robot
    return load_config(args.config, profile=args.profile, overrides=overrides)


def setup_logging(service: str) -> None:
    logging.basicConfig(level=os.environ.get("MMBEV_LOG_LEVEL", "INFO"),
                        format=f"%(asctime)s {service} %(levelname)s %(name)s: %(message)s")


def now_ns() -> int:
    return time.time_ns()


def frame_meta(src: dict, **extra) -> dict:
    """Copy the per-frame fields a downstream stage must keep (frame id, stamps, keyframe, sample token, ego pose,
    stage timings so far) and add `extra`; stage timings merge instead of replacing."""
    keep = ("frame", "exposure_wall_ns", "keyframe", "sample_index", "sample_token", "t", "q", "sweeps",
            "resolution", "cameras", "missing_cameras", "stage_s", "bundle_wall_ns")
    out = {k: src[k] for k in keep if k in src}
    stage = dict(out.get("stage_s", {}))
    stage.update(extra.pop("stage_s", {}))
    out["stage_s"] = stage
    out.update(extra)
    return out


class FrameCounter:
    """Counts per outcome, logs the first of each kind once (bad input is counted and logged once, never fatal)."""

    def __init__(self, name: str):
        self.name = name
        self.counts: dict = {}

    def count(self, what: str, detail: Optional[str] = None) -> None:
        n = self.counts.get(what, 0) + 1
        self.counts[what] = n
        if n == 1 and detail:
            log.warning("%s: %s: %s (further ones are only counted)", self.name, what, detail)


class StatusReporter:
    """Publishes a service's counters on status/<service> about once a second (queryable: `mmbev status`)."""

    def __init__(self, node, service: str, period_s: float = 1.0):
        from .transport import topics
        self._pub = node.publisher(topics.status_topic(service))
        self._service = service
        self._period = period_s
        self._next = 0.0

    def maybe_publish(self, counters: dict, subscribers=(), force: bool = False) -> None:
        now = time.monotonic()
        if now < self._next and not force:
            return
        self._next = now + self._period
        from .transport import messages
        meta = {"service": self._service, "pid": os.getpid(), "counters": dict(counters)}
        meta["inputs"] = {s.topic.name: {"received": s.received, "skipped": s.skipped,
                                         "decode_errors": dict(s.decode_errors), "alive": s.alive}
                          for s in subscribers}
        self._pub.put(messages.Message("status", time.time_ns(), self._service, meta=meta))


def load_detector(cfg: Config, service: str):
    """The learned detector this service runs (mmbev.detector.Detector), or None for the classical path: when the
    config asks for it (detector.kind = classical) or when the weights cannot be loaded, which is logged with the
    reason — the mesh keeps running on the classical proposer rather than not at all."""
    dc = cfg.detector
    if dc.kind == "classical":
        log.info("%s: classical detector (voxel proposer + camera IPM), as configured", service)
        return None
    from .detector import Detector
    from .model.weights import WeightsError
    path = os.path.join(dc.weights_dir, f"{dc.model}.pt") if dc.weights_dir else None
    try:
        det = Detector(dc.model, path, threads=dc.threads)
    except (WeightsError, OSError, ValueError, RuntimeError) as err:
        log.error("%s: cannot load the learned %s detector (%s); falling back to the classical one",
                  service, dc.model, err)
        return None
    from .sensors import load_rig
    det.warm_up(load_rig() if service == "camera_encoder" else None)
    log.info("%s: learned %s detector (%s)", service, dc.model, path or "shipped weights")
    return det
