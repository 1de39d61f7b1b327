"""The versioned configuration behind the control plane: the pure core (no Zenoh, no HTTP).

One store holds every version of the run's Config (the one pydantic schema in config.py):

- patch(merge_patch, actor, expected_version): RFC 7396 JSON merge patch on the current version's JSON form, then
  validated against the schema as a whole. All or nothing: one bad value refuses the whole patch (InvalidPatch
  lists every offending field with its reason) and the current version stays as it was. A patch that changes
  nothing creates no version. `null` removes a member, i.e. it returns to the schema default.
- Read-only values (schema flag "readOnly": robot, transport, control) are refused; a changed value that the
  services only read at start (no "x-live" flag) is accepted and listed in `restart_required`.
- expected_version: optimistic concurrency. A writer says which version it edited; if another write came first,
  StaleVersion names the current one (HTTP 412). The HTTP shell maps If-Match onto it.
- Every version records who (actor), when (unix seconds), what (changed paths, old -> new) and how
  (initial / patch / rollback). rollback(version) makes a new version with that version's values: history is
  append-only, nothing is ever rewritten.
- Versions are numbered 1, 2, ... per store; `store_id` tells two stores (two control-plane runs) apart.
- Listeners run inside the store's lock after each commit, so announcements leave in version order.
"""
from __future__ import annotations

import copy
import datetime
import threading
import time
import uuid
from dataclasses import dataclass
from typing import Any, Callable, Optional

from pydantic import ValidationError

from mmbev.config.schema import Config, flagged_paths, path_flagged

LIVE_PATHS = flagged_paths("x-live")
READ_ONLY_PATHS = flagged_paths("readOnly")


# ------------------------------------------------------------------------------------------------- errors

class StoreError(Exception):
    """Base of the errors a store operation raises; `detail()` is the JSON-able reason."""

    def detail(self) -> dict:
        return {"error": str(self)}


class InvalidPatch(StoreError):
    """The patch would produce an invalid config; `errors` lists {field, reason, value} for every offender."""

    def __init__(self, errors: list):
        self.errors = errors
        super().__init__("; ".join(f"{e['field']}: {e['reason']}" for e in errors) or "invalid patch")

    def detail(self) -> dict:
        return {"error": "invalid config", "errors": self.errors}


class StaleVersion(StoreError):
    def __init__(self, expected, current: int):
        self.expected, self.current = expected, current
        super().__init__(f"version {expected} is stale: the current version is {current}")

    def detail(self) -> dict:
        return {"error": str(self), "current_version": self.current}


class UnknownVersion(StoreError):
    def __init__(self, version, oldest: int, newest: int):
        self.version = version
        super().__init__(f"no version {version}; versions {oldest}..{newest} are kept")


class BadPrecondition(StoreError):
    """An If-Match value that is not a version, an ETag of this store, or '*'."""


# ----------------------------------------------------------------------------------------- merge patch

def merge_patch(target: Any, patch: Any) -> Any:
    """RFC 7396: objects merge recursively, null removes a member, anything else replaces. Inputs unchanged."""
    if not isinstance(patch, dict):
        return copy.deepcopy(patch)
    result = copy.deepcopy(target) if isinstance(target, dict) else {}
    for k, v in patch.items():
        if v is None:
            result.pop(k, None)
        else:
            result[k] = merge_patch(result.get(k), v)
    return result


def changed_paths(old: Any, new: Any, prefix: str = "") -> list:
    """Leaf differences between two JSON documents: [{"path": "a.b", "old": .., "new": ..}] (missing: None)."""
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for k in list(old) + [k for k in new if k not in old]:
            out += changed_paths(old.get(k), new.get(k), f"{prefix}{k}.")
        return out
    if old == new and type(old) is type(new):
        return []
    return [{"path": prefix.rstrip("."), "old": old, "new": new}]


def validation_errors(err: ValidationError) -> list:
    """pydantic errors -> [{field, reason, value}]; the value only when it is a scalar (not a whole section)."""
    out = []
    for e in err.errors(include_url=False):
        item = {"field": ".".join(str(x) for x in e["loc"]) or "<root>", "reason": e["msg"]}
        value = e.get("input")
        if isinstance(value, float) and value != value or value in (float("inf"), float("-inf")):
            item["value"] = str(value)  # JSON has no NaN/Infinity
        elif isinstance(value, str):
            item["value"] = value if len(value) <= 200 else value[:200] + "..."
        elif value is None or isinstance(value, (bool, int, float)):
            item["value"] = value
        out.append(item)
    return out


def restore_config(startup: Config, announced: Any) -> Optional[Config]:
    """The config to start a new store with after a control-plane restart: the values another store announced
    last (what the services run now), with this run's read-only values. None when `announced` is not a valid
    announcement of a control-plane store (the supervisor's startup config has no store)."""
    if not isinstance(announced, dict) or not announced.get("store") or not isinstance(announced.get("config"), dict):
        return None
    candidate = copy.deepcopy(announced["config"])
    current = startup.model_dump(mode="json")
    for path in READ_ONLY_PATHS:
        _set_path(candidate, path, _get_path(current, path))
    try:
        return Config.model_validate(candidate, strict=True)
    except ValidationError:
        return None


# ---------------------------------------------------------------------------------------------- versions

@dataclass(frozen=True)
class Version:
    version: int
    config: dict  # the whole Config, JSON form (model_dump(mode="json"))
    actor: str
    at: float  # unix seconds
    kind: str  # "initial" | "patch" | "rollback"
    changes: tuple = ()  # ({"path", "old", "new"}, ...)
    restart_required: tuple = ()  # changed paths the services read only at start
    rollback_of: Optional[int] = None

    def model(self) -> Config:
        return Config.model_validate(self.config)

    def summary(self) -> dict:
        """The history entry (no config body)."""
        out = {"version": self.version, "at": self.at,
               "at_utc": datetime.datetime.fromtimestamp(self.at, datetime.timezone.utc).isoformat(),
               "actor": self.actor, "kind": self.kind,
               "changes": [dict(c) for c in self.changes], "restart_required": list(self.restart_required)}
        if self.rollback_of is not None:
            out["rollback_to"] = self.rollback_of
        return out


Listener = Callable[[Version, str], None]  # (committed version, store_id)


class ConfigStore:
    def __init__(self, initial: Config, *, actor: str = "startup", limit: int = 1000,
                 clock: Callable[[], float] = time.time, store_id: Optional[str] = None):
        if limit < 1:
            raise ValueError("limit must be at least 1")
        self.store_id = store_id or uuid.uuid4().hex[:12]
        self._clock = clock
        self._limit = limit
        self._lock = threading.RLock()
        self._listeners: list = []
        self._versions: list = [Version(1, initial.model_dump(mode="json"), actor, clock(), "initial")]
        self._model = initial

    # ---- reading
    @property
    def current(self) -> Version:
        with self._lock:
            return self._versions[-1]

    @property
    def model(self) -> Config:
        """The current version as a validated Config."""
        with self._lock:
            return self._model

    def etag(self, version: Optional[Version] = None) -> str:
        return f'"{(version or self.current).version}-{self.store_id}"'

    def get(self, version: int) -> Version:
        with self._lock:
            oldest, newest = self._versions[0].version, self._versions[-1].version
            if not isinstance(version, int) or not oldest <= version <= newest:
                raise UnknownVersion(version, oldest, newest)
            return self._versions[version - oldest]

    def history(self, since: int = 0, limit: Optional[int] = None) -> list:
        """History entries newer than `since`, oldest first; the last `limit` of them when given."""
        with self._lock:
            items = [v.summary() for v in self._versions if v.version > since]
        return items[-limit:] if limit else items

    # ---- preconditions
    def parse_if_match(self, header: str) -> Optional[int]:
        """An If-Match header -> the version it names, or None for '*'. Accepts 7, "7", W/"7" and this store's
        ETags ("7-<store_id>", comma-separated lists of them). An ETag of another store can never match: it
        raises StaleVersion. Anything else raises BadPrecondition."""
        header = (header or "").strip()
        if header == "*":
            return None
        versions = []
        for item in header.split(","):
            tag = item.strip()
            if tag.startswith("W/"):
                tag = tag[2:]
            if len(tag) >= 2 and tag[0] == tag[-1] == '"':
                tag = tag[1:-1]
            number, _, store = tag.partition("-")
            if not number.isdigit() or len(number) > 18 or (store and not store.isalnum()):
                raise BadPrecondition(f"If-Match {item.strip()!r} is not a config version, an ETag or '*'")
            if store and store != self.store_id:
                continue  # another control-plane run's ETag
            versions.append(int(number))
        current = self.current.version
        if not versions:
            raise StaleVersion(header, current)
        return current if current in versions else versions[0]

    # ---- writing
    def add_listener(self, fn: Listener) -> None:
        self._listeners.append(fn)

    def patch(self, patch: Any, actor: str, expected_version: Optional[int] = None) -> tuple:
        """Apply a merge patch -> (Version, created). created is False when nothing changed."""
        with self._lock:
            cur = self._check(expected_version)
            candidate = merge_patch(cur.config, patch)
            return self._commit(candidate, actor, "patch", cur)

    def rollback(self, version: int, actor: str, expected_version: Optional[int] = None) -> tuple:
        """A new version with `version`'s values (read-only values stay as they are now)."""
        with self._lock:
            cur = self._check(expected_version)
            target = self.get(version)
            candidate = copy.deepcopy(target.config)
            for path in READ_ONLY_PATHS:
                _set_path(candidate, path, _get_path(cur.config, path))
            return self._commit(candidate, actor, "rollback", cur, rollback_of=version)

    def _check(self, expected_version: Optional[int]) -> Version:
        cur = self._versions[-1]
        if expected_version is not None and expected_version != cur.version:
            raise StaleVersion(expected_version, cur.version)
        return cur

    def _commit(self, candidate: Any, actor: str, kind: str, cur: Version, rollback_of: Optional[int] = None):
        try:
            # strict: a JSON API takes numbers as numbers ("2.5" is refused, not coerced); ints still fit floats
            model = Config.model_validate(candidate, strict=True)
        except ValidationError as err:
            raise InvalidPatch(validation_errors(err)) from None
        new_json = model.model_dump(mode="json")
        changes = changed_paths(cur.config, new_json)
        frozen = [c for c in changes if path_flagged(c["path"], READ_ONLY_PATHS)]
        if frozen:
            raise InvalidPatch([{"field": c["path"], "value": c["new"] if _scalar(c["new"]) else None,
                                 "reason": "read-only while running: set it in the config file or as "
                                           f"MMBEV_{c['path'].upper().replace('.', '__')} and restart"}
                                for c in frozen])
        if not changes:
            return cur, False
        restart = tuple(c["path"] for c in changes if not path_flagged(c["path"], LIVE_PATHS))
        version = Version(cur.version + 1, new_json, _clean_actor(actor), self._clock(), kind, tuple(changes),
                          restart, rollback_of)
        self._versions.append(version)
        if len(self._versions) > self._limit:
            del self._versions[: len(self._versions) - self._limit]
        self._model = model
        for fn in self._listeners:
            fn(version, self.store_id)
        return version, True


def _scalar(v) -> bool:
    return v is None or isinstance(v, (bool, int, float, str))


def _clean_actor(actor: str) -> str:
    actor = "".join(ch for ch in str(actor or "") if ch.isprintable()).strip()
    return actor[:128] or "anonymous"


def _get_path(doc: dict, path: str):
    node = doc
    for p in path.split("."):
        if not isinstance(node, dict) or p not in node:
            return None
        node = node[p]
    return copy.deepcopy(node)


def _set_path(doc: dict, path: str, value) -> None:
    parts = path.split(".")
    node = doc
    for p in parts[:-1]:
        if not isinstance(node.get(p), dict):  # an announced config may hold anything there: the schema decides
            node[p] = {}
        node = node[p]
    if value is None:
        node.pop(parts[-1], None)
    else:
        node[parts[-1]] = value
