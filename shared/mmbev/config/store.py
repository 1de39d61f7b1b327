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
  (initial / patch / rollback / startup). rollback(version) makes a new version with that version's values: history is
  append-only, nothing is ever rewritten.
- Versions are numbered 1, 2, ... per store; `store_id` tells two stores apart.
- Listeners run inside the store's lock after each commit, so announcements leave in version order.
- Where the versions live is the backend's business: MemoryBackend (the default: tests, ephemeral runs, gone with
  the process) or mmbev.config.sqlite_backend.SqliteBackend (one SQLite file: the history, the audit entries and
  the store's identity survive a restart). Every write reads the newest version inside the backend's transaction,
  so two stores on one database file (two processes) never commit the same version number: the second writer sees
  the first one's version and its expected_version is stale.
- Opening a backend that already holds versions resumes it: same store_id (ETags stay valid), the next version
  number. The backend keeps each run's startup config (file, profile, environment), and a resume merges three
  ways: what this run's startup config changes against the previous run's (an edited file, another profile, a
  new port) is applied, every value it leaves alone keeps its stored (maybe PATCHed) value, and read-only values
  are always this run's. When that changes anything, a version of kind "startup" records it (actor `actor`, no
  restart_required: this is the start). `resumed["kept"]` lists the stored values that differ from this run's
  startup config (PATCHes the restart keeps), for a log line. Should the merge not validate (a cross-field rule,
  a field this schema no longer has), the startup version takes this run's startup config as it is, and
  `resumed["fallback"]` says why; the history before it stays for rollback.
"""
from __future__ import annotations

import contextlib
import copy
import datetime
import threading
import time
import uuid
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Optional, Protocol

from pydantic import ValidationError

from mmbev.config.schema import Config, ConfigError, flagged_paths, path_flagged

LIVE_PATHS = flagged_paths("x-live")
READ_ONLY_PATHS = flagged_paths("readOnly")


# ------------------------------------------------------------------------------------------------- errors

class StoreError(Exception):
    """Base of the errors a store operation raises: str() is the reason, `extensions()` the JSON-able members
    that go with it (the HTTP shell puts both in an RFC 9457 problem body)."""

    def extensions(self) -> dict:
        return {}


class InvalidPatch(StoreError):
    """The patch would produce an invalid config; `errors` lists {field, reason, value} for every offender."""

    def __init__(self, errors: list):
        self.errors = errors
        super().__init__("; ".join(f"{e['field']}: {e['reason']}" for e in errors) or "invalid patch")

    def extensions(self) -> dict:
        return {"errors": self.errors}


class StaleVersion(StoreError):
    def __init__(self, expected, current: int, why: str = ""):
        self.expected, self.current = expected, current
        super().__init__(f"{why or f'version {expected} is stale'}: the current version is {current}")

    def extensions(self) -> dict:
        return {"current_version": self.current}


class UnknownVersion(StoreError):
    def __init__(self, version, oldest: int, newest: int):
        self.version, self.oldest, self.newest = version, oldest, newest
        super().__init__(f"no version {version}; versions {oldest}..{newest} are kept")

    def extensions(self) -> dict:
        return {"oldest_version": self.oldest, "current_version": self.newest}


class BadPrecondition(StoreError):
    """An If-Match value that is not a version, an ETag of this store, or '*'."""


class StoreLocked(StoreError):
    """Another connection held the history database's write lock for longer than the busy timeout. Nothing was
    applied; the same request may be sent again (`retry_after_s`)."""

    def __init__(self, location: str, waited_s: float, retry_after_s: int = 1):
        self.location, self.waited_s, self.retry_after_s = location, waited_s, retry_after_s
        super().__init__(f"the config history {location} is locked by another writer (waited {waited_s:g} s); "
                         "nothing was applied: send the request again")

    def extensions(self) -> dict:
        return {"retry_after_s": self.retry_after_s}


class StoreUnavailable(StoreError):
    """The history database cannot be read or written while running (disk full, read-only, damaged since it was
    opened). Nothing was applied; reads carry on with the newest version the store knows."""


class StoreFileError(ConfigError):
    """Opening a history: the file is not an mm-bev history, is damaged, locked, of a newer schema, or its newest
    version does not fit this config schema. A ConfigError, so `mmbev service control` exits 2 with the reason;
    the file is never rewritten."""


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
    kind: str  # "initial" | "patch" | "rollback" | "startup" (this run's read-only values, at a resume)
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


def new_store_id() -> str:
    return uuid.uuid4().hex[:12]


class Backend(Protocol):
    """Where a store's versions live. Every method but transaction() is called inside the store's lock; a
    write is transaction() around newest() + append(), so whatever else writes the same backend (another
    process on the same database file) is serialized with it. Errors: StoreLocked / StoreUnavailable."""

    store_id: str
    location: str  # "memory" or the database file, for messages

    def transaction(self) -> contextlib.AbstractContextManager: ...

    def newest(self) -> Optional[Version]: ...

    def get(self, version: int) -> Optional[Version]: ...

    def bounds(self) -> tuple: ...  # (oldest, newest) version numbers, (0, 0) when empty

    def summaries(self, since: int, limit: Optional[int]) -> list: ...  # Version.summary() dicts, oldest first

    def append(self, version: Version, limit: int) -> None: ...  # and drop all but the newest `limit`

    def changed(self) -> bool: ...  # did another connection commit since the last call?

    def startup_config(self) -> Optional[dict]: ...  # the last run's startup config (JSON), None: never recorded

    def set_startup_config(self, config: dict) -> None: ...  # inside a transaction

    def close(self) -> None: ...


class MemoryBackend:
    """The versions in a list: tests and ephemeral runs (control.data_dir empty). Gone with the process."""

    location = "memory"

    def __init__(self, store_id: Optional[str] = None):
        self.store_id = store_id or new_store_id()
        self._versions: list = []
        self._startup: Optional[dict] = None

    @contextlib.contextmanager
    def transaction(self) -> Iterator[None]:
        yield  # append() is the only mutation and comes last: nothing to undo

    def newest(self) -> Optional[Version]:
        return self._versions[-1] if self._versions else None

    def get(self, version: int) -> Optional[Version]:
        oldest, newest = self.bounds()
        return self._versions[version - oldest] if self._versions and oldest <= version <= newest else None

    def bounds(self) -> tuple:
        return (self._versions[0].version, self._versions[-1].version) if self._versions else (0, 0)

    def summaries(self, since: int, limit: Optional[int]) -> list:
        items = [v.summary() for v in self._versions if v.version > since]
        return items[-limit:] if limit else items

    def append(self, version: Version, limit: int) -> None:
        self._versions.append(version)
        if len(self._versions) > limit:
            del self._versions[: len(self._versions) - limit]

    def changed(self) -> bool:
        return False

    def startup_config(self) -> Optional[dict]:
        return copy.deepcopy(self._startup)

    def set_startup_config(self, config: dict) -> None:
        self._startup = copy.deepcopy(config)

    def close(self) -> None:
        pass


class ConfigStore:
    def __init__(self, initial: Config, *, actor: str = "startup", limit: int = 1000,
                 clock: Callable[[], float] = time.time, store_id: Optional[str] = None,
                 backend: Optional[Backend] = None, startup: Optional[Config] = None):
        """`initial`: version 1 of a new history. `startup`: this run's startup config, what a resume merges
        (default `initial`; they differ when version 1 is restored from what the mesh runs)."""
        if limit < 1:
            raise ValueError("limit must be at least 1")
        if backend is None:
            backend = MemoryBackend(store_id)
        elif store_id is not None and store_id != backend.store_id:
            raise ValueError(f"store_id {store_id!r} is not the backend's ({backend.store_id!r})")
        self._backend = backend
        self.store_id = backend.store_id
        self._clock = clock
        self._limit = limit
        self._lock = threading.RLock()
        self._listeners: list = []
        # None: a fresh history (version 1 is `initial`); else what resuming a stored one did (see the docstring)
        self.resumed: Optional[dict] = None
        try:
            startup = startup or initial
            with self._lock, backend.transaction():
                newest = backend.newest()
                if newest is None:
                    self._cur = Version(1, initial.model_dump(mode="json"), _clean_actor(actor), clock(), "initial")
                    self._model = initial
                    backend.append(self._cur, limit)
                else:
                    self._cur, self._model = self._resume(newest, startup, actor)
                backend.set_startup_config(startup.model_dump(mode="json"))
        except StoreError as err:  # locked or unwritable at the start: the run cannot have its history
            raise StoreFileError(f"{backend.location}: cannot open the config history: {err}") from None

    def _resume(self, newest: Version, startup: Config, actor: str) -> tuple:
        """Three-way merge of a resume (see the module docstring) -> (current Version, its Config)."""
        startup_json = startup.model_dump(mode="json")
        base = self._backend.startup_config()
        candidate = copy.deepcopy(newest.config)
        for c in changed_paths(base, startup_json) if base is not None else []:
            _set_path(candidate, c["path"], copy.deepcopy(c["new"]))  # what this run's file/profile/env changed
        for path in READ_ONLY_PATHS:
            _set_path(candidate, path, _get_path(startup_json, path))
        fallback = None
        try:
            model = Config.model_validate(candidate, strict=True)
        except ValidationError as err:
            fallback = "; ".join(f"{e['field']}: {e['reason']}" for e in validation_errors(err))
            model = startup
        new_json = model.model_dump(mode="json")
        changes = changed_paths(newest.config, new_json)
        cur = newest
        if changes:
            cur = Version(newest.version + 1, new_json, _clean_actor(actor), self._clock(), "startup", tuple(changes))
            self._backend.append(cur, self._limit)
        kept = [c for c in changed_paths(startup_json, new_json) if not path_flagged(c["path"], READ_ONLY_PATHS)]
        self.resumed = {"from_version": newest.version, "startup_version": cur.version if changes else None,
                        "changes": changes, "kept": kept, "fallback": fallback}
        return cur, model

    @property
    def location(self) -> str:
        return self._backend.location

    def close(self) -> None:
        with self._lock:
            self._backend.close()

    # ---- reading
    @property
    def current(self) -> Version:
        with self._lock:
            self._follow()
            return self._cur

    @property
    def model(self) -> Config:
        """The current version as a validated Config."""
        with self._lock:
            cur = self.current
            if self._model is None:
                self._model = Config.model_validate(cur.config)
            return self._model

    def _follow(self) -> None:
        """Take a version another connection committed to the same backend (and tell the listeners, so this
        store's mesh hears of it too). A backend that cannot be read now: carry on with the newest one known."""
        try:
            if not self._backend.changed():
                return
            newest = self._backend.newest()
        except StoreError:
            return
        if newest is not None and newest.version > self._cur.version:
            self._cur, self._model = newest, None
            for fn in self._listeners:
                fn(newest, self.store_id)

    def etag(self, version: Optional[Version] = None) -> str:
        return f'"{(version or self.current).version}-{self.store_id}"'

    def get(self, version: int) -> Version:
        with self._lock:
            found = self._backend.get(version) if isinstance(version, int) else None
            if found is None:
                oldest, newest = self._backend.bounds()
                raise UnknownVersion(version, oldest, newest)
            return found

    def history(self, since: int = 0, limit: Optional[int] = None) -> list:
        """History entries newer than `since`, oldest first; the last `limit` of them when given."""
        with self._lock:
            return self._backend.summaries(since, limit)

    # ---- preconditions
    def parse_if_match(self, header: str) -> Optional[int]:
        """An If-Match header -> the version it names, or None for '*'. Accepts 7, "7" and this store's ETags
        ("7-<store_id>", comma-separated lists of them). If-Match compares strongly (RFC 9110 13.1.1): a weak
        tag (W/"7") never matches, nor does an ETag of another store; when nothing in the list can match it
        raises StaleVersion. Anything else raises BadPrecondition."""
        header = (header or "").strip()
        if header == "*":
            return None
        versions, weak_only = [], True
        for item in header.split(","):
            tag = item.strip()
            weak = tag.startswith("W/")
            if weak:
                tag = tag[2:]
            if len(tag) >= 2 and tag[0] == tag[-1] == '"':
                tag = tag[1:-1]
            number, _, store = tag.partition("-")
            if not number.isdigit() or len(number) > 18 or (store and not store.isalnum()):
                raise BadPrecondition(f"If-Match {item.strip()!r} is not a config version, an ETag or '*'")
            weak_only = weak_only and weak
            if weak or (store and store != self.store_id):
                continue  # a weak tag (strong comparison never matches it), another store's ETag
            versions.append(int(number))
        current = self.current.version
        if not versions:
            raise StaleVersion(header, current, "If-Match compares strongly (RFC 9110 13.1.1): a weak tag never "
                                                "matches; send the ETag as GET /v1/config gives it" if weak_only else
                               f"If-Match {header} names another store's version")
        return current if current in versions else versions[0]

    # ---- writing
    def add_listener(self, fn: Listener) -> None:
        self._listeners.append(fn)

    def patch(self, patch: Any, actor: str, expected_version: Optional[int] = None) -> tuple:
        """Apply a merge patch -> (Version, created). created is False when nothing changed."""
        return self._write(lambda cur: (merge_patch(cur.config, patch), None), actor, "patch", expected_version)

    def rollback(self, version: int, actor: str, expected_version: Optional[int] = None) -> tuple:
        """A new version with `version`'s values (read-only values stay as they are now)."""
        def candidate(cur: Version) -> tuple:
            out = copy.deepcopy(self.get(version).config)
            for path in READ_ONLY_PATHS:
                _set_path(out, path, _get_path(cur.config, path))
            return out, version
        return self._write(candidate, actor, "rollback", expected_version)

    def _write(self, make: Callable, actor: str, kind: str, expected_version: Optional[int]) -> tuple:
        """The one write path: in the backend's transaction, the newest version (whoever wrote it), the
        precondition, the candidate, validation, append; listeners after the commit."""
        with self._lock:
            self._follow()  # what another connection committed so far: known (and announced) before this write
            with self._backend.transaction():
                cur = self._backend.newest()  # the newest, whoever wrote it: the write lock is held from here
                if expected_version is not None and expected_version != cur.version:
                    raise StaleVersion(expected_version, cur.version)
                candidate, rollback_of = make(cur)
                version, model = self._validate(candidate, actor, kind, cur, rollback_of)
                if version is not None:
                    self._backend.append(version, self._limit)
            if version is None:
                return cur, False
            self._cur, self._model = version, model
            for fn in self._listeners:
                fn(version, self.store_id)
            return version, True

    def _validate(self, candidate: Any, actor: str, kind: str, cur: Version, rollback_of: Optional[int]) -> tuple:
        """-> (the new Version, its Config), or (None, None) when nothing changes. Raises InvalidPatch."""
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
            return None, None
        restart = tuple(c["path"] for c in changes if not path_flagged(c["path"], LIVE_PATHS))
        return Version(cur.version + 1, new_json, _clean_actor(actor), self._clock(), kind, tuple(changes),
                       restart, rollback_of), model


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
