"""A real Prometheus (Debian's `prometheus`, on loopback) scrapes the running mesh through the shipped
deploy/prometheus/prometheus.yml; its HTTP API must return every metric family from the right services,
`promtool check metrics` must pass on every endpoint, and every Grafana panel's PromQL must run."""
from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import time

import pytest
import yaml

from deploy_mesh import (MESH_SERVICES, REPO, PrometheusServer, free_ports, get_text, local_mesh, prometheus_binary,
                         wait_until)

pytestmark = pytest.mark.slow
DASHBOARD = REPO / "deploy/grafana/dashboards/mmbev-overview.json"
RATE_WINDOW = "10s"  # stands in for Grafana's $__rate_interval at a 1 s scrape interval
ALLOWED_LABELS = {"__name__", "job", "instance", "project", "service", "stage", "topic", "reason", "event",
                  "bucket", "le", "version", "git_commit", "python"}


# Instant queries answered while the mesh runs (once its targets are gone, their series turn stale).
UP = 'up{project="mmbev"}'
DECODE_ERRORS = 'mmbev_decode_errors_total{service="sync",topic="sensor/camera/CAM_FRONT"}'
E2E_P50 = 'histogram_quantile(0.5, sum by (le) (mmbev_e2e_latency_seconds_bucket))'
RECALL_ALL = 'mmbev_recall_ratio{bucket="all"}'
PLANNED_SWEEPS = 'mmbev_sweeps{service="coordinator"}'
LIVE_QUERIES = (UP, DECODE_ERRORS, E2E_P50, RECALL_ALL, PLANNED_SWEEPS)


def _values(answer) -> list:
    assert answer["status"] == "success", answer
    return [float(r["value"][1]) for r in answer["data"]["result"]]


def _panel_queries():
    dash = json.loads(DASHBOARD.read_text())
    for panel in dash["panels"]:
        for target in panel.get("targets", []):
            yield panel["title"], target["expr"]


@pytest.fixture(scope="module")
def observed(tmp_path_factory, scene_cache):
    """Run the mesh under a real Prometheus; gather everything the tests check while frames are flowing."""
    if prometheus_binary() is None:
        pytest.skip("no prometheus binary on PATH (Debian: apt-get install prometheus; .ci/run installs it)")
    tmp = tmp_path_factory.mktemp("observe")
    cache = scene_cache
    *metric_ports, router_port, dead_port = free_ports(len(MESH_SERVICES) + 2)
    ports = dict(zip(MESH_SERVICES, metric_ports))
    env = dict(os.environ, MMBEV_SIM__CACHE_DIR=cache, MMBEV_METRICS__BASE_PORT="0")
    env.update({f"MMBEV_METRICS__PORTS__{s.upper()}": str(p) for s, p in ports.items()})
    targets = {s: f"127.0.0.1:{p}" for s, p in ports.items()}
    targets["control"] = f"127.0.0.1:{dead_port}"  # nothing listens there: its `up` must read 0
    prom = PrometheusServer(tmp, targets)
    prom.start()
    endpoint = f"tcp/127.0.0.1:{router_port}"
    sup = local_mesh(endpoint, env, str(tmp / "logs"), rate=0.25)
    out = {"prom": prom, "ports": ports}
    sup.start()
    try:
        def processed():
            v = _values(prom.query('sum(mmbev_frames_processed_total{job="fusion_head"})'))
            return v and v[0] >= 5
        out["flowing"] = bool(wait_until(processed, 150))
        if not out["flowing"]:
            logs = {p.name: p.read_text()[-1500:] for p in (tmp / "logs").glob("*.log")}
            pytest.fail(f"the mesh produced no frames under Prometheus; logs: {logs}")
        out["injected"] = _inject_garbage(endpoint)
        out["decode_errors_seen"] = bool(wait_until(
            lambda: _values(prom.query('mmbev_decode_errors_total{service="sync"}')), 20))
        wait_until(lambda: _values(prom.query('sum(mmbev_truth_objects_total{bucket="all"})')), 60)
        time.sleep(3.0)  # a few more scrapes while frames flow
        out["targets"] = prom.targets()
        out["expositions"] = {s: get_text(f"http://127.0.0.1:{p}/metrics") for s, p in ports.items()}
        out["series"] = {name: prom.series(f'{name}{{project="mmbev"}}') for name in (
            "mmbev_build_info", "mmbev_stage_latency_seconds_count", "mmbev_e2e_latency_seconds_bucket",
            "mmbev_mandatory_latency_seconds_count", "mmbev_frames_in_total", "mmbev_frames_processed_total",
            "mmbev_frames_dropped_stale_total", "mmbev_decode_errors_total", "mmbev_keyframes_total",
            "mmbev_lidar_only_frames_total", "mmbev_sweeps", "mmbev_image_resolution_ratio",
            "mmbev_frame_critical_objects", "mmbev_recall_ratio", "mmbev_input_alive")}
        out["panels"] = [(title, expr, prom.query(expr.replace("$__rate_interval", RATE_WINDOW)))
                         for title, expr in _panel_queries()]
        out["all_series"] = prom.series('{project="mmbev"}')
        out["queries"] = {q: prom.query(q) for q in LIVE_QUERIES}
    finally:
        sup.stop()
    yield out
    prom.stop()


def _inject_garbage(endpoint: str) -> int:
    """Undecodable messages on a camera topic, which sync reads FIFO (each one is decoded, so each is counted)."""
    from mmbev.transport import topics
    from mmbev.transport.runtime import open_session
    with open_session(connect=[endpoint]) as s:
        time.sleep(1.5)  # let gossip link this peer to sync (the router does not relay)
        for _ in range(5):
            s.put(topics.key("sensor/camera/CAM_FRONT"), b"\x00garbage", attachment=b"\xc1\xc1not msgpack")
            time.sleep(0.05)
    return 5


def _by(series, label):
    return {s.get(label) for s in series}


def test_every_service_is_scraped_and_a_dead_one_reads_down(observed):
    health = {t["labels"]["job"]: t["health"] for t in observed["targets"]}
    assert {s: health.get(s) for s in MESH_SERVICES} == {s: "up" for s in MESH_SERVICES}
    assert health["control"] == "down"
    up = {r["metric"]["job"]: float(r["value"][1]) for r in observed["queries"][UP]["data"]["result"]}
    assert up["control"] == 0 and all(up[s] == 1 for s in MESH_SERVICES)


def test_series_come_from_the_right_services(observed):
    series = observed["series"]
    assert _by(series["mmbev_build_info"], "service") == set(MESH_SERVICES)
    assert all(s["git_commit"] and s["version"] for s in series["mmbev_build_info"])
    assert {"sync", "lidar_encoder", "fusion", "camera_wait"} <= _by(series["mmbev_stage_latency_seconds_count"], "stage")
    assert _by(series["mmbev_e2e_latency_seconds_bucket"], "service") == {"fusion_head"}
    # the default config runs the mandatory lane: it publishes (and measures) the mandatory set
    assert _by(series["mmbev_mandatory_latency_seconds_count"], "service") == {"mandatory_lane"}
    assert {"lane_lidar", "lane_decode"} <= _by(series["mmbev_stage_latency_seconds_count"], "stage")
    frames_in = {(s["service"], s["topic"]) for s in series["mmbev_frames_in_total"]}
    assert {("sync", "sensor/lidar/LIDAR_TOP"), ("lidar_encoder", "bundle"), ("camera_encoder", "bundle"),
            ("fusion_head", "feature/lidar"), ("coordinator", "detections"), ("coordinator", "truth"),
            ("mandatory_lane", "sensor/lidar/LIDAR_TOP")} <= frames_in
    assert {"sync", "camera_encoder", "lidar_encoder", "fusion_head", "coordinator"} <= \
        _by(series["mmbev_frames_processed_total"], "service")
    assert _by(series["mmbev_sweeps"], "service") == {"coordinator", "fusion_head"}
    assert _by(series["mmbev_frame_critical_objects"], "bucket") == {"all", "geometry_critical", "safety_critical",
                                                                     "mandatory", "optional"}
    assert "all" in _by(series["mmbev_recall_ratio"], "bucket"), "the coordinator scored no frame against truth"
    assert series["mmbev_frames_dropped_stale_total"] and series["mmbev_input_alive"]


def test_injected_garbage_is_counted_with_topic_and_reason(observed):
    assert observed["decode_errors_seen"]
    errors = [s for s in observed["series"]["mmbev_decode_errors_total"] if s["service"] == "sync"]
    assert {(s["topic"], s["reason"]) for s in errors} == {("sensor/camera/CAM_FRONT", "garbage")}
    v = _values(observed["queries"][DECODE_ERRORS])
    assert 1 <= v[0] <= observed["injected"]


def test_values_are_sane(observed):
    q = observed["queries"]
    assert 0 < _values(q[E2E_P50])[0] < 30
    assert 0 <= _values(q[RECALL_ALL])[0] <= 1
    assert _values(q[PLANNED_SWEEPS])[0] >= 1


def test_labels_are_bounded(observed):
    names = set()
    for s in observed["all_series"]:
        names |= set(s)
        for label, value in s.items():
            assert not re.fullmatch(r"\d{6,}", value), f"{label}={value} looks like an id or stamp"
    assert names <= ALLOWED_LABELS, names - ALLOWED_LABELS
    assert len(observed["all_series"]) < 2000


@pytest.mark.skipif(shutil.which("promtool") is None, reason="promtool not installed (Debian package prometheus)")
def test_promtool_check_metrics_passes_on_every_endpoint(observed):
    assert set(observed["expositions"]) == set(MESH_SERVICES)
    for service, text in observed["expositions"].items():
        r = subprocess.run(["promtool", "check", "metrics"], input=text.encode(), capture_output=True, timeout=30)
        assert r.returncode == 0, f"{service}: {r.stdout.decode()}{r.stderr.decode()}"


@pytest.mark.skipif(shutil.which("promtool") is None, reason="promtool not installed (Debian package prometheus)")
def test_promtool_check_config_on_the_shipped_scrape_config():
    r = subprocess.run(["promtool", "check", "config", str(REPO / "deploy/prometheus/prometheus.yml")],
                       capture_output=True, timeout=30)
    assert r.returncode == 0, r.stdout.decode() + r.stderr.decode()


def test_every_dashboard_panel_query_runs_and_shows_data(observed):
    assert observed["panels"], "the dashboard has no queries"
    empty = []
    for title, expr, answer in observed["panels"]:
        assert answer["status"] == "success", f"{title}: {expr}: {answer.get('error')}"
        result = answer["data"]["result"]
        if not result:
            empty.append(f"{title}: {expr}")
    assert not empty, "panels without data although the mesh ran:\n" + "\n".join(empty)
    quantiles = [a for t, e, a in observed["panels"] if "histogram_quantile" in e]
    finite = [float(r["value"][1]) for a in quantiles for r in a["data"]["result"]
              if math.isfinite(float(r["value"][1]))]
    assert finite and all(v >= 0 for v in finite)


# ------------------------------------------------------------------ the dashboard and provisioning as files

def test_dashboard_and_provisioning_fit_together():
    dash = json.loads(DASHBOARD.read_text())
    ds = yaml.safe_load((REPO / "deploy/grafana/provisioning/datasources/prometheus.yml").read_text())
    provider = yaml.safe_load((REPO / "deploy/grafana/provisioning/dashboards/mmbev.yml").read_text())
    uids = {d["uid"] for d in ds["datasources"]}
    assert provider["providers"][0]["options"]["path"] == "/var/lib/grafana/dashboards"
    ids = [p["id"] for p in dash["panels"]]
    assert len(ids) == len(set(ids))
    titles = " ".join(p["title"] for p in dash["panels"])
    for topic in ("Stage latency", "End-to-end", "Mandatory-set", "Frames processed", "stale", "sweeps",
                  "resolution", "LiDAR-only", "criticality", "Services up"):
        assert topic in titles, f"no panel for {topic}"
    for p in dash["panels"]:
        if p["type"] == "row":
            continue
        assert p["datasource"]["uid"] in uids, p["title"]
        assert p["targets"] and all(t["datasource"]["uid"] in uids and t["expr"] for t in p["targets"])
        g = p["gridPos"]
        assert 0 <= g["x"] and g["x"] + g["w"] <= 24 and g["h"] > 0
