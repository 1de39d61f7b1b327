"""RFC 9457 problem details (application/problem+json) for every failure of the control plane's API: the problem
types this API names (PROBLEMS, served at /v1/problems), the exception handlers that turn any error into one (FastAPI's
own 404/405/422 included, and a bug into a 500 problem with its traceback logged), and the OpenAPI document with every
4xx/5xx response declared as a Problem."""
from __future__ import annotations

import copy
import http
import json
import logging
import math
from typing import Any, List, Mapping, Optional

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from mmbev.config.store import (BadPrecondition, InvalidPatch, StaleVersion, StoreError, StoreLocked, StoreUnavailable,
                                UnknownVersion)

log = logging.getLogger("mmbev.control")

PROBLEM_JSON = "application/problem+json"
TOKEN_ENV = "MMBEV_CONTROL_TOKEN"  # the secret's variable when control.token_file is empty (auth.load_token)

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


def problem_responses(**codes: str) -> dict:
    """OpenAPI `responses` of a route: {status: description}, each an application/problem+json Problem."""
    return {int(code.lstrip("_")): {"description": text} for code, text in codes.items()}


def problem_openapi(app: FastAPI) -> dict:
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


def _routes(routes):
    """Every route, those of included routers too (FastAPI keeps an included router as one entry)."""
    for r in routes:
        inner = getattr(r, "original_router", None)
        if inner is not None:
            yield from _routes(inner.routes)
        else:
            yield r


def install_handlers(app: FastAPI) -> None:
    """Every failure an RFC 9457 problem: a 4xx with a reason for any input, a 500 problem for a bug."""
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
            allowed = {m for r in _routes(request.app.router.routes) if r.matches(request.scope)[0] != Match.NONE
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
