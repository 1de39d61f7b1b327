"""The compose deployment's stall watch, apart from Docker: the heartbeat file a service writes and its health
check (mesh.health: silent, stuck, idle, with the watchdog section's times), and the watchdog's decision per
container state (mesh.compose_watch: restart the unhealthy, start the crashed, leave a config error stopped)."""
import json

import pytest

from mmbev.config.schema import load_config
from mmbev.mesh import compose_watch as cw
from mmbev.mesh.health import HealthWriter, judge, read

WD = load_config(environ={}).watchdog


def _beat(writer, counters, received):
    # fusion_head's primary input is feature/lidar; the camera features beside it do not count for "idle"
    writer.write({"counters": counters, "loop_age_s": 0.1,
                  "inputs": {"feature/lidar": {"received": received}, "feature/camera": {"received": 7 * received}}})


def test_the_checks_defaults_are_the_schemas_and_the_file_carries_the_services_own():
    from mmbev.mesh.health import DEFAULT_LIMITS
    assert DEFAULT_LIMITS == {k: getattr(WD, k) for k in DEFAULT_LIMITS}
    strict = WD.model_copy(update={"stuck_s": 3.0})
    w = HealthWriter("/dev/null", "sync", strict)
    assert w.limits["stuck_s"] == 3.0
    doc = {"wall": 100.0, "started_wall": 0.0, "loop_age_s": 4.0, **w.limits}
    assert judge(doc, 100.0).startswith("stuck")  # judged by the file's own times
    assert judge({**doc, "stuck_s": 10.0}, 100.0) is None


def test_the_heartbeat_file_tells_silent_stuck_and_idle_apart(tmp_path, monkeypatch):
    path = str(tmp_path / "health.json")
    clock = [1000.0]
    monkeypatch.setattr("mmbev.mesh.health.time.time", lambda: clock[0])
    w = HealthWriter(path, "fusion_head")
    _beat(w, {"frames": 1}, 5)
    assert judge(None, clock[0], WD) == "no heartbeat file yet"
    assert judge(read(path), clock[0], WD) is None  # within the grace: not judged
    clock[0] += WD.grace_s + 1
    _beat(w, {"frames": 2}, 9)  # work and inputs moving: healthy
    assert judge(read(path), clock[0], WD) is None
    assert judge(read(path), clock[0] + WD.silent_s + 0.5, WD).startswith("silent")  # SIGSTOP: the file ages
    clock[0] += WD.stuck_s + 1
    _beat(w, {"frames": 2, "live_recall": {"all": [3, 2]}}, 20)  # inputs arrive, no counter moved
    assert judge(read(path), clock[0], WD).startswith("idle")
    _beat(w, {"frames": 2}, 20)
    doc = json.loads(open(path).read())
    doc["loop_age_s"] = WD.stuck_s + 5
    assert judge(doc, clock[0], WD).startswith("stuck")
    clock[0] += 1
    _beat(w, {"frames": 3}, 21)
    assert judge(read(path), clock[0], WD) is None  # work again
    # the coordinator waiting for its first detections: ego states arrive, its primary input (detections) does not
    c = HealthWriter(str(tmp_path / "coordinator.json"), "coordinator")
    c.write({"counters": {}, "loop_age_s": 0.1, "inputs": {"sensor/ego": {"received": 500}}})
    clock[0] += WD.grace_s + WD.stuck_s + 5
    c.write({"counters": {}, "loop_age_s": 0.1, "inputs": {"sensor/ego": {"received": 1500}}})
    assert judge(read(str(tmp_path / "coordinator.json")), clock[0], WD) is None


@pytest.mark.parametrize("status, code, health, action", [
    ("running", 0, "healthy", "leave"), ("running", 0, "starting", "leave"), ("running", 0, None, "leave"),
    ("running", 0, "unhealthy", "restart"),
    ("exited", 2, None, "config_error"),
    ("exited", 137, "unhealthy", "start"), ("exited", 1, None, "start"), ("dead", 139, None, "start"),
    ("exited", 0, None, "leave"), ("exited", 143, None, "leave"), ("restarting", 1, None, "leave"),
])
def test_the_watchdog_decides_by_state_exit_code_and_health(status, code, health, action):
    assert cw.decide(cw.ContainerState("sync", status, code, health)) == action


def test_a_watch_turn_restarts_starts_and_reports_a_config_error_once():
    class FakeAPI:
        def __init__(self):
            self.states = {"a": cw.ContainerState("sync", "running", 0, "unhealthy"),
                           "b": cw.ContainerState("control", "exited", 2, None),
                           "c": cw.ContainerState("ingest", "exited", 137, None),
                           "d": cw.ContainerState("watchdog", "exited", 1, None),
                           "e": cw.ContainerState("coordinator", "running", 0, "healthy")}
            self.posts = []

        def project_containers(self, project):
            return [{"Id": k} for k in self.states]

        def state(self, cid):
            return self.states[cid]

        def post(self, cid, action):
            self.posts.append((cid, action))
            return 204

        def tail(self, cid, lines=5):
            return "mmbev: config error: pipeline.slop_s: Input should be greater than 0"
    api = FakeAPI()
    watch = cw.ComposeWatch(api, "mmbev")
    assert watch.turn() == [("sync", "restart", "unhealthy"), ("ingest", "start", "exited with 137")]
    assert api.posts == [("a", "restart"), ("c", "start")]  # never itself, never the config error
    assert watch.config_errors == {"b": "control"} and watch.restarts == {"sync": 1, "ingest": 1}
    api.posts.clear()
    api.states["a"] = cw.ContainerState("sync", "running", 0, "healthy")
    api.states["c"] = cw.ContainerState("ingest", "running", 0, "starting")
    assert watch.turn() == [] and api.posts == []


def test_the_engine_logs_stream_is_demultiplexed():
    api = cw.DockerAPI("/nonexistent.sock")
    frames = b"".join(bytes([stream, 0, 0, 0]) + len(p).to_bytes(4, "big") + p
                      for stream, p in ((1, b"starting\n"), (2, b"config error: x\n")))
    api._call = lambda method, path: (200, frames)
    assert api.tail("id") == "starting\nconfig error: x"
