"""The control plane's HTTP API (FastAPI): the versioned config (mmbev.config.store) over HTTP, and a view of the
running mesh (status, budget, latest outputs). services/control wires it to Zenoh and serves it with uvicorn.

- problems.py  RFC 9457 problem bodies: the problem types, the error handlers, the OpenAPI document's error responses
- auth.py      the write token (loading, refusing placeholders) and the write access (bearer token, If-Match)
- routes.py    the routers: config (read, patch, roll back, history, schema, problem types) and mesh (status,
               budget, latest detections / criticality), their shared state a dependency
- app.py       create_app: the routers, the handlers and the state in one FastAPI app; the mesh's health
"""
