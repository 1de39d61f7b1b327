"""The config a running service reads every frame (LiveConfig): the control plane's versioned updates, of
which only the schema's live values ("x-live") are applied; everything else keeps the value the process started
with. Pure: the Zenoh wiring (subscribe to config/update, fetch the current version) is mesh.servicekit's."""
from __future__ import annotations

import collections
import logging
from typing import Optional

from pydantic import ValidationError

from mmbev.config.schema import Config, flagged_paths, format_validation_error

log = logging.getLogger("mmbev.service")


def _short(value, limit: int = 120) -> str:
    try:
        text = str(value)
    except RecursionError:
        return "<nested too deep to print>"
    return text[:limit]


def _live_merge(base: dict, incoming: dict, live: frozenset, prefix: str = "") -> dict:
    """`base` with the values of `incoming` at the live paths (and everything below them)."""
    out = dict(base)
    for k, v in base.items():
        path = f"{prefix}{k}"
        if path in live:
            out[k] = incoming.get(k, v)
        elif isinstance(v, dict) and isinstance(incoming.get(k), dict):
            out[k] = _live_merge(v, incoming[k], live, path + ".")
    return out


class LiveConfig:
    """The config a running service reads every loop: the control plane's changes applied without a restart.

        live = servicekit.attach_live_config(node, cfg)  # subscribes to config/update, fetches the version
        while node.ok():
            cfg = live.poll()                      # one Config for this whole iteration: swapped, never mutated

    Only the schema's live values (flag "x-live": criticality thresholds, sweeps, slop, camera deadline/reuse)
    are taken from an update; everything else keeps the value the process started with, because the service
    built its subscribers, grids and encoders from it. So `config` is always what the service really runs with.
    An update that is malformed, invalid for the schema, for another robot, or older than the one applied is
    rejected: counted per reason in `rejected` and logged, and the current config stays.
    """

    LIVE = flagged_paths("x-live")

    def __init__(self, cfg: Config, updates=None, service: str = ""):
        self.config = cfg
        self.version: Optional[int] = None  # the control plane's version applied last (None: the startup config)
        self.store: Optional[str] = None
        self.applied = 0
        self.rejected: collections.Counter = collections.Counter()
        self._updates = updates  # anything with poll() -> Message | None (a TopicSubscriber)
        self._service = service or "service"

    def poll(self) -> Config:
        """Apply every update that has arrived; returns the config to use now."""
        if self._updates is not None:
            while (msg := self._updates.poll()) is not None:
                self.offer(msg.meta)
        return self.config

    def offer(self, meta) -> bool:
        """Validate and apply one announcement {"version", "store", "config"}; False when rejected."""
        if not isinstance(meta, dict) or not isinstance(meta.get("config"), dict) \
                or not isinstance(meta.get("version"), int) or isinstance(meta.get("version"), bool):
            return self._reject("malformed", f"not a versioned config: {_short(meta)}")
        version, store = meta["version"], meta.get("store")
        if store == self.store and self.version is not None and version <= self.version:
            return self._reject("stale", f"version {version} is not newer than {self.version}") if \
                version < self.version else True
        try:
            incoming = Config.model_validate(meta["config"])
        except ValidationError as err:
            return self._reject("invalid", f"version {version}: {format_validation_error(err)}")
        if incoming.robot != self.config.robot:
            return self._reject("robot_mismatch", f"version {version} is for robot {incoming.robot!r}")
        merged = _live_merge(self.config.model_dump(), incoming.model_dump(), self.LIVE)
        try:
            new = Config.model_validate(merged)
        except ValidationError as err:  # e.g. a live value that contradicts a start-only one
            return self._reject("invalid", f"version {version}: {format_validation_error(err)}")
        if new != self.config:
            log.info("%s: config version %s applied", self._service, version)
        self.config, self.version, self.store = new, version, store  # one reference swap
        self.applied += 1
        return True

    def _reject(self, reason: str, detail: str) -> bool:
        """Counted per reason; the first of each reason logged (a flood of bad updates is one line per kind)."""
        self.rejected[reason] += 1
        if self.rejected[reason] == 1:
            log.warning("%s: config update rejected (%s): %s — further '%s' rejections are only counted",
                        self._service, reason, detail, reason)
        return False

    def status(self) -> dict:
        return {"version": self.version, "store": self.store, "applied": self.applied,
                "rejected": dict(self.rejected)}
