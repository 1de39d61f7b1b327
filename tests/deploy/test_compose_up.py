"""`docker compose up` for real: the workstation stack built from nothing on this machine, started, faulted and
taken down (issue 27).

- The Docker engine: started here (dockerd, as root) when none answers; skipped, with the reason, only where no
  engine can run.
- The images: `deploy/build-images.sh --local-base` (a Debian base made with debootstrap, since no image registry
  is reachable here; the CPU torch wheel and the CA bundle of this host's pip). Docker keeps the layers, so a later
  run rebuilds only what changed.
- The stack: docker-compose.yml with the CPU and local-image overrides and the monitoring profile (Prometheus; no
  Grafana can be had here), a short synthetic scene, a write token readable by the image's user.
- Checked: detections and live recall through the control plane, Prometheus scraping every service, a threshold
  PATCHed over HTTP reaching every service, a SIGSTOPped stage restarted by the watchdog, a SIGKILLed one started
  again, a bad config value stopping its service with the message and no restart loop, and `down -v` leaving no
  container, network or volume of the project behind.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
from deploy_mesh import wait_until

REPO = Path(__file__).resolve().parents[2]
COMPOSE = str(Path(sys.executable).parent / "docker-compose")  # Compose v2, pinned in .[test] (compose-go)
PROJECT = "mmbevtest"
FILES = ("docker-compose.yml", "deploy/docker-compose.cpu.yml", "deploy/docker-compose.local.yml")
CONTROL = "http://127.0.0.1:8470"
TOKEN = "compose-test-token-0123456789"
IMAGE_USER = 10001
pytestmark = pytest.mark.skipif(not Path(COMPOSE).exists(), reason="no Compose v2 binary beside this Python (.[test])")


def _docker(*args, timeout=120, check=True):
    r = subprocess.run(["docker", *args], capture_output=True, text=True, timeout=timeout)
    if check:
        assert r.returncode == 0, (args, r.stderr[-2000:])
    return r


def _engine() -> None:
    """A Docker engine that answers, started here as root when none does; else the module is skipped."""
    if shutil.which("docker") is None:
        pytest.skip("no docker client on this machine")
    if subprocess.run(["docker", "info"], capture_output=True, timeout=30).returncode == 0:
        return
    if os.geteuid() != 0 or shutil.which("dockerd") is None:
        pytest.skip("no Docker engine answers, and none can be started here (needs root and dockerd)")
    log = open("/tmp/mmbev-test-dockerd.log", "ab")
    subprocess.Popen(["dockerd"], stdout=log, stderr=log, start_new_session=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if subprocess.run(["docker", "info"], capture_output=True, timeout=30).returncode == 0:
            return
        time.sleep(1)
    pytest.skip("dockerd did not answer within 60 s (see /tmp/mmbev-test-dockerd.log)")


def _compose(env, *args, timeout=600, check=True):
    argv = [COMPOSE, "-p", PROJECT]
    for f in FILES:
        argv += ["-f", str(REPO / f)]
    r = subprocess.run(argv + list(args), cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout)
    if check:
        assert r.returncode == 0, (args, r.stdout[-2000:], r.stderr[-3000:])
    return r


def _http(method, path, body=None, headers=None, timeout=5):
    req = urllib.request.Request(CONTROL + path if path.startswith("/") else path, method=method,
                                 data=None if body is None else json.dumps(body).encode(),
                                 headers={"Content-Type": "application/merge-patch+json", **(headers or {})})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, json.loads(r.read() or b"null"), dict(r.headers)
    except urllib.error.HTTPError as err:
        return err.code, json.loads(err.read() or b"null"), dict(err.headers)
    except (urllib.error.URLError, OSError, ValueError):
        return None, None, {}


def _wait(what, fn, timeout_s, period_s=2.0):
    got = wait_until(fn, timeout_s, period_s)
    assert got, f"{what}: not within {timeout_s:.0f} s"
    return got


def _container(service) -> str:
    out = _docker("ps", "-aq", "--filter", f"label=com.docker.compose.project={PROJECT}",
                  "--filter", f"label=com.docker.compose.service={service}").stdout.split()
    assert len(out) == 1, (service, out)
    return out[0]


def _state(service) -> dict:
    return json.loads(_docker("inspect", "--format", "{{json .State}}", _container(service)).stdout)


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    _engine()
    started = time.monotonic()
    build = subprocess.run(["sh", "deploy/build-images.sh", "--local-base"], cwd=REPO, capture_output=True,
                           text=True, timeout=2400)
    assert build.returncode == 0, build.stdout[-3000:] + build.stderr[-3000:]
    build_s = time.monotonic() - started
    tmp = tmp_path_factory.mktemp("compose")
    token = tmp / "control-token"
    token.write_text(TOKEN + "\n")
    os.chmod(tmp, 0o755)
    os.chmod(token, 0o440)
    if os.geteuid() == 0:  # readable by the image's user, by group, as the README's recipe makes it
        os.chown(token, 0, IMAGE_USER)
    env = {**{k: v for k, v in os.environ.items() if not k.startswith("MMBEV_")},
           "MMBEV_SOURCE": "sim:urban", "MMBEV_SEED": "3", "MMBEV_CONTROL_TOKEN_FILE": str(token),
           "GIT_COMMIT": "compose-test"}
    _compose(env, "down", "-v", "--remove-orphans", check=False)  # a previous run's leftovers
    up_at = time.monotonic()
    _compose(env, "--profile", "monitoring", "up", "-d", timeout=900)
    info = {"env": env, "build_s": build_s, "up_at": up_at}
    try:
        yield info
    finally:
        logs = _compose(env, "--profile", "monitoring", "logs", "--no-color", "--tail", "40", check=False)
        (tmp / "compose-logs.txt").write_text(logs.stdout + logs.stderr)
        _compose(env, "--profile", "monitoring", "down", "-v", "--remove-orphans", timeout=300)
        left = _docker("ps", "-aq", "--filter", f"label=com.docker.compose.project={PROJECT}").stdout.split()
        vols = _docker("volume", "ls", "-q", "--filter", f"label=com.docker.compose.project={PROJECT}").stdout.split()
        nets = _docker("network", "ls", "-q", "--filter", f"label=com.docker.compose.project={PROJECT}").stdout.split()
        assert not left and not vols and not nets, (left, vols, nets)


def test_detections_and_live_recall_through_the_control_plane(stack):
    def detections():
        code, body, _ = _http("GET", "/v1/detections/latest")
        return body if code == 200 and body and body.get("boxes") else None
    det = _wait("detections through the control plane", detections, 900)
    first_s = time.monotonic() - stack["up_at"]
    print(f"\ncompose: images {stack['build_s']:.0f} s, first detection {first_s:.0f} s after `up -d`, "
          f"{len(det['boxes'])} boxes, frame {det['meta'].get('frame')}")
    code, status, _ = _http("GET", "/v1/status")
    assert code == 200
    alive = {n for n, s in status["services"].items() if s["alive"]}
    assert alive >= {"ingest", "sync", "camera_encoder", "lidar_encoder", "fusion_head", "coordinator",
                     "mandatory_lane", "control"}, alive
    recall = _wait("live recall scored", lambda: (_http("GET", "/v1/status")[1] or {}).get("services", {})
                   .get("coordinator", {}).get("counters", {}).get("live_recall", {}).get("all", [0])[0], 120)
    print(f"compose: live recall counted over {recall} objects so far")


def test_prometheus_scrapes_every_service(stack):
    def targets():
        try:
            with urllib.request.urlopen("http://127.0.0.1:9090/api/v1/targets", timeout=5) as r:
                active = json.loads(r.read())["data"]["activeTargets"]
        except (OSError, ValueError):
            return None
        return active if active and all(t["health"] == "up" for t in active) else None
    active = _wait("every Prometheus target up", targets, 180)
    jobs = {t["labels"].get("service") or t["labels"].get("job") for t in active}
    print(f"compose: {len(active)} Prometheus targets up: {sorted(jobs)}")
    assert len(active) >= 8


def test_a_threshold_patched_over_http_reaches_every_service(stack):
    code, cfg, headers = _http("GET", "/v1/config")
    assert code == 200
    etag = headers.get("ETag") or headers.get("etag")
    code, body, _ = _http("PATCH", "/v1/config", {"criticality": {"d_min_m": 12.5}},
                          {"Authorization": f"Bearer {TOKEN}", "If-Match": etag})
    assert code == 200, body
    version = body["version"]

    stages = ("sync", "camera_encoder", "lidar_encoder", "fusion_head", "coordinator", "mandatory_lane")

    def applied():  # every stage that reads the criticality section (ingest stops reading once its scene ended)
        services = (_http("GET", "/v1/status")[1] or {}).get("services", {})
        return all(services.get(s, {}).get("config_version") == version for s in stages)
    _wait(f"config version {version} in every stage", applied, 60)


def _signal_all(service, sig):
    """sig to every process of the service's container (docker kill reaches only its init, which SIGSTOP would
    stop alone): a stage stopped as a whole, as `mmbev up`'s fault suite stops one."""
    pids = _docker("top", _container(service), "-eo", "pid").stdout.split()[1:]
    assert pids, service
    subprocess.run(["kill", f"-{sig}", *pids], check=True, timeout=30)


@pytest.mark.parametrize("signal, service", [("STOP", "sync"), ("KILL", "coordinator")])
def test_a_stopped_or_killed_stage_is_restarted_by_the_watchdog(stack, signal, service):
    before = _state(service)["StartedAt"]
    t0 = time.monotonic()
    if signal == "STOP":
        _signal_all(service, signal)
    else:
        _docker("kill", "-s", "SIGKILL", _container(service))
    _wait(f"{service} restarted after {signal}",
          lambda: (lambda st: st["StartedAt"] != before and st["Status"] == "running")(_state(service)), 120, 1.0)
    print(f"compose: {service} after {signal}: running again in {time.monotonic() - t0:.0f} s")
    _wait(f"{service} healthy again", lambda: (_state(service).get("Health") or {}).get("Status") == "healthy",
          240)


def test_a_bad_config_value_stops_its_service_with_the_message_and_no_restart(stack):
    env = {**stack["env"], "MMBEV_PIPELINE__MODE": "freshest"}  # not one of sync, lockstep, async
    _compose(env, "up", "-d", "--no-deps", "--force-recreate", "sync", timeout=300)
    st = _wait("sync stopped on its config error", lambda: (lambda s: s if s["Status"] == "exited" else None)(
        _state("sync")), 120, 1.0)
    assert st["ExitCode"] == 2
    time.sleep(10)  # the watchdog's turns: it must leave it stopped
    st = _state("sync")
    assert st["Status"] == "exited" and st["ExitCode"] == 2
    logs = _docker("logs", _container("sync"), check=False)
    assert "pipeline.mode" in logs.stdout + logs.stderr
    _compose(stack["env"], "up", "-d", "--no-deps", "--force-recreate", "sync", timeout=300)
    _wait("sync healthy with a good config", lambda: (_state("sync").get("Health") or {}).get("Status") == "healthy",
          240)
