"""The stall watch of a compose deployment (docker-compose.yml's `watchdog` service): what `mmbev up`'s supervisor
does for plain processes, done for the project's containers through the Docker Engine API.

Every period it reads each container of the compose project and decides (decide(), pure):
- running but unhealthy (its healthcheck is the heartbeat check of mesh.health: silent, stuck or idle) -> restart;
- exited with a crash (any code but 0, 2 and 143; 137 is a SIGKILL or the OOM killer) -> start it again;
- exited with 2 (a configuration error: the service said what is wrong and stopped) -> leave it stopped, log its
  last lines once: a config error is fixed by its operator, never by a restart loop;
- exited with 0 or 143 (SIGTERM: `docker compose stop`, `down`) -> leave it: someone stopped it.
The mesh services run with `restart: "no"`, so this is the one restart policy; it is stopped first on `down` (it
depends on every service it watches).

The Docker Engine API is spoken over its unix socket with the standard library (http.client); the socket is
mounted into this one container only.

    python -m mmbev.mesh.compose_watch [--project mmbev] [--period-s 2] [--socket /var/run/docker.sock]
"""
from __future__ import annotations

import argparse
import http.client
import json
import logging
import socket
import sys
import time
import urllib.parse
from dataclasses import dataclass
from typing import Optional

log = logging.getLogger("mmbev.compose_watch")
CONFIG_ERROR_EXIT = 2  # what every mmbev service exits with on a configuration error
STOPPED_EXITS = (0, 143)  # done, or SIGTERM: stopped on purpose


@dataclass(frozen=True)
class ContainerState:
    name: str  # the compose service
    status: str  # created | running | paused | restarting | exited | dead
    exit_code: int
    health: Optional[str]  # starting | healthy | unhealthy | None (no healthcheck)


def decide(state: ContainerState) -> str:
    """"restart", "start", "config_error" or "leave"."""
    if state.status == "running":
        return "restart" if state.health == "unhealthy" else "leave"
    if state.status in ("exited", "dead"):
        if state.exit_code == CONFIG_ERROR_EXIT:
            return "config_error"
        return "leave" if state.exit_code in STOPPED_EXITS else "start"
    return "leave"


class _UnixConnection(http.client.HTTPConnection):
    def __init__(self, path: str, timeout: float):
        super().__init__("localhost", timeout=timeout)
        self._path = path

    def connect(self):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(self.timeout)
        self.sock.connect(self._path)


class DockerAPI:
    """The few Engine API calls the watch needs."""

    def __init__(self, socket_path: str = "/var/run/docker.sock", timeout_s: float = 30.0):
        self.socket_path, self.timeout_s = socket_path, timeout_s

    def _call(self, method: str, path: str) -> tuple:
        conn = _UnixConnection(self.socket_path, self.timeout_s)
        try:
            conn.request(method, path)
            resp = conn.getresponse()
            return resp.status, resp.read()
        finally:
            conn.close()

    def _json(self, path: str):
        status, body = self._call("GET", path)
        if status != 200:
            raise RuntimeError(f"GET {path}: HTTP {status}: {body[:200]!r}")
        return json.loads(body)

    def project_containers(self, project: str) -> list:
        filters = urllib.parse.quote(json.dumps({"label": [f"com.docker.compose.project={project}"]}))
        return self._json(f"/containers/json?all=1&filters={filters}")

    def state(self, container_id: str) -> ContainerState:
        doc = self._json(f"/containers/{container_id}/json")
        st = doc.get("State") or {}
        name = (doc.get("Config", {}).get("Labels") or {}).get("com.docker.compose.service", doc.get("Name", "?"))
        return ContainerState(name, st.get("Status", "?"), int(st.get("ExitCode") or 0),
                              (st.get("Health") or {}).get("Status"))

    def post(self, container_id: str, action: str) -> int:
        status, _ = self._call("POST", f"/containers/{container_id}/{action}{'?t=5' if action == 'restart' else ''}")
        return status

    def tail(self, container_id: str, lines: int = 5) -> str:
        """The container's last log lines (the multiplexed stream's frames, stdout and stderr)."""
        status, body = self._call("GET", f"/containers/{container_id}/logs?stdout=1&stderr=1&tail={lines}")
        out, i = [], 0
        while i + 8 <= len(body):  # [stream, 0, 0, 0, size (4 bytes, big-endian)] + payload
            size = int.from_bytes(body[i + 4:i + 8], "big")
            out.append(body[i + 8:i + 8 + size].decode(errors="replace"))
            i += 8 + size
        return "".join(out).strip() if out else body.decode(errors="replace").strip()


class ComposeWatch:
    """One pass over the project's containers per turn(); counts what it did per service."""

    def __init__(self, api: DockerAPI, project: str, self_name: str = "watchdog"):
        self.api, self.project, self.self_name = api, project, self_name
        self.restarts: dict = {}
        self.config_errors: dict = {}  # container id -> service, told once

    def turn(self) -> list:
        done = []
        for c in self.api.project_containers(self.project):
            st = self.api.state(c["Id"])
            if st.name == self.self_name:
                continue
            action = decide(st)
            if action == "config_error":
                if c["Id"] not in self.config_errors:
                    self.config_errors[c["Id"]] = st.name
                    log.error("%s stopped on a configuration error (exit 2), left stopped: %s", st.name,
                              self.api.tail(c["Id"]))
                continue
            if action in ("restart", "start"):
                why = "unhealthy" if action == "restart" else f"exited with {st.exit_code}"
                code = self.api.post(c["Id"], action)
                self.restarts[st.name] = self.restarts.get(st.name, 0) + 1
                log.warning("%s %s: %s (HTTP %d, restart %d)", st.name, why, action, code, self.restarts[st.name])
                done.append((st.name, action, why))
        return done


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m mmbev.mesh.compose_watch", description=__doc__.split("\n\n")[0])
    p.add_argument("--project", default="mmbev", help="the compose project whose containers are watched")
    p.add_argument("--period-s", type=float, default=2.0)
    p.add_argument("--socket", default="/var/run/docker.sock")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    watch = ComposeWatch(DockerAPI(args.socket), args.project)
    log.info("watching the containers of compose project %r every %g s", args.project, args.period_s)
    while True:
        try:
            watch.turn()
        except (OSError, RuntimeError, ValueError) as err:  # the engine restarting, a container gone mid-read
            log.warning("docker engine: %s", err)
        time.sleep(args.period_s)


if __name__ == "__main__":
    sys.exit(main())
