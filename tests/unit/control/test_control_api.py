"""The control plane's HTTP shell (FastAPI TestClient, no network): auth (RFC 6750), If-Match (RFC 9110 strong
comparison), RFC 9457 problem bodies for every error, 422 with field and reason, rollback, history, a history that
survives a restart, concurrent writers, a locked history (423), the mesh endpoints against a fake mesh, env
overrides of the control settings, token loading, and a schemathesis fuzz of the whole OpenAPI document asserting
no server error and a problem body for every error."""
from __future__ import annotations

import threading
import warnings
import zlib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

import schemathesis

from mmbev.config.schema import Config, ConfigError, load_config
from mmbev.config.sqlite_backend import SqliteBackend
from mmbev.config.store import ConfigStore
from mmbev.control.app import create_app
from mmbev.control.auth import PLACEHOLDER_TOKENS, load_token
from mmbev.control.problems import PROBLEM_JSON, PROBLEMS, TOKEN_ENV, jsonable

REPO = Path(__file__).resolve().parents[3]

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


def problem(r, status: int, kind: str = None) -> dict:
    """Assert an RFC 9457 problem response; return its body."""
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == PROBLEM_JSON, r.headers
    body = r.json()
    assert body["status"] == status and body["title"] and body["detail"], body
    assert body["type"] == (f"/v1/problems/{kind}" if kind else "about:blank"), body
    if kind:
        assert PROBLEMS[kind][0] == status
    return body


def test_get_config_with_etag_and_304(client):
    r = client.get("/v1/config")
    assert r.status_code == 200 and r.json()["version"] == 1 and r.headers["ETag"] == '"1-unit01"'
    assert r.json()["config"]["criticality"]["tau_motorized_s"] == 2.5
    assert client.get("/v1/config", headers={"If-None-Match": r.headers["ETag"]}).status_code == 304


def test_writes_need_the_token(client, store):
    body = {"criticality": {"d_min_m": 12.0}}
    r = client.patch("/v1/config", json=body, headers={"If-Match": "*"})
    problem(r, 401, "unauthorized")
    assert r.headers["WWW-Authenticate"] == 'Bearer realm="mmbev"'  # RFC 6750 3.1: no error code without a token
    r = client.patch("/v1/config", json=body, headers={"If-Match": "*", "Authorization": "Basic x"})
    assert problem(r, 401, "unauthorized") and "error=" not in r.headers["WWW-Authenticate"]
    r = client.patch("/v1/config", json=body, headers={"If-Match": "*", "Authorization": "Bearer wrong-token"})
    assert "not valid" in problem(r, 401, "invalid-token")["detail"]
    assert r.headers["WWW-Authenticate"].startswith('Bearer realm="mmbev", error="invalid_token"')
    r = client.post("/v1/config/rollback/1", headers={"If-Match": "*", "Authorization": "Bearer ünïcode".encode("latin-1")})
    problem(r, 401, "invalid-token")
    assert store.current.version == 1
    assert client.get("/v1/config/history").status_code == 200  # reads are open


def test_writes_are_refused_without_a_configured_token(store):
    with TestClient(create_app(store, FakeMesh(), None)) as c:
        for headers in ({**AUTH, "If-Match": "*"}, {"If-Match": "*"}):  # no token can help: 403, not 401
            r = c.patch("/v1/config", json={}, headers=headers)
            assert "writes are disabled" in problem(r, 403, "writes-disabled")["detail"]
            assert "WWW-Authenticate" not in r.headers
        problem(c.post("/v1/config/rollback/1", headers=AUTH), 403, "writes-disabled")
        assert c.get("/v1/config").status_code == 200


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
    problem(r, 415)
    assert r.headers["Accept-Patch"].split(", ")[0] == "application/merge-patch+json"  # RFC 5789 3.1
    assert "application/merge-patch+json" in client.get("/v1/config").headers["Accept-Patch"]


def test_422_names_the_field_and_the_reason(client, store):
    r = patch(client, {"criticality": {"tau_motorized_s": 99, "d_min_m": 12.0}})
    (err,) = problem(r, 422, "invalid-config")["errors"]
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
    assert "not JSON" in problem(r, 400, "not-json")["detail"]


def test_deep_and_large_bodies_are_refused(client):
    deep = {}
    node = deep
    for _ in range(50):
        node["a"] = {}
        node = node["a"]
    problem(patch(client, deep), 422, "invalid-config")
    big = b'{"x": "' + b"a" * 70000 + b'"}'
    r = client.patch("/v1/config", content=big, headers={**AUTH, "If-Match": "*", "Content-Type": "application/json"})
    problem(r, 413)


def test_if_match(client):
    problem(patch(client, {"criticality": {"d_min_m": 12.0}}, etag=None), 428, "precondition-required")
    assert patch(client, {"criticality": {"d_min_m": 12.0}}, etag='"1"').status_code == 200
    r = patch(client, {"criticality": {"d_min_m": 13.0}}, etag='"1"')
    assert problem(r, 412, "stale-version")["current_version"] == 2
    problem(patch(client, {"criticality": {"d_min_m": 13.0}}, etag='"2-elsewhere"'), 412, "stale-version")
    problem(patch(client, {"criticality": {"d_min_m": 13.0}}, etag="garbage"), 400, "bad-precondition")
    # RFC 9110 13.1.1: If-Match uses the strong comparison, so a weak tag never matches, even the current one
    etag = client.get("/v1/config").headers["ETag"]
    assert etag == '"2-unit01"' and not etag.startswith("W/")
    body = problem(patch(client, {"criticality": {"d_min_m": 13.0}}, etag=f"W/{etag}"), 412, "stale-version")
    assert body["current_version"] == 2 and "weak" in body["detail"]
    assert patch(client, {"criticality": {"d_min_m": 13.0}}, etag=f"W/{etag}, {etag}").status_code == 200
    # If-None-Match uses the weak comparison (13.1.2)
    etag = client.get("/v1/config").headers["ETag"]
    assert client.get("/v1/config", headers={"If-None-Match": f"W/{etag}"}).status_code == 304
    assert client.get("/v1/config", headers={"If-None-Match": "*"}).status_code == 304
    assert client.get("/v1/config", headers={"If-None-Match": '"1-unit01"'}).status_code == 200


def test_if_match_optional_when_configured(store):
    with TestClient(create_app(store, None, TOKEN, require_if_match=False)) as c:
        assert patch(c, {"criticality": {"d_min_m": 12.0}}, etag=None).status_code == 200


def test_rollback_and_versions(client):
    patch(client, {"criticality": {"tau_vulnerable_s": 3.0}})
    r = client.post("/v1/config/rollback/1", headers={**AUTH, "If-Match": "2"})
    assert r.status_code == 200 and r.json()["version"] == 3
    assert r.json()["config"]["criticality"]["tau_vulnerable_s"] == 1.5
    assert client.get("/v1/config/versions/2").json()["config"]["criticality"]["tau_vulnerable_s"] == 3.0
    body = problem(client.post("/v1/config/rollback/99", headers={**AUTH, "If-Match": "*"}), 404, "unknown-version")
    assert body["current_version"] == 3 and body["oldest_version"] == 1
    problem(client.post("/v1/config/rollback/1", headers={**AUTH, "If-Match": "2"}), 412, "stale-version")
    problem(client.post("/v1/config/rollback/1", headers=AUTH), 428, "precondition-required")
    r = client.post("/v1/config/rollback/abc", headers={**AUTH, "If-Match": "*"})
    assert problem(r, 422, "invalid-request")["errors"][0]["field"] == "path.version"
    problem(client.get("/v1/config/versions/0"), 422, "invalid-request")
    problem(client.get("/v1/config/versions/99"), 404, "unknown-version")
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
    # every declared error is an application/problem+json Problem (FastAPI's own 422 schema included)
    declared = {(path, method, code) for path, item in api["paths"].items() for method, op in item.items()
                for code, resp in op["responses"].items() if code[0] in "45"}
    assert {("/v1/config", "patch", c) for c in ("400", "401", "403", "412", "413", "415", "422", "423", "428",
                                                 "503")} <= declared
    assert ("/v1/config/rollback/{version}", "post", "404") in declared
    for path, method, code in declared:
        content = api["paths"][path][method]["responses"][code]["content"]
        assert content == {PROBLEM_JSON: {"schema": {"$ref": "#/components/schemas/Problem"}}}, (path, code)
    schema = api["components"]["schemas"]["Problem"]
    assert {"type", "title", "status", "detail", "errors", "current_version"} <= set(schema["properties"])
    assert "HTTPValidationError" not in api["components"]["schemas"]


def test_framework_errors_are_problems_too(client):
    problem(client.get("/v1/nothing-here"), 404)
    r = client.delete("/v1/config")
    assert problem(r, 405) and "PATCH" in r.headers["Allow"]
    problem(client.get("/v1/config/history", params={"limit": 0}), 422, "invalid-request")
    assert client.get("/v1/problems/stale-version").json()["status"] == 412
    assert set(client.get("/v1/problems").json()) == {f"/v1/problems/{k}" for k in PROBLEMS}
    problem(client.get("/v1/problems/nope"), 404)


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
        assert "no latest detections" in problem(c.get("/v1/detections/latest"), 404, "not-found")["detail"]
        assert c.get("/v1/criticality/latest").status_code == 404
        assert c.get("/v1/budget").status_code == 200
    with TestClient(create_app(store, None, TOKEN)) as c:
        problem(c.get("/v1/status"), 404, "not-found")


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
    # compose's secret without a token file is /dev/null: a character device is no token (read-only), while an
    # empty regular file is still a mistake said at start
    assert load_token("/dev/null", {}) is None
    f.write_text("")
    with pytest.raises(ConfigError):
        load_token(str(f), {})


def test_the_shipped_placeholder_token_is_refused(tmp_path):
    example = REPO / "deploy" / "control-token.example"
    shipped = example.read_text().strip().splitlines()[0].strip()
    assert shipped in PLACEHOLDER_TOKENS  # the constant follows the file
    with pytest.raises(ConfigError, match="placeholder") as err:
        load_token(str(example), {})
    assert str(example) in str(err.value)
    copy = tmp_path / "token"
    copy.write_text(f"  {shipped}  \n")
    with pytest.raises(ConfigError, match="placeholder"):
        load_token(str(copy), {})
    with pytest.raises(ConfigError, match="placeholder"):
        load_token("", {TOKEN_ENV: shipped})


# ---- persistence and concurrency through the HTTP shell
def _auth(etag):
    return {**AUTH, "If-Match": etag}


def test_the_history_survives_a_control_plane_restart(tmp_path):
    path = tmp_path / "control-ego.sqlite3"
    first = ConfigStore(Config(), backend=SqliteBackend(path))
    with TestClient(create_app(first, FakeMesh(), TOKEN)) as c:
        etag1 = c.get("/v1/config").headers["ETag"]
        r = c.patch("/v1/config", json={"criticality": {"d_min_m": 12.0}}, headers={**_auth(etag1), "X-Actor": "ann"})
        r = c.patch("/v1/config", json={"criticality": {"d_min_m": 13.0}},
                    headers={**_auth(r.headers["ETag"]), "X-Actor": "ben"})
        etag3, store_id = r.headers["ETag"], r.json()["store"]
    first.close()
    restarted = ConfigStore(Config(), backend=SqliteBackend(path))  # a new process opening the same file
    with TestClient(create_app(restarted, FakeMesh(), TOKEN)) as c:
        r = c.get("/v1/config")
        assert r.json()["version"] == 3 and r.json()["store"] == store_id and r.headers["ETag"] == etag3
        hist = c.get("/v1/config/history").json()["history"]
        assert [(h["version"], h["actor"].split(" (")[0]) for h in hist] == [(1, "startup"), (2, "ann"), (3, "ben")]
        problem(c.patch("/v1/config", json={"criticality": {"d_min_m": 1.0}}, headers=_auth(etag1)), 412, "stale-version")
        r = c.post("/v1/config/rollback/2", headers=_auth(etag3))  # the ETag from before the restart still matches
        assert r.status_code == 200 and r.json()["version"] == 4
        assert r.json()["config"]["criticality"]["d_min_m"] == 12.0
    restarted.close()


@pytest.mark.parametrize("backend", ["memory", "sqlite"])
def test_concurrent_patches_exactly_one_wins_per_version_and_none_is_lost(tmp_path, backend):
    store = ConfigStore(Config(), backend=SqliteBackend(tmp_path / "h.sqlite3") if backend == "sqlite" else None)
    n = 8
    with TestClient(create_app(store, FakeMesh(), TOKEN, require_if_match=False)) as c:
        def race(make_headers, make_body):
            barrier, codes = threading.Barrier(n), [None] * n

            def one(i):
                barrier.wait()
                codes[i] = c.patch("/v1/config", json=make_body(i), headers=make_headers(i))
            threads = [threading.Thread(target=one, args=(i,)) for i in range(n)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            return codes

        etag = c.get("/v1/config").headers["ETag"]
        replies = race(lambda i: _auth(etag), lambda i: {"criticality": {"d_min_m": 20.0 + i}})
        assert sorted(r.status_code for r in replies) == [200] + [412] * (n - 1)
        assert all(problem(r, 412, "stale-version")["current_version"] == 2 for r in replies if r.status_code == 412)
        winner = next(r for r in replies if r.status_code == 200).json()
        assert winner["version"] == 2 and store.current.version == 2

        replies = race(lambda i: AUTH, lambda i: {"criticality": {"tau_vulnerable_s": 2.0 + i / 10}})  # no If-Match
        assert [r.status_code for r in replies] == [200] * n
        assert sorted(r.json()["version"] for r in replies) == list(range(3, 3 + n))  # every one landed, once
        hist = c.get("/v1/config/history", params={"since": 2}).json()["history"]
        assert sorted(h["changes"][0]["new"] for h in hist) == [2.0 + i / 10 for i in range(n)]
    store.close()


def test_a_locked_history_is_423_with_retry_after_and_nothing_applied(tmp_path):
    import sqlite3
    path = tmp_path / "h.sqlite3"
    store = ConfigStore(Config(), backend=SqliteBackend(path, busy_timeout_s=0.2))
    holder = sqlite3.connect(path, isolation_level=None)
    with TestClient(create_app(store, FakeMesh(), TOKEN)) as c:
        holder.execute("BEGIN IMMEDIATE")  # another writer (a second control plane, an sqlite3 shell)
        try:
            r = patch(c, {"criticality": {"d_min_m": 12.0}}, etag="1")
            body = problem(r, 423, "store-locked")
            assert str(path) in body["detail"] and r.headers["Retry-After"] == "1" and body["retry_after_s"] == 1
            problem(c.post("/v1/config/rollback/1", headers=_auth("1")), 423, "store-locked")
            assert c.get("/v1/config").json()["version"] == 1  # reads go on
            assert c.get("/v1/config/history").status_code == 200
        finally:
            holder.execute("ROLLBACK")
        assert patch(c, {"criticality": {"d_min_m": 12.0}}, etag="1").json()["version"] == 2  # the same request again
    holder.close()
    store.close()


def test_an_unwritable_history_is_503_with_a_problem_body(tmp_path):
    store = ConfigStore(Config(), backend=SqliteBackend(tmp_path / "h.sqlite3"))
    store._backend._conn.execute("PRAGMA query_only = ON")  # as a read-only file or a full disk would
    with TestClient(create_app(store, FakeMesh(), TOKEN)) as c:
        r = patch(c, {"criticality": {"d_min_m": 12.0}})
        assert "nothing was applied" in problem(r, 503, "store-unavailable")["detail"] and r.headers["Retry-After"]
        assert c.get("/v1/config").json()["version"] == 1
    store.close()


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
    if response.status_code >= 400:  # every error an RFC 9457 problem
        ctype = response.headers.get("content-type")
        assert (ctype[0] if isinstance(ctype, list) else ctype) == PROBLEM_JSON, response.text
        body = response.json()
        assert body["status"] == response.status_code and body["title"] and body["type"], response.text
    if response.status_code == 422:
        assert all("field" in e and "reason" in e for e in response.json().get("errors", [])), response.text
    current = _fuzz_store.current
    assert Config.model_validate(current.config) == _fuzz_store.model  # whatever was accepted is valid
