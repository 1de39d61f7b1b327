"""The metric families: names and units, what each hook records, bounded labels, the port rule, and (where
promtool is installed) that the exposition passes `promtool check metrics`."""
import shutil
import subprocess
from collections import Counter
from types import SimpleNamespace

import pytest
from prometheus_client.parser import text_string_to_metric_families

from mmbev.mesh import counters
from mmbev.config.schema import load_config
from mmbev.mesh.metrics import MAX_STAGES, ServiceMetrics, metrics_port
from mmbev.transport.topics import SERVICES

INFO = {"version": "0.1.0", "git_commit": "abc123", "python": "3.11.7"}


def _samples(m: ServiceMetrics) -> dict:
    out = {}
    for fam in text_string_to_metric_families(m.exposition().decode()):
        for s in fam.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def _value(samples, name, **labels):
    return samples.get((name, tuple(sorted(labels.items()))))


def _frame(**kw):
    meta = {"frame": 7, "exposure_wall_ns": 1, "keyframe": True, "sweeps": 5, "resolution": 0.25,
            "e2e_latency_s": 0.12, "stage_s": {"sync": 0.002, "lidar_encoder": 0.03, "fusion": 0.004}}
    meta.update(kw)
    return meta


def test_frame_record_feeds_stage_and_e2e_histograms():
    m = ServiceMetrics("fusion_head", info=INFO)
    m.observe_frame(_frame())
    m.observe_frame(_frame(keyframe=False, e2e_latency_s=0.4, sweeps=10))
    s = _samples(m)
    assert _value(s, "mmbev_stage_latency_seconds_count", service="fusion_head", stage="lidar_encoder") == 2
    assert _value(s, "mmbev_stage_latency_seconds_sum", service="fusion_head", stage="sync") == pytest.approx(0.004)
    assert _value(s, "mmbev_e2e_latency_seconds_count", service="fusion_head") == 2
    assert _value(s, "mmbev_e2e_latency_seconds_bucket", service="fusion_head", le="0.15") == 1
    assert _value(s, "mmbev_keyframes_total", service="fusion_head") == 1
    assert _value(s, "mmbev_sweeps", service="fusion_head") == 10
    assert _value(s, "mmbev_image_resolution_ratio", service="fusion_head") == 0.25
    assert _value(s, "mmbev_build_info", service="fusion_head", **INFO) == 1


def test_garbage_in_a_record_is_ignored_not_fatal():
    m = ServiceMetrics("fusion_head", info=INFO)
    m.observe_frame({"stage_s": {"sync": float("nan"), "fusion": -1, "x": "slow"}, "e2e_latency_s": None,
                     "sweeps": "many"})
    s = _samples(m)
    assert not any(k[0].startswith("mmbev_stage_latency_seconds") for k in s)
    assert not any(k[0] == "mmbev_sweeps" for k in s)


def test_stage_and_event_labels_stay_bounded():
    m = ServiceMetrics("fusion_head", info=INFO)
    for i in range(3 * MAX_STAGES):
        m.observe_frame({"stage_s": {f"stage{i}": 0.001, "Bad Name/with spaces": 0.001}})
        m.count(f"event{i}")
    s = _samples(m)
    stages = {dict(k[1])["stage"] for k in s if k[0] == "mmbev_stage_latency_seconds_count"}
    events = {dict(k[1])["event"] for k in s if k[0] == "mmbev_service_events_total"}
    assert len(stages) == MAX_STAGES + 1 and "other" in stages and "Bad Name/with spaces" not in stages
    assert len(events) == MAX_STAGES + 1 and "other" in events
    other = _value(s, "mmbev_stage_latency_seconds_count", service="fusion_head", stage="other")
    assert other == 3 * MAX_STAGES + 2 * MAX_STAGES  # every bad name, then every name past the cap


def test_frame_counter_outcomes_map_to_their_families(monkeypatch):
    m = ServiceMetrics("fusion_head", info=INFO)
    monkeypatch.setattr(counters, "_metrics", m)
    c = counters.FrameCounter("fusion_head")
    for what in ["frames", "frames", "lidar_only", "bad_lidar_features"]:
        c.count(what)
    s = _samples(m)
    assert _value(s, "mmbev_frames_processed_total", service="fusion_head") == 2
    assert _value(s, "mmbev_lidar_only_frames_total", service="fusion_head") == 1
    assert _value(s, "mmbev_service_events_total", service="fusion_head", event="bad_lidar_features") == 1
    assert c.counts == {"frames": 2, "lidar_only": 1, "bad_lidar_features": 1}  # the status counters unchanged


def test_subscriber_counters_are_read_at_scrape_time():
    m = ServiceMetrics("sync", info=INFO)
    sub = SimpleNamespace(topic=SimpleNamespace(name="sensor/lidar/LIDAR_TOP"), received=10, skipped=3,
                          decode_errors=Counter({"garbage": 2}), alive=True)
    m.watch_subscribers([sub])
    sub.received, sub.decode_errors["size"] = 12, 1
    s = _samples(m)
    labels = {"service": "sync", "topic": "sensor/lidar/LIDAR_TOP"}
    assert _value(s, "mmbev_frames_in_total", **labels) == 12
    assert _value(s, "mmbev_frames_dropped_stale_total", **labels) == 3
    assert _value(s, "mmbev_decode_errors_total", reason="garbage", **labels) == 2
    assert _value(s, "mmbev_decode_errors_total", reason="size", **labels) == 1
    assert _value(s, "mmbev_input_alive", **labels) == 1


def test_coordinator_outputs_and_recall():
    m = ServiceMetrics("coordinator", info=INFO)
    m.observe_criticality({"objects": 5, "mandatory": 2, "geometry": 2, "safety": 1})
    m.observe_plan({"sweeps": 10, "resolution": 0.5, "lidar_only": True, "keyframe": True})
    m.observe_mandatory_latency(0.05)
    m.observe_recall({"all": 4, "mandatory": 2}, {"all": 3, "mandatory": 2})
    m.observe_recall({"all": 4, "mandatory": 0}, {"all": 1, "mandatory": 0})
    s = _samples(m)
    c = {"service": "coordinator"}
    assert _value(s, "mmbev_frame_critical_objects", bucket="optional", **c) == 3
    assert _value(s, "mmbev_critical_objects_total", bucket="safety_critical", **c) == 1
    assert _value(s, "mmbev_plan_lidar_only", **c) == 1 and _value(s, "mmbev_sweeps", **c) == 10
    assert _value(s, "mmbev_planned_keyframes_total", **c) == 1
    assert _value(s, "mmbev_mandatory_latency_seconds_count", **c) == 1
    assert _value(s, "mmbev_recall_ratio", bucket="all", **c) == pytest.approx(0.5)
    assert _value(s, "mmbev_recall_ratio", bucket="mandatory", **c) == 1.0
    assert _value(s, "mmbev_truth_objects_total", bucket="all", **c) == 8
    assert _value(s, "mmbev_recall_ratio", bucket="geometry_critical", **c) is None  # nothing scored there yet
    with pytest.raises(ValueError):
        m.observe_recall({"all": 1}, {"all": 2})


def test_ports_from_config_and_environment():
    cfg = load_config(environ={})
    ports = {s: metrics_port(s, cfg.metrics.base_port, cfg.metrics.ports.model_dump(), SERVICES) for s in SERVICES}
    assert ports.pop("control") == 0  # served on the control plane's own HTTP port
    assert sorted(ports.values()) == list(range(9460, 9460 + len(ports)))
    cfg = load_config(environ={"MMBEV_METRICS__BASE_PORT": "0", "MMBEV_METRICS__PORTS__SYNC": "19001"})
    assert metrics_port("sync", cfg.metrics.base_port, cfg.metrics.ports.model_dump(), SERVICES) == 19001
    assert metrics_port("ingest", cfg.metrics.base_port, cfg.metrics.ports.model_dump(), SERVICES) == 0
    cfg = load_config(environ={"MMBEV_METRICS__PORTS__INGEST": "0"})
    assert metrics_port("ingest", cfg.metrics.base_port, cfg.metrics.ports.model_dump(), SERVICES) == 0
    from mmbev.config.schema import ConfigError
    with pytest.raises(ConfigError, match="metrics.base_port"):
        load_config(environ={"MMBEV_METRICS__BASE_PORT": "70000"})


def test_served_endpoint_answers(monkeypatch):
    import urllib.request
    m = ServiceMetrics("sync", info=INFO)
    server = m.serve(0)
    try:
        port = server.server_address[1]
        m.count("bundles")
        body = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
        assert 'mmbev_frames_processed_total{service="sync"} 1.0' in body
    finally:
        server.shutdown()
        server.server_close()


@pytest.mark.skipif(shutil.which("promtool") is None, reason="promtool not installed (Debian package prometheus)")
def test_exposition_passes_promtool():
    m = ServiceMetrics("coordinator", info=INFO)
    m.observe_frame(_frame())
    m.observe_criticality({"objects": 1, "mandatory": 1, "geometry": 1, "safety": 0})
    m.observe_plan({"sweeps": 5, "resolution": 0.25})
    m.observe_recall({"all": 1}, {"all": 1})
    m.count("missing_camera")
    m.watch_subscribers([SimpleNamespace(topic=SimpleNamespace(name="detections"), received=1, skipped=0,
                                         decode_errors=Counter({"garbage": 1}), alive=False)])
    r = subprocess.run(["promtool", "check", "metrics"], input=m.exposition(), capture_output=True, timeout=30)
    assert r.returncode == 0, r.stdout.decode() + r.stderr.decode()
