"""The control plane's HTTP face (FastAPI): a thin shell over mmbev.config.store and a view of the Zenoh mesh.

    GET   /v1/config                  current version: {"version", "store", "config"}; ETag "<version>-<store>"
    GET   /v1/config/schema           the pydantic schema (bounds, "x-live" = applied without restart, "readOnly")
    PATCH /v1/config                  JSON merge patch (RFC 7396), all or nothing; bearer token; If-Match required
    GET   /v1/config/history          who changed what, when (?since=VERSION&limit=N)
    GET   /v1/config/versions/{v}     one kept version in full
    POST  /v1/config/rollback/{v}     a new version with version v's values; bearer token; If-Match required
    GET   /v1/status                  services alive (liveliness), their software/config versions, last frames
    GET   /v1/budget                  per-frame budget, measured stage latencies, current knob settings
    GET   /v1/detections/latest       latest detections (latest-value Zenoh get)
    GET   /v1/criticality/latest      latest criticality record
    GET   /v1/problems/{type}         what a problem type means (the `type` of error bodies)

Every error is an RFC 9457 problem (application/problem+json: type, title, status, detail; extension members
`errors` [{field, reason}], `current_version`, `retry_after_s`), FastAPI's own 404/405/422 included.
Status codes: 400 unparsable JSON or If-Match; 401 no bearer token (WWW-Authenticate: Bearer) or a wrong one
(error="invalid_token", RFC 6750); 403 writes disabled (no token configured); 404 unknown version or no value on
the mesh yet; 412 If-Match does not match (strong comparison, RFC 9110: a weak W/"..." tag never matches); 413 body
too large; 415 not JSON (with Accept-Patch); 422 invalid value (every field with its reason; nothing is applied);
423 the config history is locked by another writer past control.busy_timeout_s (Retry-After; nothing applied);
428 If-Match missing. No input gives a 5xx; 503 (Retry-After) only when the history database cannot be written
at all (disk full, read-only, damaged while running).
"""
from __future__ import annotations

import copy
import hashlib
import hmac
import http
import json
import logging
import math
import time
from pathlib import Path
from typing import Any, List, Mapping, Optional, Protocol

from fastapi import FastAPI, Header, Query, Request
from fastapi import Path as PathParam
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, ConfigDict
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from mmbev import __version__
from mmbev.config.schema import Config, ConfigError
from mmbev.config.store import (BadPrecondition, ConfigStore, InvalidPatch, StaleVersion, StoreError, StoreLocked,
                                StoreUnavailable, UnknownVersion)

log = logging.getLogger("mmbev.control")

TOKEN_ENV = "MMBEV_CONTROL_TOKEN"  # the secret's variable when control.token_file is empty
MIN_TOKEN_CHARS = 16
# deploy/control-token.example's value (a test keeps them equal): published, so it never opens writes
PLACEHOLDER_TOKENS = frozenset({"change-me-example-token-not-for-use"})
MAX_BODY_BYTES = 64 * 1024
MAX_PATCH_DEPTH = 16
JSON_TYPES = ("application/merge-patch+json", "application/json")
ACCEPT_PATCH = ", ".join(JSON_TYPES)  # RFC 5789: the patch formats PATCH /v1/config takes
PROBLEM_JSON = "application/problem+json"
REALM = "mmbev"

# Problem types (RFC 9457): /v1/problems/<name> -> (status, title, what it means). Plain HTTP failures (unknown
# route, wrong method, too large, wrong media type) are "about:blank" with the status's reason phrase.
PROBLEMS = {
    "invalid-config": (422, "Invalid config", "The patch (or rollback) would make an invalid config; `errors` "
                       "lists every offending field with its reason. Nothing was applied."),
    "invalid-request": (422, "Invalid request", "A path or query parameter is missing, of the wrong type or out of "
                        "range; `errors` lists them."),
    "not-json": (400, "Body is not JSON", "The body is not a JSON document (NaN and Infinity are not JSON)."),
    "bad-precondition": (400, "Malformed If-Match", "If-Match is not a version, an ETag of this store or '*'."),
    "stale-version": (412, "Stale version", "If-Match names no current version: another write came first, the tag "
                      "is weak (If-Match compares strongly) or of another store. `current_version` is the one to "
                      "edit; GET /v1/config for its ETag."),
    "precondition-required": (428, "If-Match required", "Writes need If-Match: <version or ETag> from GET /v1/config, "
                              "or If-Match: * for whatever the current version is."),
    "unknown-version": (404, "Unknown version", "No such config version is kept (control.history_limit)."),
    "not-found": (404, "Not found", "Nothing to show: the control plane has no mesh, or the mesh has no such value "
                  "yet (is the pipeline running?)."),
    "unauthorized": (401, "Bearer token required", "Writes need Authorization: Bearer <token> (RFC 6750)."),
    "invalid-token": (401, "Invalid bearer token", "The bearer token is not the control plane's write token."),
    "writes-disabled": (403, "Writes disabled", "This control plane has no write token (control.token_file or "
                        f"{TOKEN_ENV}): it is read-only, and no token can change that."),
    "store-locked": (423, "Config history locked", "Another writer held the config history's lock longer than "
                     "control.busy_timeout_s. Nothing was applied: send the same request again after Retry-After."),
    "store-unavailable": (503, "Config history unavailable", "The config history database cannot be written "
                          "(disk full, read-only, damaged while running). Nothing was applied; reads go on."),
    "internal-error": (500, "Internal error", "An unexpected failure of the control plane; its log has the cause."),
}
PROBLEM_OF = {InvalidPatch: "invalid-config", StaleVersion: "stale-version", UnknownVersion: "unknown-version",
              BadPrecondition: "bad-precondition", StoreLocked: "store-locked",
              StoreUnavailable: "store-unavailable"}


class FieldError(BaseModel):
    field: str
    reason: str
    value: Any = None


class Problem(BaseModel):
    """An RFC 9457 problem detail (application/problem+json), with this API's extension members."""
    model_config = ConfigDict(extra="allow")
    type: str = "about:blank"
    title: str
    status: int
    detail: Optional[str] = None
    instance: Optional[str] = None
    errors: Optional[List[FieldError]] = None
    current_version: Optional[int] = None
    retry_after_s: Optional[int] = None


def problem(status: int, detail: str, kind: Optional[str] = None, headers: Optional[Mapping[str, str]] = None,
            **extensions) -> JSONResponse:
    """An RFC 9457 problem response: `kind` names one of PROBLEMS (else type about:blank, the reason phrase)."""
    if kind:
        body = {"type": f"/v1/problems/{kind}", "title": PROBLEMS[kind][1]}
    else:
        body = {"type": "about:blank", "title": _phrase(status)}
    body.update(status=status, detail=detail, **extensions)
    return JSONResponse(jsonable(body), status_code=status, headers=dict(headers or {}), media_type=PROBLEM_JSON)


def _phrase(status: int) -> str:
    try:
        return http.HTTPStatus(status).phrase
    except ValueError:
        return "Error"


class HTTPProblem(Exception):
    """Raised inside a handler: answered as problem(status, detail, kind, headers)."""

    def __init__(self, status: int, detail: str, kind: Optional[str] = None, headers: Optional[dict] = None):
        super().__init__(detail)
        self.status, self.detail, self.kind, self.headers = status, detail, kind, headers

    def response(self) -> JSONResponse:
        return problem(self.status, self.detail, self.kind, self.headers)


class MeshView(Protocol):
    """What the HTTP shell asks the mesh (services/control/main.py answers over Zenoh; tests use a fake)."""

    def alive(self) -> set: ...

    def status(self, service: str) -> Optional[dict]: ...

    def latest(self, name: str) -> Optional[dict]: ...  # "detections" | "criticality" | "plan" -> JSON-able


def load_token(token_file: str, environ: Mapping[str, str]) -> Optional[str]:
    """The write token: the first line of `token_file`, else the MMBEV_CONTROL_TOKEN secret, else None (read-only:
    writes refused). A configured but unreadable, empty, short or published (the shipped placeholder) token is a
    ConfigError: never silently open, never open with a token everyone knows."""
    if token_file:
        try:
            text = Path(token_file).read_text()
        except (OSError, UnicodeDecodeError) as err:
            raise ConfigError(f"control.token_file: cannot read {token_file}: {err}") from None
        token, source = (text.strip().splitlines() or [""])[0].strip(), f"control.token_file {token_file}"
    elif environ.get(TOKEN_ENV) is not None:
        token, source = environ[TOKEN_ENV].strip(), TOKEN_ENV
    else:
        return None
    if len(token) < MIN_TOKEN_CHARS or not token.isascii() or not token.isprintable():
        raise ConfigError(f"{source}: the token must be at least {MIN_TOKEN_CHARS} printable ASCII characters")
    if token in PLACEHOLDER_TOKENS:
        raise ConfigError(f"{source}: this is the example placeholder shipped in deploy/control-token.example, "
                          "known to everyone: write a secret of your own (e.g. head -c 24 /dev/urandom | base64) "
                          "or give no token for a read-only control plane")
    return token


def startup_token(cc, environ: Mapping[str, str]) -> Optional[str]:
    """load_token for the control section `cc`, with the warnings an operator should see at start."""
    if cc.host not in ("127.0.0.1", "localhost", "::1"):
        log.warning("control plane listens on %s: reachable from other hosts", cc.host)
    token = load_token(cc.token_file, environ)
    if token is None:
        log.warning("no write token (control.token_file or %s): read-only, writes are answered 403", TOKEN_ENV)
    return token


def jsonable(value: Any) -> Any:
    """Plain JSON: NaN/inf become null (JSON has neither), tuples lists, numpy scalars numbers, bytes dropped."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, (bool, int, str)) or value is None:
        return value
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if hasattr(value, "tolist"):  # numpy arrays and scalars
        return jsonable(value.tolist())
    if isinstance(value, (bytes, bytearray, memoryview)):
        return None
    return str(value)


def _depth(value: Any, limit: int) -> int:
    stack, deepest = [(value, 1)], 0
    while stack:
        node, d = stack.pop()
        deepest = max(deepest, d)
        if deepest > limit:
            return deepest
        if isinstance(node, dict):
            stack += [(v, d + 1) for v in node.values()]
        elif isinstance(node, list):
            stack += [(v, d + 1) for v in node]
    return deepest


def _reject_constant(name: str):
    raise ValueError(f"{name} is not JSON")


def patch_schema() -> dict:
    """The request body schema of PATCH /v1/config: the config schema with every member optional and nullable
    ($refs inlined, defaults dropped), so the OpenAPI document says what a merge patch may hold."""
    full = Config.model_json_schema()
    defs = full.pop("$defs", {})

    def walk(node):
        if isinstance(node, dict):
            if "$ref" in node:
                return walk(copy.deepcopy(defs[node["$ref"].split("/")[-1]]))
            out = {k: walk(v) for k, v in node.items() if k not in ("default", "required", "title")}
            if "properties" in out:
                out["properties"] = {k: {"anyOf": [v, {"type": "null"}]} for k, v in out["properties"].items()}
            return out
        if isinstance(node, list):
            return [walk(v) for v in node]
        return node
    schema = walk(full)
    schema["description"] = "JSON merge patch (RFC 7396) of the config: members to change; null resets a member"
    return schema


def problem_responses(**codes: str) -> dict:
    """OpenAPI `responses` of a route: {status: description}, each an application/problem+json Problem."""
    return {int(code.lstrip("_")): {"description": text} for code, text in codes.items()}


def _problem_openapi(app: FastAPI) -> dict:
    """The OpenAPI document with every 4xx/5xx response declared as an application/problem+json Problem (FastAPI's
    default 422 schema replaced), the Problem schema in components."""
    if app.openapi_schema:
        return app.openapi_schema
    doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    schemas = doc.setdefault("components", {}).setdefault("schemas", {})
    for name, schema in Problem.model_json_schema(ref_template="#/components/schemas/{model}").pop("$defs",
                                                                                                   {}).items():
        schemas[name] = schema
    schemas["Problem"] = {k: v for k, v in Problem.model_json_schema(
        ref_template="#/components/schemas/{model}").items() if k != "$defs"}
    ref = {"schema": {"$ref": "#/components/schemas/Problem"}}
    for item in doc.get("paths", {}).values():
        for op in item.values():
            responses = op.setdefault("responses", {})
            if op.get("parameters") or op.get("requestBody"):
                responses.setdefault("422", {"description": "invalid request"})
            for code, resp in responses.items():
                if code[0] in "45":
                    resp["content"] = {PROBLEM_JSON: copy.deepcopy(ref)}
    for unused in ("HTTPValidationError", "ValidationError"):
        if unused in schemas and unused not in json.dumps(doc["paths"]):
            del schemas[unused]
    app.openapi_schema = doc
    return doc


def create_app(store: ConfigStore, mesh: Optional[MeshView] = None, token: Optional[str] = None,
               require_if_match: bool = True) -> FastAPI:
    app = FastAPI(title="mm-bev control plane", version=__version__,
                  description="Tune the running mm-bev mesh: versioned config, status, budget, latest outputs. "
                              "Every error is an RFC 9457 problem (application/problem+json).")
    app.openapi = lambda: _problem_openapi(app)
    fingerprint = hashlib.sha256(token.encode()).hexdigest()[:8] if token else None
    seen_alive: set = set()  # services /v1/status has seen alive: one gone since is reported

    # ---- errors: every failure is an RFC 9457 problem, a 4xx with a reason for any input
    @app.exception_handler(RequestValidationError)
    async def _invalid_request(_request, exc: RequestValidationError):
        errors = [{"field": ".".join(str(x) for x in e.get("loc", ()) if x not in ("body",)) or "<root>",
                   "reason": e.get("msg", "invalid")} for e in exc.errors()]
        return problem(422, "; ".join(f"{e['field']}: {e['reason']}" for e in errors) or "invalid request",
                       "invalid-request", errors=errors)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException):  # unknown routes (404), methods (405)
        headers = dict(exc.headers or {})
        if exc.status_code == 405:  # Allow: every method of the path (the router names only its first route's)
            allowed = {m for r in app.router.routes if r.matches(request.scope)[0] != Match.NONE
                       for m in (getattr(r, "methods", None) or ())}
            headers["Allow"] = ", ".join(sorted(allowed)) or headers.get("Allow", "")
        return problem(exc.status_code, str(exc.detail), headers=headers)

    @app.exception_handler(HTTPProblem)
    async def _http_problem(_request, exc: HTTPProblem):
        return exc.response()

    @app.exception_handler(StoreError)
    async def _store_error(_request, err: StoreError):
        kind = PROBLEM_OF.get(type(err), "bad-precondition")
        headers = {}
        if isinstance(err, (StoreLocked, StoreUnavailable)):
            headers["Retry-After"] = str(getattr(err, "retry_after_s", 5))
            log.warning("%s", err)
        return problem(PROBLEMS[kind][0], str(err), kind, headers, **err.extensions())

    @app.exception_handler(Exception)
    async def _unexpected(_request, err: Exception):  # a bug: still a problem body (and the traceback logged)
        return problem(500, f"unexpected {type(err).__name__}; the control plane's log has the cause",
                       "internal-error")

    def versioned(v, status: int = 200, **extra) -> JSONResponse:
        body = {"version": v.version, "store": store.store_id, **extra, "config": v.config}
        return JSONResponse(body, status_code=status, headers={"ETag": store.etag(v), "Accept-Patch": ACCEPT_PATCH})

    # ---- writes: bearer token (RFC 6750), If-Match (RFC 9110)
    def authorize(authorization: Optional[str], actor_header: Optional[str]) -> str:
        """-> the actor of a write; raises HTTPProblem 403 (writes disabled) or 401 (no or a wrong token)."""
        if token is None:  # no token can open writes here: say so instead of asking for one
            raise HTTPProblem(403, f"writes are disabled: this control plane has no write token (control.token_file "
                                   f"or {TOKEN_ENV}); it is read-only", "writes-disabled")
        scheme, _, given = (authorization or "").strip().partition(" ")
        if scheme.lower() != "bearer" or not given.strip():
            raise HTTPProblem(401, "a write needs 'Authorization: Bearer <token>'", "unauthorized",
                              {"WWW-Authenticate": f'Bearer realm="{REALM}"'})
        if not hmac.compare_digest(given.strip().encode("utf-8", "replace"), token.encode()):
            raise HTTPProblem(401, "the bearer token is not valid", "invalid-token",
                              {"WWW-Authenticate": f'Bearer realm="{REALM}", error="invalid_token", '
                                                   'error_description="the bearer token is not valid"'})
        who = "".join(ch for ch in (actor_header or "") if ch.isprintable()).strip()[:64]
        return f"{who} (token {fingerprint})" if who else f"token {fingerprint}"

    def precondition(if_match: Optional[str]) -> Optional[int]:
        """The expected version from If-Match (None: unconditional). Raises StoreError, or HTTPProblem 428."""
        if if_match is None or not if_match.strip():
            if require_if_match:
                raise HTTPProblem(428, "send If-Match: <version> (from GET /v1/config, its ETag) or If-Match: * "
                                       "to write whatever the current version is", "precondition-required")
            return None
        return store.parse_if_match(if_match)

    def write_response(version, created: bool) -> JSONResponse:
        return versioned(version, changed=[dict(c) for c in version.changes] if created else [],
                         restart_required=list(version.restart_required) if created else [], created=created)

    writes = dict(_401="no bearer token, or a wrong one (WWW-Authenticate)", _403="writes disabled: no token "
                  "configured", _412="If-Match does not match the current version", _423="the config history is "
                  "locked by another writer (Retry-After)", _428="If-Match missing", _503="the config history "
                  "cannot be written (Retry-After)")

    # ---- config
    @app.get("/v1/config", summary="The current config version (ETag; If-None-Match gives 304)")
    def get_config(if_none_match: Optional[str] = Header(None)):
        v = store.current
        tags = [t.strip().removeprefix("W/") for t in (if_none_match or "").split(",")]  # weak comparison
        if if_none_match is not None and (store.etag(v) in tags or "*" in tags):
            return Response(status_code=304, headers={"ETag": store.etag(v)})
        return versioned(v)

    @app.get("/v1/config/schema", summary="JSON schema of the config: bounds, x-live, readOnly")
    def get_schema():
        return Config.model_json_schema()

    @app.get("/v1/config/history", summary="Who changed what, when (oldest first)")
    def get_history(since: int = Query(0, ge=0, le=2**53, description="only versions newer than this"),
                    limit: Optional[int] = Query(None, ge=1, le=100000, description="the newest N entries")):
        return {"store": store.store_id, "current": store.current.version,
                "history": store.history(since, limit)}

    @app.get("/v1/config/versions/{version}", summary="One kept version in full",
             responses=problem_responses(_404="no such version is kept"))
    def get_version(version: int = PathParam(..., ge=1, le=2**53)):
        return versioned(store.get(version))

    patch_body = {"required": True, "content": {t: {"schema": patch_schema()} for t in JSON_TYPES}}

    @app.patch("/v1/config", summary="Change the config with a JSON merge patch (all or nothing)",
               openapi_extra={"requestBody": patch_body},
               responses=problem_responses(_400="the body is not JSON, or If-Match is malformed",
                                           _413="body too large", _415="not JSON (Accept-Patch says what is)",
                                           _422="an invalid value: every field with its reason", **writes))
    async def patch_config(request: Request, authorization: Optional[str] = Header(None),
                           if_match: Optional[str] = Header(None), x_actor: Optional[str] = Header(None)):
        actor = authorize(authorization, x_actor)
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if ctype not in JSON_TYPES:
            return problem(415, f"send the patch as {' or '.join(JSON_TYPES)}, not {ctype or 'no content type'}",
                           headers={"Accept-Patch": ACCEPT_PATCH})
        body = await request.body()
        if len(body) > MAX_BODY_BYTES:
            return problem(413, f"a config patch is at most {MAX_BODY_BYTES} bytes")
        try:
            patch = json.loads(body, parse_constant=_reject_constant)
        except (ValueError, RecursionError) as err:
            return problem(400, f"the body is not JSON: {str(err)[:200]}", "not-json")
        if _depth(patch, MAX_PATCH_DEPTH) > MAX_PATCH_DEPTH:
            raise InvalidPatch([{"field": "<root>", "reason": f"nested deeper than {MAX_PATCH_DEPTH} levels"}])

        def write():  # in a worker thread: the store may wait for the history's lock (control.busy_timeout_s)
            return store.patch(patch, actor, precondition(if_match))
        return write_response(*await run_in_threadpool(write))

    @app.post("/v1/config/rollback/{version}", summary="A new version with an earlier version's values",
              responses=problem_responses(_400="If-Match is malformed", _404="no such version is kept",
                                          _422="that version's values do not fit the config schema", **writes))
    def rollback(version: int = PathParam(..., ge=1, le=2**53), authorization: Optional[str] = Header(None),
                 if_match: Optional[str] = Header(None), x_actor: Optional[str] = Header(None)):
        actor = authorize(authorization, x_actor)
        return write_response(*store.rollback(version, actor, precondition(if_match)))

    @app.get("/v1/problems", summary="Every problem type of this API's error bodies")
    def problem_types():
        return {f"/v1/problems/{k}": {"status": st, "title": t, "description": d} for k, (st, t, d) in PROBLEMS.items()}

    @app.get("/v1/problems/{name}", summary="What one problem type means",
             responses=problem_responses(_404="no such problem type"))
    def problem_type(name: str = PathParam(..., max_length=64)):
        if name not in PROBLEMS:
            raise HTTPProblem(404, f"no problem type {name!r}; GET /v1/problems lists them")
        st, title, description = PROBLEMS[name]
        return {"type": f"/v1/problems/{name}", "status": st, "title": title, "description": description}

    # ---- the mesh
    def need_mesh():
        if mesh is None:
            raise HTTPProblem(404, "this control plane is not connected to a mesh", "not-found")

    def latest_or_404(name: str):
        need_mesh()
        value = mesh.latest(name)
        if value is None:
            raise HTTPProblem(404, f"no latest {name} on the mesh yet (is the pipeline running?)", "not-found")
        return jsonable(value)

    mesh_404 = problem_responses(_404="no mesh, or no such value on it yet")

    @app.get("/v1/status", summary="Services alive (Zenoh liveliness), their versions, last frames",
             responses=mesh_404)
    def status():
        need_mesh()
        from mmbev.transport.topics import SERVICES
        alive = mesh.alive()
        services = {}
        for name in SERVICES:
            st = mesh.status(name) if name in alive else None
            entry = {"alive": name in alive}
            if st:
                frames = [i.get("last_frame") for i in (st.get("inputs") or {}).values()
                          if isinstance(i, dict) and isinstance(i.get("last_frame"), int)]
                stamp = st.get("published_wall_ns")
                if isinstance(stamp, int):
                    entry["status_age_s"] = max(0.0, (time.time_ns() - stamp) * 1e-9)
                entry["inputs_alive"] = {k: bool(v.get("alive")) for k, v in (st.get("inputs") or {}).items()
                                         if isinstance(v, dict)}
                entry.update(version=st.get("version"), pid=st.get("pid"),
                             config_version=(st.get("config") or {}).get("version"),
                             config_rejected=(st.get("config") or {}).get("rejected", {}),
                             last_frame=max(frames) if frames else None, counters=st.get("counters", {}))
            services[name] = entry
        det = mesh.latest("detections")
        meta = (det or {}).get("meta", {})
        seen_alive.update(n for n, e in services.items() if e["alive"])
        health, reasons = _health(services, mesh.latest("detections/mandatory"), time.time_ns(),
                                  store.model.watchdog.silent_s, seen_alive)
        return jsonable({"config_version": store.current.version, "services": services, "health": health,
                         "degraded_reasons": reasons,
                         "last_frame": meta.get("frame"), "last_e2e_latency_s": meta.get("e2e_latency_s")})

    @app.get("/v1/budget", summary="Per-frame budget, measured stage latencies, current knob settings",
             responses=mesh_404)
    def budget():
        need_mesh()
        cfg = store.model
        plan = mesh.latest("plan") or {}
        det = (mesh.latest("detections") or {}).get("meta", {})
        frame_budget = plan.get("budget_s") or 1.0 / cfg.sim.lidar_hz
        stages = det.get("stage_s") or {}
        return jsonable({
            "frame": det.get("frame"), "budget_s": frame_budget,
            "budget_source": "plan" if plan.get("budget_s") else "LiDAR frame period (1 / sim.lidar_hz)",
            "stage_s": stages, "e2e_latency_s": det.get("e2e_latency_s"),
            "knobs": {"plan": plan or None, "sweeps": det.get("sweeps", plan.get("sweeps", cfg.pipeline.sweeps)),
                      "resolution": det.get("resolution", plan.get("resolution")),
                      "lidar_only": det.get("lidar_only"), "mode": cfg.pipeline.mode},
        })

    @app.get("/v1/detections/latest", summary="The latest detections", responses=mesh_404)
    def detections_latest():
        return latest_or_404("detections")

    @app.get("/v1/criticality/latest", summary="The latest criticality record", responses=mesh_404)
    def criticality_latest():
        return latest_or_404("criticality")

    return app


STALE_MANDATORY_S = 2.0  # the mandatory lane publishes at lane.rate_hz: nothing this long while its LiDAR flows


def _health(services: dict, mandatory, now_ns: int, stalled_s: float = 2.5, seen_alive=frozenset()) -> tuple:
    """("ok" | "degraded", reasons): a service alive on Zenoh whose status went silent for stalled_s (the
    watchdog's silent_s: hung, stopped), a service seen alive before that is gone (crashed, being restarted), or a
    mandatory lane whose LiDAR input flows but whose newest mandatory set is old (or missing)."""
    reasons = []
    for name, e in services.items():
        if e.get("alive") and (e.get("status_age_s") or 0.0) > stalled_s:
            reasons.append(f"{name}: alive but no status for {e['status_age_s']:.1f} s (stalled?)")
        elif not e.get("alive") and name in seen_alive:
            reasons.append(f"{name}: was alive, now gone (crashed or restarting)")
    lane = services.get("mandatory_lane", {})
    if lane.get("alive") and any(lane.get("inputs_alive", {}).get(k) for k in lane.get("inputs_alive", {})
                                 if k.startswith("sensor/lidar")):
        out = ((mandatory or {}).get("meta") or {}).get("output_wall_ns")
        age = (now_ns - out) * 1e-9 if isinstance(out, int) else None
        if age is None or age > STALE_MANDATORY_S:
            reasons.append("mandatory_lane: LiDAR flows but " + ("no mandatory set published yet" if age is None
                                                                 else f"the newest mandatory set is {age:.1f} s old"))
    return ("degraded" if reasons else "ok"), reasons
