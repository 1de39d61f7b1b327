"""The control plane's HTTP shell (FastAPI TestClient, no network): auth, If-Match, 422 with field and reason,
rollback, history, the mesh endpoints against a fake mesh, env overrides of the control settings, and a
schemathesis fuzz of the whole OpenAPI document asserting no server error."""
from __future__ import annotations

import warnings
import zlib

import pytest
from hypothesis import HealthCheck, settings

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

import schemathesis

from mmbev.config.schema import Config, ConfigError, load_config
from mmbev.config.store import ConfigStore
from services.control.app import TOKEN_ENV, create_app, jsonable, load_token

TOKEN = "unit-test-token-abcdef0123"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


class FakeMesh:
    def __init__(self):
        self.values = {
            "detections": {"stamp_ns": 5, "meta": {"frame": 41, "e2e_latency_s": 0.08, "sweeps": 3, "resolution": 0.25,
                                                   "stage_s": {"sync": 0.002, "fusion": 0.01}},
                           "boxes": [{"class_name": "car", "velocity": [float("nan"), 0.0]}]},
            "criticality": {"frame": 41, "mandatory": 2, "min_ttc_s": float("inf")},
            "plan": {"for_frame": 42, "sweeps": 3, "resolution": 0.25},
        }

    def alive(self):
        return {"coordinator", "control"}

    def status(self, service):
        return {"version": "0.1.0", "pid": 7, "config": {"version": 2, "rejected": {}},
                "counters": {"frames": 9}, "inputs": {"detections": {"last_frame": 41}}}

    def latest(self, name):
        return self.values.get(name)


@pytest.fixture
def store():
    return ConfigStore(Config(), store_id="unit01")


@pytest.fixture
def client(store):
    with TestClient(create_app(store, FakeMesh(), TOKEN)) as c:
        yield c


def patch(client, body, etag="*", **headers):
    h = {**AUTH, **({"If-Match": etag} if etag is not None else {}), **headers}
    return client.patch("/v1/config", json=body, headers=h)


def test_get_config_with_etag_and_304(client):
    r = client.get("/v1/config")
    assert r.status_code == 200 and r.json()["version"] == 1 and r.headers["ETag"] == '"1-unit01"'
    assert r.json()["config"]["criticality"]["tau_motorized_s"] == 2.5
    assert client.get("/v1/config", headers={"If-None-Match": r.headers["ETag"]}).status_code == 304


def test_writes_need_the_token(client, store):
    body = {"criticality": {"d_min_m": 12.0}}
    r = client.patch("/v1/config", json=body, headers={"If-Match": "*"})
    assert r.status_code == 401 and r.headers["WWW-Authenticate"].startswith("Bearer")
    assert client.patch("/v1/config", json=body, headers={"If-Match": "*", "Authorization": "Basic x"}).status_code == 401
    r = client.patch("/v1/config", json=body, headers={"If-Match": "*", "Authorization": "Bearer wrong-token"})
    assert r.status_code == 403 and "not valid" in r.json()["error"]
    r = client.post("/v1/config/rollback/1", headers={"If-Match": "*", "Authorization": "Bearer ünïcode".encode("latin-1")})
    assert r.status_code == 403
    assert store.current.version == 1
    assert client.get("/v1/config/history").status_code == 200  # reads are open


def test_writes_are_refused_without_a_configured_token(store):
    with TestClient(create_app(store, FakeMesh(), None)) as c:
        r = c.patch("/v1/config", json={}, headers={**AUTH, "If-Match": "*"})
        assert r.status_code == 403 and "no token configured" in r.json()["error"]


def test_patch_applies_and_reports(client):
    etag = client.get("/v1/config").headers["ETag"]
    r = patch(client, {"criticality": {"tau_motorized_s": 1.0}, "pipeline": {"mode": "sync"}}, etag=etag,
              **{"X-Actor": "alice"})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["version"] == 2 and body["created"] and r.headers["ETag"] == '"2-unit01"'
    assert {"path": "criticality.tau_motorized_s", "old": 2.5, "new": 1.0} in body["changed"]
    assert body["restart_required"] == ["pipeline.mode"]
    entry = client.get("/v1/config/history").json()["history"][-1]
    assert entry["actor"].startswith("alice (token ") and entry["version"] == 2


def test_merge_patch_media_type(client):
    r = client.patch("/v1/config", content=b'{"criticality": {"d_min_m": 12}}',
                     headers={**AUTH, "If-Match": "*", "Content-Type": "application/merge-patch+json"})
    assert r.status_code == 200 and r.json()["config"]["criticality"]["d_min_m"] == 12.0
    r = client.patch("/v1/config", content=b"d_min_m=3", headers={**AUTH, "If-Match": "*",
                                                                 "Content-Type": "text/plain"})
    assert r.status_code == 415


def test_422_names_the_field_and_the_reason(client, store):
    r = patch(client, {"criticality": {"tau_motorized_s": 99, "d_min_m": 12.0}})
    assert r.status_code == 422
    (err,) = r.json()["errors"]
    assert err["field"] == "criticality.tau_motorized_s" and "less than or equal to 20" in err["reason"]
    assert err["value"] == 99
    assert store.model.criticality.d_min_m == 10.0  # all or nothing
    r = patch(client, {"pipeline": {"sweeps": 0, "image_reduce": 3}, "robot": "x"})
    assert {e["field"] for e in r.json()["errors"]} == {"pipeline.sweeps", "pipeline.image_reduce"}
    r = patch(client, {"robot": "x"})
    assert r.status_code == 422 and "read-only" in r.json()["errors"][0]["reason"]


@pytest.mark.parametrize("raw", [b"{", b"NaN", b'{"criticality": {"d_min_m": Infinity}}', b"\xff\xfe", b""])
def test_unparsable_bodies_are_400(client, raw):
    r = client.patch("/v1/config", content=raw, headers={**AUTH, "If-Match": "*", "Content-Type": "application/json"})
    assert r.status_code == 400 and "not JSON" in r.json()["error"]


def test_deep_and_large_bodies_are_refused(client):
    deep = {}
    node = deep
    for _ in range(50):
        node["a"] = {}
        node = node["a"]
    assert patch(client, deep).status_code == 422
    big = b'{"x": "' + b"a" * 70000 + b'"}'
    r = client.patch("/v1/config", content=big, headers={**AUTH, "If-Match": "*", "Content-Type": "application/json"})
    assert r.status_code == 413


def test_if_match(client):
    assert patch(client, {"criticality": {"d_min_m": 12.0}}, etag=None).status_code == 428
    assert patch(client, {"criticality": {"d_min_m": 12.0}}, etag='"1"').status_code == 200
    r = patch(client, {"criticality": {"d_min_m": 13.0}}, etag='"1"')
    assert r.status_code == 412 and r.json()["current_version"] == 2
    assert patch(client, {"criticality": {"d_min_m": 13.0}}, etag='"2-elsewhere"').status_code == 412
    assert patch(client, {"criticality": {"d_min_m": 13.0}}, etag="garbage").status_code == 400
    assert patch(client, {"criticality": {"d_min_m": 13.0}}, etag='W/"2-unit01"').status_code == 200


def test_if_match_optional_when_configured(store):
    with TestClient(create_app(store, None, TOKEN, require_if_match=False)) as c:
        assert patch(c, {"criticality": {"d_min_m": 12.0}}, etag=None).status_code == 200


def test_rollback_and_versions(client):
    patch(client, {"criticality": {"tau_vulnerable_s": 3.0}})
    r = client.post("/v1/config/rollback/1", headers={**AUTH, "If-Match": "2"})
    assert r.status_code == 200 and r.json()["version"] == 3
    assert r.json()["config"]["criticality"]["tau_vulnerable_s"] == 1.5
    assert client.get("/v1/config/versions/2").json()["config"]["criticality"]["tau_vulnerable_s"] == 3.0
    assert client.post("/v1/config/rollback/99", headers={**AUTH, "If-Match": "*"}).status_code == 404
    assert client.post("/v1/config/rollback/1", headers={**AUTH, "If-Match": "2"}).status_code == 412
    assert client.post("/v1/config/rollback/1", headers=AUTH).status_code == 428
    assert client.post("/v1/config/rollback/abc", headers={**AUTH, "If-Match": "*"}).status_code == 422
    assert client.get("/v1/config/versions/0").status_code == 422
    hist = client.get("/v1/config/history", params={"since": 1}).json()["history"]
    assert [h["kind"] for h in hist] == ["patch", "rollback"] and hist[-1]["rollback_to"] == 1


def test_schema_and_openapi(client):
    schema = client.get("/v1/config/schema").json()
    crit = schema["$defs"]["CriticalityConfig"]["properties"]["tau_motorized_s"]
    assert crit["minimum"] == 0 and crit["maximum"] == 20
    assert schema["properties"]["criticality"]["x-live"] and schema["properties"]["control"]["readOnly"]
    api = client.get("/openapi.json").json()
    for path in ("/v1/config", "/v1/config/schema", "/v1/config/history", "/v1/config/rollback/{version}",
                 "/v1/status", "/v1/budget", "/v1/detections/latest", "/v1/criticality/latest"):
        assert path in api["paths"], path
    body = api["paths"]["/v1/config"]["patch"]["requestBody"]["content"]["application/merge-patch+json"]["schema"]
    assert "criticality" in body["properties"]


def test_status_is_degraded_when_a_live_service_goes_silent_or_the_mandatory_set_is_old(store):
    import time as _time
    mesh = FakeMesh()
    now = _time.time_ns()
    mesh.alive = lambda: {"coordinator", "control", "mandatory_lane"}
    mesh.status = lambda service: {"version": "0.1.0", "pid": 7, "counters": {"frames": 9},
                                   "published_wall_ns": now - (30 * 10**9 if service == "coordinator" else 0),
                                   "inputs": {"sensor/lidar/LIDAR_TOP": {"alive": True}}}
    mesh.values["detections/mandatory"] = {"stamp_ns": 1, "meta": {"output_wall_ns": now - 10 * 10**9}}
    with TestClient(create_app(store, mesh, TOKEN)) as c:
        st = c.get("/v1/status").json()
    assert st["health"] == "degraded"
    assert any(r.startswith("coordinator: alive but no status") for r in st["degraded_reasons"])
    assert any(r.startswith("mandatory_lane: LiDAR flows but the newest mandatory set") for r in st["degraded_reasons"])
    assert st["services"]["coordinator"]["status_age_s"] > 20


def test_mesh_endpoints(client):
    st = client.get("/v1/status").json()
    assert st["services"]["coordinator"] == {"alive": True, "version": "0.1.0", "pid": 7, "config_version": 2,
                                             "config_rejected": {}, "last_frame": 41, "counters": {"frames": 9},
                                             "inputs_alive": {"detections": False}}
    assert st["services"]["sync"] == {"alive": False} and st["last_frame"] == 41
    assert st["health"] == "ok" and st["degraded_reasons"] == []
    b = client.get("/v1/budget").json()
    assert b["budget_s"] == pytest.approx(0.05) and b["stage_s"]["fusion"] == 0.01 and b["knobs"]["sweeps"] == 3
    d = client.get("/v1/detections/latest").json()
    assert d["boxes"][0]["velocity"] == [None, 0.0]  # NaN is not JSON
    assert client.get("/v1/criticality/latest").json() == {"frame": 41, "mandatory": 2, "min_ttc_s": None}


def test_mesh_endpoints_without_values_are_404(store):
    mesh = FakeMesh()
    mesh.values = {}
    with TestClient(create_app(store, mesh, TOKEN)) as c:
        assert c.get("/v1/detections/latest").status_code == 404
        assert c.get("/v1/criticality/latest").status_code == 404
        assert c.get("/v1/budget").status_code == 200
    with TestClient(create_app(store, None, TOKEN)) as c:
        assert c.get("/v1/status").status_code == 404


def test_jsonable():
    import numpy as np
    assert jsonable({"a": (1, np.float32(2.5), float("-inf")), 3: np.arange(2), "b": b"x"}) == {
        "a": [1, 2.5, None], "3": [0, 1], "b": None}


# ---- control settings from the environment, token loading
def test_env_overrides_of_the_control_section(tmp_path):
    cfg = load_config(environ={"MMBEV_CONTROL__PORT": "9123", "MMBEV_CONTROL__TOKEN_FILE": str(tmp_path / "t"),
                               "MMBEV_CONTROL__HOST": "0.0.0.0"})
    assert cfg.control.port == 9123 and cfg.control.token_file == str(tmp_path / "t")
    assert cfg.control.host == "0.0.0.0" and load_config(environ={}).control.host == "127.0.0.1"
    with pytest.raises(ConfigError, match="control.port"):
        load_config(environ={"MMBEV_CONTROL__PORT": "70000"})


def test_token_from_file_or_secret(tmp_path):
    f = tmp_path / "token"
    f.write_text(f"  {TOKEN}\nignored\n")
    assert load_token(str(f), {}) == TOKEN
    assert load_token("", {TOKEN_ENV: TOKEN}) == TOKEN
    assert load_token("", {}) is None
    f.write_text("short\n")
    with pytest.raises(ConfigError, match="at least 16"):
        load_token(str(f), {})
    with pytest.raises(ConfigError, match="cannot read"):
        load_token(str(tmp_path / "missing"), {})
    with pytest.raises(ConfigError):
        load_token("", {TOKEN_ENV: ""})


# ---- property-based fuzz of the whole API (schemathesis: positive and negative cases from the OpenAPI)
_fuzz_store = ConfigStore(Config(), store_id="fuzz01")
api_schema = schemathesis.openapi.from_asgi("/openapi.json", create_app(_fuzz_store, FakeMesh(), TOKEN))


@api_schema.parametrize()
@settings(max_examples=25, deadline=None, derandomize=True, database=None,
          suppress_health_check=list(HealthCheck))
def test_fuzz_no_server_errors(case):
    headers = {**(case.headers or {})}
    if case.method in ("PATCH", "POST") and zlib.crc32(repr(case.body).encode()) % 3:
        headers.update(AUTH)  # most writes authorized, so the fuzzer reaches validation, not only 401
        headers.setdefault("If-Match", "*")
    response = case.call(headers=headers)
    assert response.status_code < 500, (case.method, case.path, case.body, response.text)
    if response.status_code == 422:
        assert all("field" in e and "reason" in e for e in response.json().get("errors", [])), response.text
    current = _fuzz_store.current
    assert Config.model_validate(current.config) == _fuzz_store.model  # whatever was accepted is valid
