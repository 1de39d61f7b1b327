"""The control plane's Zenoh side: the mesh as the HTTP shell sees it (ZenohMesh), the config store (its history
in control.data_dir, else restored from what the services run now), and the announcer that puts every committed
version on config/update and keeps it as the latest value of `config`."""
from __future__ import annotations

import logging
import threading
import time

from typing import Optional

from mmbev.config.sqlite_backend import SqliteBackend, history_file
from mmbev.config.store import ConfigStore, Version, restore_config
from mmbev.mesh import decoders
from mmbev.transport import messages, topics
from mmbev.transport.runtime import Node

log = logging.getLogger("mmbev.control")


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
        msg = self._node.get_latest(topics.status_topic(service), self._timeout, decoders.decode_status)
        # the publish instant rides along, so /v1/status can tell a stalled service (alive, but silent)
        return dict(msg.meta, published_wall_ns=msg.stamp_ns) if msg is not None else None

    def latest(self, name: str):
        msg = self._node.get_latest(topics.topic(name), self._timeout, decoders.decoder(name))
        if msg is None:
            return None
        if isinstance(msg, messages.Detections):
            return {"stamp_ns": msg.stamp_ns, "frame_id": msg.frame_id, "valid": msg.valid, "meta": msg.meta,
                    "boxes": [{"class_name": b.class_name, "center": b.center, "size_wlh": b.size_wlh, "yaw": b.yaw,
                               "velocity": b.velocity, "score": b.score, "instance_id": b.instance_id}
                              for b in msg.boxes]}
        return msg.meta if name in ("plan", "criticality") else {"stamp_ns": msg.stamp_ns, "meta": msg.meta}


def open_history(cfg) -> Optional[SqliteBackend]:
    """The persistent history of this robot's config (control.data_dir), or None: in memory. A damaged, foreign
    or locked file is a StoreFileError (a ConfigError: `mmbev service control` exits 2 naming the file)."""
    cc = cfg.control
    return SqliteBackend(history_file(cc.data_dir, cfg.robot), cc.busy_timeout_s) if cc.data_dir else None


def restored_store(node: Node, cfg, backend: Optional[SqliteBackend] = None) -> ConfigStore:
    """A history that holds versions resumes (same store, next version; see ConfigStore). Otherwise, after a
    restart, carry on with what the services run now (while no control plane is alive, `mmbev up`'s supervisor
    answers with the last announced version) instead of reverting them to the startup values. A session that has
    just opened may not reach that queryable yet: ask for a couple of seconds before starting fresh."""
    cc = cfg.control
    if backend is not None and backend.newest() is not None:
        store = ConfigStore(cfg, limit=cc.history_limit, backend=backend)
        _log_resume(store)
        return store
    previous, deadline = None, time.monotonic() + 2.0
    while previous is None and node.ok():
        previous = node.get_latest(topics.topic("config"), timeout=cc.query_timeout_s)
        if previous is None and time.monotonic() >= deadline:
            break
        if previous is None:
            time.sleep(0.2)
    restored = restore_config(cfg, previous.meta if previous is not None else None)
    if restored is None:
        store = ConfigStore(cfg, limit=cc.history_limit, backend=backend)
    else:
        log.info("restored the config of store %s version %s", previous.meta["store"], previous.meta["version"])
        store = ConfigStore(restored, limit=cc.history_limit, backend=backend, startup=cfg,
                            actor=f"restored from store {previous.meta['store']} version {previous.meta['version']}")
    log.info("config history: %s (store %s, new)", store.location, store.store_id)
    return store


def _log_resume(store: ConfigStore) -> None:
    r = store.resumed or {}
    log.info("config history: %s (store %s) resumed at version %s", store.location, store.store_id,
             r.get("from_version"))
    if r.get("fallback"):
        log.warning("the history's values and this run's config changes do not fit together (%s): this run's "
                    "config as it is; the earlier versions stay for rollback", r["fallback"])
    if r.get("startup_version"):
        log.info("config version %d (startup): %s", r["startup_version"],
                 ", ".join(f"{c['path']} {c['old']!r} -> {c['new']!r}" for c in r["changes"]))
    if r.get("kept"):
        log.info("the history keeps %s (PATCHed; this run's config file/environment has the same values as at the "
                 "last start)", ", ".join(f"{c['path']} = {c['new']!r}" for c in r["kept"][:20]))


class Announcer:
    """store listener: each committed version out on config/update and as the latest value of `config` (in the
    store's lock, so versions leave in order); refresh() re-puts the last one (late joiners, rate checks)."""

    def __init__(self, node: Node, jsonable):
        self.config_pub = node.publisher(topics.topic("config"))
        self.update_pub = node.publisher(topics.topic("config/update"))
        self.jsonable = jsonable
        self.lock = threading.Lock()
        self.meta = None

    def __call__(self, v: Version, store_id: str) -> None:
        meta = self.jsonable(announcement(v, store_id))
        with self.lock:
            self.config_pub.put(messages.Message("config", time.time_ns(), "", meta=meta))
            self.update_pub.put(messages.Message("config_update", time.time_ns(), "", meta=meta))
            self.meta = meta
        if v.version > 1:
            log.info("config version %d by %s: %s", v.version, v.actor,
                     ", ".join(f"{c['path']} {c['old']!r} -> {c['new']!r}" for c in v.changes))

    def refresh(self) -> None:
        with self.lock:  # the last announced version: never older than what a commit just put
            self.config_pub.put(messages.Message("config", time.time_ns(), "", meta=self.meta))
