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

Status codes: 400 unparsable JSON or If-Match, 401 no bearer token, 403 wrong token or writes disabled, 404 unknown
version or no value on the mesh yet, 412 stale If-Match, 413 body too large, 415 not JSON, 422 invalid value (every
field with its reason; nothing is applied), 428 If-Match missing. Never a 5xx for any input.
"""
from __future__ import annotations

import copy
import hashlib
import hmac
import json
import math
import time
from pathlib import Path
from typing import Any, Mapping, Optional, Protocol

from fastapi import FastAPI, Header, Query, Request
from fastapi import Path as PathParam
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from mmbev import __version__
from mmbev.config.schema import Config, ConfigError
from mmbev.config.store import (BadPrecondition, ConfigStore, InvalidPatch, StaleVersion, StoreError,
                                UnknownVersion)

TOKEN_ENV = "MMBEV_CONTROL_TOKEN"  # the secret's variable when control.token_file is empty
MIN_TOKEN_CHARS = 16
MAX_BODY_BYTES = 64 * 1024
MAX_PATCH_DEPTH = 16
JSON_TYPES = ("application/merge-patch+json", "application/json")

STATUS_OF = {InvalidPatch: 422, StaleVersion: 412, UnknownVersion: 404, BadPrecondition: 400}


class MeshView(Protocol):
    """What the HTTP shell asks the mesh (services/control/main.py answers over Zenoh; tests use a fake)."""

    def alive(self) -> set: ...

    def status(self, service: str) -> Optional[dict]: ...

    def latest(self, name: str) -> Optional[dict]: ...  # "detections" | "criticality" | "plan" -> JSON-able


def load_token(token_file: str, environ: Mapping[str, str]) -> Optional[str]:
    """The write token: the first line of `token_file`, else the MMBEV_CONTROL_TOKEN secret, else None (writes
    refused). A configured but unreadable, empty or short token is a ConfigError: never silently open."""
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


def _error(status: int, message: str, **extra) -> JSONResponse:
    return JSONResponse({"error": message, **extra}, status_code=status)


def create_app(store: ConfigStore, mesh: Optional[MeshView] = None, token: Optional[str] = None,
               require_if_match: bool = True) -> FastAPI:
    app = FastAPI(title="mm-bev control plane", version=__version__,
                  description="Tune the running mm-bev mesh: versioned config, status, budget, latest outputs.")
    fingerprint = hashlib.sha256(token.encode()).hexdigest()[:8] if token else None
    seen_alive: set = set()  # services /v1/status has seen alive: one gone since is reported

    # ---- errors: every failure is a 4xx with a reason
    @app.exception_handler(RequestValidationError)
    async def _invalid_request(_request, exc: RequestValidationError):
        errors = [{"field": ".".join(str(x) for x in e.get("loc", ()) if x not in ("body",)) or "<root>",
                   "reason": e.get("msg", "invalid")} for e in exc.errors()]
        return _error(422, "invalid request", errors=errors)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(_request, exc: StarletteHTTPException):
        return _error(exc.status_code, str(exc.detail))

    def store_error(err: StoreError) -> JSONResponse:
        return JSONResponse(err.detail(), status_code=STATUS_OF.get(type(err), 400))

    def versioned(v, status: int = 200, **extra) -> JSONResponse:
        body = {"version": v.version, "store": store.store_id, **extra, "config": v.config}
        return JSONResponse(body, status_code=status, headers={"ETag": store.etag(v)})

    # ---- writes: bearer token, If-Match
    def authorize(authorization: Optional[str], actor_header: Optional[str]):
        """-> (actor, None) or (None, error response)."""
        scheme, _, given = (authorization or "").strip().partition(" ")
        if scheme.lower() != "bearer" or not given.strip():
            return None, JSONResponse({"error": "a write needs 'Authorization: Bearer <token>'"}, status_code=401,
                                      headers={"WWW-Authenticate": 'Bearer realm="mmbev"'})
        if token is None:
            return None, _error(403, f"writes are disabled: no token configured (control.token_file or {TOKEN_ENV})")
        if not hmac.compare_digest(given.strip().encode("utf-8", "replace"), token.encode()):
            return None, _error(403, "the bearer token is not valid")
        who = "".join(ch for ch in (actor_header or "") if ch.isprintable()).strip()[:64]
        return (f"{who} (token {fingerprint})" if who else f"token {fingerprint}"), None

    def precondition(if_match: Optional[str]) -> Optional[int]:
        """The expected version from If-Match (None: unconditional). Raises StoreError; 428 via _Missing."""
        if if_match is None or not if_match.strip():
            if require_if_match:
                raise _MissingPrecondition()
            return None
        return store.parse_if_match(if_match)

    def write_response(version, created: bool) -> JSONResponse:
        return versioned(version, changed=[dict(c) for c in version.changes] if created else [],
                         restart_required=list(version.restart_required) if created else [], created=created)

    # ---- config
    @app.get("/v1/config", summary="The current config version (ETag; If-None-Match gives 304)")
    def get_config(if_none_match: Optional[str] = Header(None)):
        v = store.current
        if if_none_match is not None and store.etag(v) in [t.strip().removeprefix("W/")
                                                           for t in if_none_match.split(",")]:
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

    @app.get("/v1/config/versions/{version}", summary="One kept version in full")
    def get_version(version: int = PathParam(..., ge=1, le=2**53)):
        try:
            return versioned(store.get(version))
        except StoreError as err:
            return store_error(err)

    patch_body = {"required": True, "content": {t: {"schema": patch_schema()} for t in JSON_TYPES}}

    @app.patch("/v1/config", summary="Change the config with a JSON merge patch (all or nothing)",
               openapi_extra={"requestBody": patch_body},
               responses={401: {"description": "no bearer token"}, 403: {"description": "wrong token"},
                          412: {"description": "stale If-Match"}, 422: {"description": "invalid value"},
                          428: {"description": "If-Match missing"}})
    async def patch_config(request: Request, authorization: Optional[str] = Header(None),
                           if_match: Optional[str] = Header(None), x_actor: Optional[str] = Header(None)):
        actor, denied = authorize(authorization, x_actor)
        if denied:
            return denied
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if ctype not in JSON_TYPES:
            return _error(415, f"send the patch as {' or '.join(JSON_TYPES)}, not {ctype or 'no content type'}")
        body = await request.body()
        if len(body) > MAX_BODY_BYTES:
            return _error(413, f"a config patch is at most {MAX_BODY_BYTES} bytes")
        try:
            patch = json.loads(body, parse_constant=_reject_constant)
        except (ValueError, RecursionError) as err:
            return _error(400, f"the body is not JSON: {str(err)[:200]}")
        if _depth(patch, MAX_PATCH_DEPTH) > MAX_PATCH_DEPTH:
            return store_error(InvalidPatch([{"field": "<root>",
                                              "reason": f"nested deeper than {MAX_PATCH_DEPTH} levels"}]))
        try:
            expected = precondition(if_match)
            version, created = store.patch(patch, actor, expected)
        except _MissingPrecondition as err:
            return err.response()
        except StoreError as err:
            return store_error(err)
        return write_response(version, created)

    @app.post("/v1/config/rollback/{version}", summary="A new version with an earlier version's values",
              responses={401: {"description": "no bearer token"}, 403: {"description": "wrong token"},
                         404: {"description": "unknown version"}, 412: {"description": "stale If-Match"},
                         428: {"description": "If-Match missing"}})
    def rollback(version: int = PathParam(..., ge=1, le=2**53), authorization: Optional[str] = Header(None),
                 if_match: Optional[str] = Header(None), x_actor: Optional[str] = Header(None)):
        actor, denied = authorize(authorization, x_actor)
        if denied:
            return denied
        try:
            expected = precondition(if_match)
            v, created = store.rollback(version, actor, expected)
        except _MissingPrecondition as err:
            return err.response()
        except StoreError as err:
            return store_error(err)
        return write_response(v, created)

    # ---- the mesh
    def need_mesh():
        return None if mesh is not None else _error(404, "this control plane is not connected to a mesh")

    def latest_or_404(name: str):
        if (missing := need_mesh()) is not None:
            return missing
        value = mesh.latest(name)
        if value is None:
            return _error(404, f"no latest {name} on the mesh yet (is the pipeline running?)")
        return jsonable(value)

    @app.get("/v1/status", summary="Services alive (Zenoh liveliness), their versions, last frames")
    def status():
        if (missing := need_mesh()) is not None:
            return missing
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

    @app.get("/v1/budget", summary="Per-frame budget, measured stage latencies, current knob settings")
    def budget():
        if (missing := need_mesh()) is not None:
            return missing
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

    @app.get("/v1/detections/latest", summary="The latest detections")
    def detections_latest():
        return latest_or_404("detections")

    @app.get("/v1/criticality/latest", summary="The latest criticality record")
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


class _MissingPrecondition(Exception):
    def response(self) -> JSONResponse:
        return _error(428, "send If-Match: <version> (from GET /v1/config, its ETag) or If-Match: * "
                           "to write whatever the current version is")
