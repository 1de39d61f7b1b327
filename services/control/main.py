"""control: the HTTP control plane (FastAPI) and the owner of the run's versioned config on Zenoh.

Every committed version is announced on config/update and kept as the latest value of `config` (a restarted
service fetches it at start); the current version is re-published every control.announce_period_s. The HTTP server
(uvicorn, one thread) binds control.host:control.port, localhost unless configured. HTTP logic: app.py; versioned
config: mmbev.config_store; this file only wires them to the Zenoh node.
"""
from __future__ import annotations

import logging
import os
import threading
import time

from mmbev import servicekit
from mmbev.config_store import ConfigStore, Version, restore_config
from mmbev.transport import messages, topics
from mmbev.transport.runtime import Node

log = logging.getLogger("mmbev.control")


def add_arguments(p) -> None:
    servicekit.add_service_arguments(p)


def announcement(v: Version, store_id: str) -> dict:
    return {"version": v.version, "store": store_id, "config": v.config, "actor": v.actor, "at": v.at,
            "kind": v.kind, "changes": [dict(c) for c in v.changes]}


class ZenohMesh:
    """The mesh as the HTTP shell sees it: liveliness, status records and latest values, by Zenoh gets."""

    def __init__(self, node: Node, timeout_s: float):
        self._node = node
        self._watcher = node.watch_alive()
        self._timeout = timeout_s

    def alive(self) -> set:
        return set(self._watcher.alive)

    def status(self, service: str):
        msg = self._node.get_latest(topics.status_topic(service), timeout=self._timeout)
        # the publish instant rides along, so /v1/status can tell a stalled service (alive, but silent)
        return dict(msg.meta, published_wall_ns=msg.stamp_ns) if msg is not None else None

    def latest(self, name: str):
        msg = self._node.get_latest(topics.topic(name), timeout=self._timeout)
        if msg is None:
            return None
        if isinstance(msg, messages.Detections):
            return {"stamp_ns": msg.stamp_ns, "frame_id": msg.frame_id, "valid": msg.valid, "meta": msg.meta,
                    "boxes": [{"class_name": b.class_name, "center": b.center, "size_wlh": b.size_wlh, "yaw": b.yaw,
                               "velocity": b.velocity, "score": b.score, "instance_id": b.instance_id}
                              for b in msg.boxes]}
        return msg.meta if name in ("plan", "criticality") else {"stamp_ns": msg.stamp_ns, "meta": msg.meta}


def main(args) -> int:
    from .app import create_app, jsonable, load_token  # FastAPI only in this process, not in every `mmbev service`
    cfg = servicekit.service_config(args)
    cc = cfg.control
    token = load_token(cc.token_file, os.environ)  # a bad token file is a ConfigError: exit 2 with the reason
    if token is None:
        log.warning("no write token (control.token_file or MMBEV_CONTROL_TOKEN): the config is read-only over HTTP")
    if cc.host not in ("127.0.0.1", "localhost", "::1"):
        log.warning("control plane listens on %s: reachable from other hosts", cc.host)
    import uvicorn
    with Node("control", robot=cfg.robot) as node:
        # After a restart, carry on with what the services run now (while no control plane is alive, `mmbev up`'s
        # supervisor answers with the last announced version) instead of reverting them to the startup values.
        # The last announced config, from whoever answers now (mmbev up's supervisor keeps it). A session that has
        # just opened may not reach that queryable yet: ask for a couple of seconds before starting fresh.
        previous, deadline = None, time.monotonic() + 2.0
        while previous is None and node.ok():
            previous = node.get_latest(topics.topic("config"), timeout=cc.query_timeout_s)
            if previous is None and time.monotonic() >= deadline:
                break
            if previous is None:
                time.sleep(0.2)
        restored = restore_config(cfg, previous.meta if previous is not None else None)
        if restored is not None:
            log.info("restored the config of store %s version %s", previous.meta["store"], previous.meta["version"])
            store = ConfigStore(restored, limit=cc.history_limit,
                                actor=f"restored from store {previous.meta['store']} "
                                      f"version {previous.meta['version']}")
        else:
            store = ConfigStore(cfg, limit=cc.history_limit)
        config_pub = node.publisher(topics.topic("config"))
        update_pub = node.publisher(topics.topic("config/update"))

        pub_lock = threading.Lock()
        announced: dict = {}

        def announce(v: Version, store_id: str) -> None:  # in the store's lock: leaves in version order
            meta = jsonable(announcement(v, store_id))
            with pub_lock:
                config_pub.put(messages.Message("config", time.time_ns(), "", meta=meta))
                update_pub.put(messages.Message("config_update", time.time_ns(), "", meta=meta))
                announced["meta"] = meta
            if v.version > 1:
                log.info("config version %d by %s: %s", v.version, v.actor,
                         ", ".join(f"{c['path']} {c['old']!r} -> {c['new']!r}" for c in v.changes))

        store.add_listener(announce)
        announce(store.current, store.store_id)
        app = create_app(store, ZenohMesh(node, cc.query_timeout_s), token, cc.require_if_match)
        if servicekit.metrics() is not None:  # Prometheus scrapes the control plane on its own HTTP port
            from prometheus_client import make_asgi_app
            app.mount("/metrics", make_asgi_app(registry=servicekit.metrics().registry))
        server = uvicorn.Server(uvicorn.Config(app, host=cc.host, port=cc.port, log_level="warning",
                                               access_log=False, lifespan="off"))
        http = threading.Thread(target=server.run, name="http", daemon=True)
        http.start()
        while node.ok() and http.is_alive() and not server.started:
            node.wait(0.05)
        if not server.started:
            if node.ok():
                log.error("the HTTP server did not start on %s:%d (port in use?)", cc.host, cc.port)
                return 1
            return 0
        log.info("control plane on http://%s:%d (OpenAPI at /docs), config version %d", cc.host, cc.port,
                 store.current.version)
        status = servicekit.StatusReporter(node, "control")
        next_announce = time.monotonic() + cc.announce_period_s
        while node.ok() and http.is_alive():
            node.wait(0.2)
            status.maybe_publish({"config_version": store.current.version, "store": store.store_id})
            if time.monotonic() >= next_announce:  # the latest value stays fresh for `get` and rate checks
                next_announce = time.monotonic() + cc.announce_period_s
                with pub_lock:  # the last announced version: never older than what a commit just put
                    config_pub.put(messages.Message("config", time.time_ns(), "", meta=announced["meta"]))
        failed = node.ok() and not http.is_alive()
        server.should_exit = True
        http.join(timeout=5.0)
    if failed:  # the HTTP server died under a running node: exit non-zero so the supervisor restarts us
        log.error("the HTTP server stopped unexpectedly")
        return 1
    return 0
