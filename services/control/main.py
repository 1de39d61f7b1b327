"""control: the HTTP control plane (FastAPI, mmbev.control; uvicorn on control.host:control.port) and the owner of
the run's versioned config on Zenoh (plane.py: each version on config/update and as the latest value of `config`)."""
from __future__ import annotations

import logging
import os
import threading
import time

from mmbev.mesh import counters, heartbeat, servicekit

log = logging.getLogger("mmbev.control")


def add_arguments(p) -> None:
    servicekit.add_service_arguments(p)


def main(args, node=None) -> int:
    import uvicorn  # FastAPI only in this process, not in every `mmbev service`
    from mmbev.control.app import create_app
    from mmbev.control.auth import startup_token
    from mmbev.control.problems import jsonable
    from .plane import Announcer, ZenohMesh, open_history, restored_store
    cfg = servicekit.service_config(args)
    cc = cfg.control
    token = startup_token(cc, os.environ)  # a bad or placeholder token is a ConfigError: exit 2 with the reason
    history = open_history(cfg)  # so is a damaged, foreign or locked history file (the message names it)
    with servicekit.open_node("control", cfg, node, announce=True) as node:
        store, announce = restored_store(node, cfg, history), Announcer(node, jsonable)
        store.add_listener(announce)
        announce(store.current, store.store_id)
        app = create_app(store, ZenohMesh(node, cc.query_timeout_s), token, cc.require_if_match)
        if counters.metrics() is not None:  # Prometheus scrapes the control plane on its own HTTP port
            from prometheus_client import make_asgi_app
            app.mount("/metrics", make_asgi_app(registry=counters.metrics().registry))
        server = uvicorn.Server(uvicorn.Config(app, host=cc.host, port=cc.port, log_level="warning",
                                               access_log=False, lifespan="off"))
        (http := threading.Thread(target=server.run, name="http", daemon=True)).start()
        while node.ok() and http.is_alive() and not server.started:
            node.wait(0.05)
        if not server.started:  # stopped while starting, or the port is taken
            if node.ok():
                log.error("the HTTP server did not start on %s:%d (port in use?)", cc.host, cc.port)
            return 1 if node.ok() else 0
        log.info("control plane on http://%s:%d (OpenAPI at /docs), config version %d", cc.host, cc.port,
                 store.current.version)
        status, next_announce = heartbeat.StatusReporter(node, "control"), time.monotonic() + cc.announce_period_s
        while node.ok() and http.is_alive():
            node.wait(0.2)
            status.maybe_publish({"config_version": store.current.version, "store": store.store_id})
            if time.monotonic() >= next_announce:  # the latest value stays fresh for `get` and rate checks
                next_announce = time.monotonic() + cc.announce_period_s
                announce.refresh()
        failed, server.should_exit = node.ok() and not http.is_alive(), True
        http.join(timeout=5.0)
        store.close()
    if failed:  # the HTTP server died under a running node: exit non-zero so the supervisor restarts us
        log.error("the HTTP server stopped unexpectedly")
    return 1 if failed else 0
