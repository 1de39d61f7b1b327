"""The control plane's routes, as two routers over one shared state (the app's `mmbev` state: the store, the mesh
view, the write access; a dependency, `ControlState`):

- config: GET/PATCH /v1/config, its schema, history, kept versions, rollback, and the problem types;
- mesh: /v1/status, /v1/budget, the latest detections and criticality record (404 without a mesh).
"""
from __future__ import annotations

import copy
import json
import time
from dataclasses import dataclass, field
from typing import Any, Optional, Protocol

from fastapi import APIRouter, Depends, Header, Query, Request
from fastapi import Path as PathParam
from fastapi.responses import JSONResponse, Response
from starlette.concurrency import run_in_threadpool

from mmbev.config.schema import Config
from mmbev.config.store import ConfigStore, InvalidPatch
from mmbev.control.auth import WriteAccess
from mmbev.control.problems import PROBLEMS, HTTPProblem, jsonable, problem, problem_responses

MAX_BODY_BYTES = 64 * 1024
MAX_PATCH_DEPTH = 16
JSON_TYPES = ("application/merge-patch+json", "application/json")
ACCEPT_PATCH = ", ".join(JSON_TYPES)  # RFC 5789: the patch formats PATCH /v1/config takes


class MeshView(Protocol):
    """What the HTTP shell asks the mesh (services/control/plane.py answers over Zenoh; tests use a fake)."""

    def alive(self) -> set: ...

    def status(self, service: str) -> Optional[dict]: ...

    def latest(self, name: str) -> Optional[dict]: ...  # "detections" | "criticality" | "plan" -> JSON-able


@dataclass
class ControlState:
    store: ConfigStore
    mesh: Optional[MeshView]
    access: WriteAccess
    seen_alive: set = field(default_factory=set)  # services /v1/status has seen alive: one gone since is reported

    def versioned(self, v, status: int = 200, **extra) -> JSONResponse:
        body = {"version": v.version, "store": self.store.store_id, **extra, "config": v.config}
        return JSONResponse(body, status_code=status, headers={"ETag": self.store.etag(v),
                                                               "Accept-Patch": ACCEPT_PATCH})

    def write_response(self, version, created: bool) -> JSONResponse:
        return self.versioned(version, changed=[dict(c) for c in version.changes] if created else [],
                              restart_required=list(version.restart_required) if created else [], created=created)

    def need_mesh(self) -> MeshView:
        if self.mesh is None:
            raise HTTPProblem(404, "this control plane is not connected to a mesh", "not-found")
        return self.mesh

    def latest_or_404(self, name: str):
        value = self.need_mesh().latest(name)
        if value is None:
            raise HTTPProblem(404, f"no latest {name} on the mesh yet (is the pipeline running?)", "not-found")
        return jsonable(value)


def control_state(request: Request) -> ControlState:
    return request.app.state.mmbev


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


WRITES = dict(_401="no bearer token, or a wrong one (WWW-Authenticate)", _403="writes disabled: no token configured",
              _412="If-Match does not match the current version", _423="the config history is locked by another "
              "writer (Retry-After)", _428="If-Match missing", _503="the config history cannot be written "
              "(Retry-After)")


def config_router() -> APIRouter:
    router = APIRouter()

    @router.get("/v1/config", summary="The current config version (ETag; If-None-Match gives 304)")
    def get_config(if_none_match: Optional[str] = Header(None), st: ControlState = Depends(control_state)):
        v = st.store.current
        tags = [t.strip().removeprefix("W/") for t in (if_none_match or "").split(",")]  # weak comparison
        if if_none_match is not None and (st.store.etag(v) in tags or "*" in tags):
            return Response(status_code=304, headers={"ETag": st.store.etag(v)})
        return st.versioned(v)

    @router.get("/v1/config/schema", summary="JSON schema of the config: bounds, x-live, readOnly")
    def get_schema():
        return Config.model_json_schema()

    @router.get("/v1/config/history", summary="Who changed what, when (oldest first)")
    def get_history(since: int = Query(0, ge=0, le=2**53, description="only versions newer than this"),
                    limit: Optional[int] = Query(None, ge=1, le=100000, description="the newest N entries"),
                    st: ControlState = Depends(control_state)):
        return {"store": st.store.store_id, "current": st.store.current.version,
                "history": st.store.history(since, limit)}

    @router.get("/v1/config/versions/{version}", summary="One kept version in full",
                responses=problem_responses(_404="no such version is kept"))
    def get_version(version: int = PathParam(..., ge=1, le=2**53), st: ControlState = Depends(control_state)):
        return st.versioned(st.store.get(version))

    patch_body = {"required": True, "content": {t: {"schema": patch_schema()} for t in JSON_TYPES}}

    @router.patch("/v1/config", summary="Change the config with a JSON merge patch (all or nothing)",
                  openapi_extra={"requestBody": patch_body},
                  responses=problem_responses(_400="the body is not JSON, or If-Match is malformed",
                                              _413="body too large", _415="not JSON (Accept-Patch says what is)",
                                              _422="an invalid value: every field with its reason", **WRITES))
    async def patch_config(request: Request, authorization: Optional[str] = Header(None),
                           if_match: Optional[str] = Header(None), x_actor: Optional[str] = Header(None),
                           st: ControlState = Depends(control_state)):
        actor = st.access.authorize(authorization, x_actor)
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
            return st.store.patch(patch, actor, st.access.precondition(st.store, if_match))
        return st.write_response(*await run_in_threadpool(write))

    @router.post("/v1/config/rollback/{version}", summary="A new version with an earlier version's values",
                 responses=problem_responses(_400="If-Match is malformed", _404="no such version is kept",
                                             _422="that version's values do not fit the config schema", **WRITES))
    def rollback(version: int = PathParam(..., ge=1, le=2**53), authorization: Optional[str] = Header(None),
                 if_match: Optional[str] = Header(None), x_actor: Optional[str] = Header(None),
                 st: ControlState = Depends(control_state)):
        actor = st.access.authorize(authorization, x_actor)
        return st.write_response(*st.store.rollback(version, actor, st.access.precondition(st.store, if_match)))

    @router.get("/v1/problems", summary="Every problem type of this API's error bodies")
    def problem_types():
        return {f"/v1/problems/{k}": {"status": s, "title": t, "description": d} for k, (s, t, d) in PROBLEMS.items()}

    @router.get("/v1/problems/{name}", summary="What one problem type means",
                responses=problem_responses(_404="no such problem type"))
    def problem_type(name: str = PathParam(..., max_length=64)):
        if name not in PROBLEMS:
            raise HTTPProblem(404, f"no problem type {name!r}; GET /v1/problems lists them")
        status, title, description = PROBLEMS[name]
        return {"type": f"/v1/problems/{name}", "status": status, "title": title, "description": description}

    return router


MESH_404 = problem_responses(_404="no mesh, or no such value on it yet")


def mesh_router() -> APIRouter:
    router = APIRouter()

    @router.get("/v1/status", summary="Services alive (Zenoh liveliness), their versions, last frames",
                responses=MESH_404)
    def status(st: ControlState = Depends(control_state)):
        from mmbev.transport.topics import SERVICES
        mesh = st.need_mesh()
        alive = mesh.alive()
        services = {}
        for name in SERVICES:
            rec = mesh.status(name) if name in alive else None
            entry = {"alive": name in alive}
            if rec:
                frames = [i.get("last_frame") for i in (rec.get("inputs") or {}).values()
                          if isinstance(i, dict) and isinstance(i.get("last_frame"), int)]
                stamp = rec.get("published_wall_ns")
                if isinstance(stamp, int):
                    entry["status_age_s"] = max(0.0, (time.time_ns() - stamp) * 1e-9)
                entry["inputs_alive"] = {k: bool(v.get("alive")) for k, v in (rec.get("inputs") or {}).items()
                                         if isinstance(v, dict)}
                entry.update(version=rec.get("version"), pid=rec.get("pid"),
                             config_version=(rec.get("config") or {}).get("version"),
                             config_rejected=(rec.get("config") or {}).get("rejected", {}),
                             last_frame=max(frames) if frames else None, counters=rec.get("counters", {}))
            services[name] = entry
        det = mesh.latest("detections")
        meta = (det or {}).get("meta", {})
        st.seen_alive.update(n for n, e in services.items() if e["alive"])
        health, reasons = mesh_health(services, mesh.latest("detections/mandatory"), time.time_ns(),
                                      st.store.model.watchdog.silent_s, st.seen_alive)
        return jsonable({"config_version": st.store.current.version, "services": services, "health": health,
                         "degraded_reasons": reasons,
                         "last_frame": meta.get("frame"), "last_e2e_latency_s": meta.get("e2e_latency_s")})

    @router.get("/v1/budget", summary="Per-frame budget, measured stage latencies, current knob settings",
                responses=MESH_404)
    def budget(st: ControlState = Depends(control_state)):
        mesh = st.need_mesh()
        cfg = st.store.model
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

    @router.get("/v1/detections/latest", summary="The latest detections", responses=MESH_404)
    def detections_latest(st: ControlState = Depends(control_state)):
        return st.latest_or_404("detections")

    @router.get("/v1/criticality/latest", summary="The latest criticality record", responses=MESH_404)
    def criticality_latest(st: ControlState = Depends(control_state)):
        return st.latest_or_404("criticality")

    return router


STALE_MANDATORY_S = 2.0  # the mandatory lane publishes at lane.rate_hz: nothing this long while its LiDAR flows


def mesh_health(services: dict, mandatory, now_ns: int, stalled_s: float = 2.5, seen_alive=frozenset()) -> tuple:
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
