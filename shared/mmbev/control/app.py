"""The control plane's HTTP API (FastAPI): the config store (mmbev.config.store) and a view of the Zenoh mesh.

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

from typing import Optional

from fastapi import FastAPI

from mmbev import __version__
from mmbev.config.store import ConfigStore
from mmbev.control.auth import WriteAccess
from mmbev.control.problems import install_handlers, problem_openapi
from mmbev.control.routes import ControlState, MeshView, config_router, mesh_router


def create_app(store: ConfigStore, mesh: Optional[MeshView] = None, token: Optional[str] = None,
               require_if_match: bool = True) -> FastAPI:
    """The API over `store` and `mesh` (None: the mesh routes answer 404); `token` opens writes (None: read-only)."""
    app = FastAPI(title="mm-bev control plane", version=__version__,
                  description="Tune the running mm-bev mesh: versioned config, status, budget, latest outputs. "
                              "Every error is an RFC 9457 problem (application/problem+json).")
    app.openapi = lambda: problem_openapi(app)
    app.state.mmbev = ControlState(store, mesh, WriteAccess(token, require_if_match))
    install_handlers(app)
    app.include_router(config_router())
    app.include_router(mesh_router())
    return app
