"""This process's counts and metrics: FrameCounter (per outcome, the first of each kind logged once) and the
hooks that feed its Prometheus families (mesh.metrics.ServiceMetrics, once start_metrics has run; before that, in
unit tests and offline tools, every hook is a no-op)."""
from __future__ import annotations

import logging
from typing import Optional

from mmbev.config.schema import Config

log = logging.getLogger("mmbev.service")


# This process's Prometheus metrics (mmbev.mesh.metrics.ServiceMetrics), once start_metrics has run; None otherwise, and
# then every hook below is a no-op (unit tests, offline tools).
_metrics = None


def start_metrics(service: str, cfg: Config):
    """Create this process's metrics and serve /metrics on its configured port (config `metrics`; 0 = off).
    A port that is taken is logged and metrics stay in-process only: observability never stops a service."""
    global _metrics
    from mmbev.mesh.metrics import ServiceMetrics, metrics_port
    from mmbev.transport.topics import SERVICES
    _metrics = ServiceMetrics(service)
    mc = cfg.metrics
    port = metrics_port(service, mc.base_port, mc.ports.model_dump(), SERVICES)
    if port:
        try:
            _metrics.serve(port, mc.bind)
            log.info("%s: /metrics on http://%s:%d/metrics", service, mc.bind, port)
        except OSError as err:
            log.warning("%s: cannot serve /metrics on %s:%d (%s); metrics off", service, mc.bind, port, err)
    return _metrics


def metrics():
    """This process's ServiceMetrics (None before start_metrics): e.g. the control plane mounts
    `prometheus_client.make_asgi_app(registry=counters.metrics().registry)` at /metrics on its own port."""
    return _metrics


def observe_frame(meta: dict) -> None:
    """A finished frame's latency record (stage_s, e2e_latency_s, keyframe, sweeps, resolution) into the metrics."""
    if _metrics is not None:
        _metrics.observe_frame(meta)


def observe_mandatory(meta: dict) -> None:
    """One mandatory-lane output: its stages' seconds and its latency from sensor exposure to publish."""
    if _metrics is not None:
        _metrics.observe_frame({"stage_s": meta.get("stage_s", {})})
        _metrics.observe_mandatory_latency(meta.get("mandatory_latency_s"))


def observe_coordinator(record: dict, plan: dict, mandatory_latency_s: Optional[float] = None) -> None:
    """The coordinator's per-frame outputs: criticality counts, the plan's knobs, the mandatory set's latency."""
    if _metrics is not None:
        _metrics.observe_criticality(record)
        _metrics.observe_plan(plan)
        if mandatory_latency_s is not None:
            _metrics.observe_mandatory_latency(mandatory_latency_s)


def observe_recall(objects: dict, matched: dict) -> None:
    """One frame scored against ground truth (live_recall.score_frame) into the recall metrics."""
    if _metrics is not None:
        _metrics.observe_recall(objects, matched)


class FrameCounter:
    """Counts per outcome, logs the first of each kind once (bad input is counted and logged once, never fatal)."""

    def __init__(self, name: str):
        self.name = name
        self.counts: dict = {}

    def count(self, what: str, detail: Optional[str] = None) -> None:
        n = self.counts.get(what, 0) + 1
        self.counts[what] = n
        if _metrics is not None:
            _metrics.count(what)
        if n == 1 and detail:
            log.warning("%s: %s: %s (further ones are only counted)", self.name, what, detail)
