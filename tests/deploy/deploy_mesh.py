"""Helpers for the deployment tests: a supervised mesh whose lifetime the test holds (unlike run_up, which stops
when the source ends), free ports, HTTP JSON, and a real Prometheus server on loopback."""
from __future__ import annotations

import json
import shutil
import socket
import subprocess
import time
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Optional

import yaml

from mmbev.mesh.processes import PROCESSES, python_argv_module
from mmbev.mesh.supervisor import Child, Supervisor, python_argv

REPO = Path(__file__).resolve().parents[2]
SCENE, SEED, DURATION_S = "sim:urban", 11, 4.0  # tests/conftest.py TEST_SCENE: one render serves every test
MESH_SERVICES = [p.name for p in PROCESSES if p.name != "control"]  # the pipeline; control is tested apart


def free_ports(n: int) -> list:
    socks = []
    try:
        for _ in range(n):
            s = socket.socket()
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def get_json(url: str, timeout: float = 5.0):
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return json.loads(r.read())


def get_text(url: str, timeout: float = 5.0) -> str:
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return r.read().decode()


def wait_until(predicate, timeout_s: float, period_s: float = 0.5):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(period_s)
    return predicate()


def ingest_args(rate: float) -> list:
    """The test scene, looped until the test stops the mesh (a slow machine still sees frames flow)."""
    return ["--loop", "0", "--source", SCENE, "--seed", str(SEED), "--duration", str(DURATION_S), "--rate", str(rate),
            "--linger-s", "86400"]


def local_mesh(endpoint: str, env: dict, log_dir: str, rate: float) -> Supervisor:
    """Router + the six services on this host (workstation layout), as `mmbev up` starts them."""
    children = [Child("router", python_argv_module("mmbev.transport.router", "--listen", endpoint))]
    for name in MESH_SERVICES:
        argv = python_argv("service", name) + (ingest_args(rate) if name == "ingest" else [])
        children.append(Child(name, argv, restart=False))
    return Supervisor(children, env=dict(env, MMBEV_ZENOH_CONNECT=endpoint), log_dir=log_dir)


def prometheus_binary() -> Optional[str]:
    return shutil.which("prometheus")


class PrometheusServer:
    """A real Prometheus on 127.0.0.1 scraping the shipped deploy/prometheus/prometheus.yml, its targets
    rewritten to `targets` ({job: "127.0.0.1:port"}); jobs not in `targets` are dropped."""

    def __init__(self, workdir: Path, targets: dict, scrape_interval: str = "1s"):
        self.workdir = Path(workdir)
        self.port = free_ports(1)[0]
        shipped = yaml.safe_load((REPO / "deploy/prometheus/prometheus.yml").read_text())
        shipped["global"].update(scrape_interval=scrape_interval, scrape_timeout=scrape_interval,
                                 evaluation_interval=scrape_interval)
        jobs = []
        for job in shipped["scrape_configs"]:
            if job["job_name"] in targets:
                for sc in job["static_configs"]:
                    sc["targets"] = [targets[job["job_name"]]]
                jobs.append(job)
        shipped["scrape_configs"] = jobs
        self.config = self.workdir / "prometheus.yml"
        self.config.write_text(yaml.safe_dump(shipped))
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc = None

    def start(self, timeout_s: float = 30.0) -> None:
        log = open(self.workdir / "prometheus.log", "wb")
        self.proc = subprocess.Popen(
            [prometheus_binary(), f"--config.file={self.config}", f"--storage.tsdb.path={self.workdir / 'tsdb'}",
             f"--web.listen-address=127.0.0.1:{self.port}", "--storage.tsdb.retention.time=1h"],
            stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        if not wait_until(self._ready, timeout_s, 0.2):
            self.stop()
            raise RuntimeError(f"prometheus did not become ready: {(self.workdir / 'prometheus.log').read_text()[-2000:]}")

    def _ready(self) -> bool:
        if self.proc.poll() is not None:
            raise RuntimeError(f"prometheus exited: {(self.workdir / 'prometheus.log').read_text()[-2000:]}")
        try:
            return get_text(f"{self.url}/-/ready", 1.0).strip() != ""
        except OSError:
            return False

    def query(self, expr: str) -> dict:
        """The API's whole answer for an instant query (status, data or error)."""
        url = f"{self.url}/api/v1/query?" + urllib.parse.urlencode({"query": expr})
        try:
            return get_json(url)
        except urllib.error.HTTPError as err:  # 400/422: a bad query; the body says why
            return json.loads(err.read())

    def series(self, match: str) -> list:
        return get_json(f"{self.url}/api/v1/series?" + urllib.parse.urlencode({"match[]": match}))["data"]

    def targets(self) -> list:
        return get_json(f"{self.url}/api/v1/targets")["data"]["activeTargets"]

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
