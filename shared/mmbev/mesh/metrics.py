"""The Prometheus metric families of mm-bev: one `ServiceMetrics` per process, served on its own /metrics port.

Pure: prometheus-client and plain data only (no Zenoh). The services feed it through three small hooks in
servicekit (FrameCounter.count, StatusReporter's subscribers, observe_frame / observe_coordinator); a test can
build one, feed it dicts and read the exposition text.

Naming follows Prometheus practice: base units (`_seconds`, `_ratio`), counters end in `_total`, one `service`
label on every family (the process that exports it). Every other label is bounded by the code, never by data:
`stage` (the stage names of the frame's latency record, capped at MAX_STAGES distinct names, then "other"),
`topic` (the topic table), `reason` (messages.REASONS), `event` (FrameCounter outcome names), `bucket` (the
criticality buckets). Frame ids, stamps and sample tokens never become labels.
"""
from __future__ import annotations

import logging
import os
import re
import subprocess
import sys
from mmbev.coordinator.criticality import BUCKETS
from pathlib import Path
from typing import Iterable, Mapping, Optional, Sequence

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

log = logging.getLogger("mmbev.metrics")

NAMESPACE = "mmbev"
# A stage takes from a fraction of a millisecond (sync) to a second (a dense CPU encoder).
STAGE_BUCKETS_S = (0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5)
# End to end: sensor exposure to detections out; the sync baseline's backlog can reach many seconds.
E2E_BUCKETS_S = (0.01, 0.025, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.5, 0.75, 1.0, 2.0, 5.0, 10.0, 30.0)
# The criticality buckets (as in evaluation.BUCKETS): counts per frame and recall against ground truth.
MAX_STAGES = 16
_STAGE_NAME = re.compile(r"^[a-z][a-z0-9_]{0,31}$")
# FrameCounter outcomes with a family of their own; every other outcome is an `event`.
PROCESSED_EVENTS = ("frames", "bundles")
LIDAR_ONLY_EVENT = "lidar_only"


def build_info() -> dict:
    """Version of the package and the git commit it runs from (MMBEV_GIT_COMMIT wins: images have no .git)."""
    from mmbev import __version__
    commit = os.environ.get("MMBEV_GIT_COMMIT", "").strip()
    if not commit:
        try:
            commit = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=Path(__file__).resolve().parent,
                                    capture_output=True, text=True, timeout=2).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            commit = ""
    return {"version": __version__, "git_commit": commit or "unknown",
            "python": ".".join(str(v) for v in sys.version_info[:3])}


class _SubscriberCollector:
    """Reads the subscribers' own counters at scrape time (received, skipped-as-stale, decode errors, alive).

    Duck-typed on transport.runtime.TopicSubscriber (topic.name, received, skipped, decode_errors, alive), so this
    module needs no Zenoh. The subscriber set is whatever the service last handed to `watch_subscribers`."""

    def __init__(self, service: str):
        self.service = service
        self.subscribers: tuple = ()

    def describe(self):
        return []  # the set of series changes with the subscribers; no fixed description

    def collect(self):
        labels = ["service", "topic"]
        fin = CounterMetricFamily(f"{NAMESPACE}_frames_in", "Messages received per input topic", labels=labels)
        stale = CounterMetricFamily(f"{NAMESPACE}_frames_dropped_stale",
                                    "Messages skipped unread because a newer one arrived (freshest wins)",
                                    labels=labels)
        errors = CounterMetricFamily(f"{NAMESPACE}_decode_errors",
                                     "Messages dropped because they failed to decode, per reason",
                                     labels=labels + ["reason"])
        alive = GaugeMetricFamily(f"{NAMESPACE}_input_alive",
                                  "1 while the input topic delivered within its alive window", labels=labels)
        for s in self.subscribers:
            topic = s.topic.name
            fin.add_metric([self.service, topic], float(s.received))
            stale.add_metric([self.service, topic], float(s.skipped))
            alive.add_metric([self.service, topic], 1.0 if s.alive else 0.0)
            for reason, n in dict(s.decode_errors).items():
                errors.add_metric([self.service, topic, str(reason)], float(n))
        yield from (fin, stale, errors, alive)


class ServiceMetrics:
    """Every metric family one mm-bev process exports, bound to its service name."""

    def __init__(self, service: str, registry: Optional[CollectorRegistry] = None,
                 info: Optional[Mapping[str, str]] = None):
        self.service = service
        self.registry = registry if registry is not None else CollectorRegistry()
        r, ns, svc = self.registry, NAMESPACE, ["service"]
        info = dict(info if info is not None else build_info())
        self._build = Gauge(f"{ns}_build_info", "Build of this process (value 1)",
                            svc + sorted(info), registry=r)
        self._build.labels(service=service, **info).set(1)
        self.stage_latency = Histogram(f"{ns}_stage_latency_seconds", "Latency of one pipeline stage per frame",
                                       svc + ["stage"], buckets=STAGE_BUCKETS_S, registry=r)
        self.e2e_latency = Histogram(f"{ns}_e2e_latency_seconds",
                                     "Sensor exposure to detections out, per processed frame",
                                     svc, buckets=E2E_BUCKETS_S, registry=r)
        self.mandatory_latency = Histogram(f"{ns}_mandatory_latency_seconds",
                                           "Sensor exposure to the mandatory set published, per frame",
                                           svc, buckets=E2E_BUCKETS_S, registry=r)
        self.processed = Counter(f"{ns}_frames_processed_total", "Frames this service finished and published",
                                 svc, registry=r)
        self.keyframes = Counter(f"{ns}_keyframes_total", "Processed frames that were keyframes", svc, registry=r)
        self.lidar_only = Counter(f"{ns}_lidar_only_frames_total",
                                  "Frames decoded from LiDAR alone (camera features late or absent)", svc, registry=r)
        self.events = Counter(f"{ns}_service_events_total",
                              "Other per-frame outcomes a service counts (missing camera, bad image, ...)",
                              svc + ["event"], registry=r)
        self.sweeps = Gauge(f"{ns}_sweeps", "LiDAR sweeps per frame: planned (coordinator) or used (fusion head)",
                            svc, registry=r)
        self.resolution = Gauge(f"{ns}_image_resolution_ratio",
                                "Camera input scale relative to full resolution: planned or used", svc, registry=r)
        self.plan_lidar_only = Gauge(f"{ns}_plan_lidar_only", "1 while the coordinator plans LiDAR-only frames",
                                     svc, registry=r)
        self.plan_keyframe = Counter(f"{ns}_planned_keyframes_total", "Plans that asked for a keyframe (full pass)",
                                     svc, registry=r)
        self.critical_objects = Gauge(f"{ns}_frame_critical_objects", "Objects per criticality bucket in the last frame",
                                      svc + ["bucket"], registry=r)
        self.critical_objects_total = Counter(f"{ns}_critical_objects_total",
                                              "Objects per criticality bucket, summed over frames",
                                              svc + ["bucket"], registry=r)
        self.truth_objects = Counter(f"{ns}_truth_objects_total",
                                     "Ground-truth keyframe objects scored live, per criticality bucket", svc + ["bucket"],
                                     registry=r)
        self.truth_matched = Counter(f"{ns}_truth_matched_total",
                                     "Ground-truth keyframe objects matched by what the mesh had published by the "
                                     "keyframe's exposure instant, per criticality bucket",
                                     svc + ["bucket"], registry=r)
        self.recall = Gauge(f"{ns}_recall_ratio", "Live recall since start per criticality bucket: "
                            "each keyframe against the newest outputs published by its instant",
                            svc + ["bucket"], registry=r)
        # Children that exist from the start export 0 instead of nothing, so rate() and absent-checks work at once.
        for family in (self.processed, self.keyframes, self.lidar_only):
            family.labels(service)
        self._subscribers = _SubscriberCollector(service)
        self.registry.register(self._subscribers)
        self._names: dict = {"stage": set(), "event": set()}
        self._truth_counts = {b: [0, 0] for b in BUCKETS}

    # ------------------------------------------------------------------------------------------------ feeding

    def watch_subscribers(self, subscribers: Iterable) -> None:
        self._subscribers.subscribers = tuple(subscribers)

    def count(self, event: str, n: int = 1) -> None:
        if event in PROCESSED_EVENTS:
            self.processed.labels(self.service).inc(n)
        elif event == LIDAR_ONLY_EVENT:
            self.lidar_only.labels(self.service).inc(n)
        else:
            self.events.labels(self.service, self._bounded("event", event)).inc(n)

    def _bounded(self, kind: str, name: str) -> str:
        """A stage or event name as a label value: code-made names pass; a malformed name, or any beyond the
        first MAX_STAGES of its kind, becomes "other", so a bad peer cannot grow the series without bound."""
        name, seen = str(name), self._names[kind]
        if name in seen:
            return name
        if not _STAGE_NAME.match(name) or len(seen) >= MAX_STAGES:
            return "other"
        seen.add(name)
        return name

    def observe_frame(self, meta: Mapping) -> None:
        """A finished frame's latency record (frame_meta fields): every stage's seconds, end to end, keyframe flag,
        the sweeps and resolution it was computed with."""
        for stage, seconds in (meta.get("stage_s") or {}).items():
            if _finite_nonneg(seconds):
                self.stage_latency.labels(self.service, self._bounded("stage", stage)).observe(float(seconds))
        e2e = meta.get("e2e_latency_s")
        if _finite_nonneg(e2e):
            self.e2e_latency.labels(self.service).observe(float(e2e))
        if meta.get("keyframe"):
            self.keyframes.labels(self.service).inc()
        if _finite_nonneg(meta.get("sweeps")):
            self.sweeps.labels(self.service).set(float(meta["sweeps"]))
        if _finite_nonneg(meta.get("resolution")):
            self.resolution.labels(self.service).set(float(meta["resolution"]))

    def observe_plan(self, plan: Mapping) -> None:
        if _finite_nonneg(plan.get("sweeps")):
            self.sweeps.labels(self.service).set(float(plan["sweeps"]))
        if _finite_nonneg(plan.get("resolution")):
            self.resolution.labels(self.service).set(float(plan["resolution"]))
        self.plan_lidar_only.labels(self.service).set(1.0 if plan.get("lidar_only") else 0.0)
        self.plan_keyframe.labels(self.service).inc(1 if plan.get("keyframe") else 0)  # 0 still makes the series

    def observe_criticality(self, record: Mapping) -> None:
        """The coordinator's per-frame record: objects, mandatory, geometry and safety counts."""
        objects = int(record.get("objects") or 0)
        mandatory = int(record.get("mandatory") or 0)
        counts = {"all": objects, "geometry_critical": int(record.get("geometry") or 0),
                  "safety_critical": int(record.get("safety") or 0), "mandatory": mandatory,
                  "optional": max(objects - mandatory, 0)}
        for bucket, n in counts.items():
            self.critical_objects.labels(self.service, bucket).set(n)
            self.critical_objects_total.labels(self.service, bucket).inc(n)

    def observe_mandatory_latency(self, seconds: float) -> None:
        if _finite_nonneg(seconds):
            self.mandatory_latency.labels(self.service).observe(float(seconds))

    def observe_recall(self, objects: Mapping[str, int], matched: Mapping[str, int]) -> None:
        """One frame scored against ground truth: objects and matched per bucket (unknown buckets are refused)."""
        for bucket in BUCKETS:
            n, m = int(objects.get(bucket, 0)), int(matched.get(bucket, 0))
            if m > n or n < 0:
                raise ValueError(f"bucket {bucket}: {m} matched of {n} objects")
            self.truth_objects.labels(self.service, bucket).inc(n)
            self.truth_matched.labels(self.service, bucket).inc(m)
            total = self._truth_counts[bucket]
            total[0] += n
            total[1] += m
            if total[0]:
                self.recall.labels(self.service, bucket).set(total[1] / total[0])

    # ------------------------------------------------------------------------------------------------ serving

    def exposition(self) -> bytes:
        return generate_latest(self.registry)

    def serve(self, port: int, addr: str = "127.0.0.1"):
        """Serve /metrics on addr:port in a daemon thread; returns the server (port 0: the OS picks one)."""
        from prometheus_client import start_http_server
        server, _thread = start_http_server(port, addr=addr, registry=self.registry)
        return server


def _finite_nonneg(value) -> bool:
    try:
        v = float(value)
    except (TypeError, ValueError):
        return False
    return v == v and v >= 0 and v != float("inf")


def metrics_port(service: str, base_port: int, ports: Mapping[str, Optional[int]],
                 services: Sequence[str]) -> int:
    """The /metrics port of `service`: its explicit port if set, else base_port + its index in `services`;
    0 (disabled) when base_port is 0 and no explicit port is set, or the explicit port is 0."""
    explicit = ports.get(service)
    if explicit is not None:
        return int(explicit)
    if not base_port:
        return 0
    if service not in services:
        raise ValueError(f"unknown service {service!r}")
    return int(base_port) + list(services).index(service)
