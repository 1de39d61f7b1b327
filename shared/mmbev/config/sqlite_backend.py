"""The config store's persistent backend: one SQLite file (stdlib sqlite3, no server) per robot, so the versions,
their audit entries (actor, time, changes, kind) and the store's identity survive a restart of the control plane
and of the whole mesh. Pure core: no Zenoh, no HTTP.

    <control.data_dir>/control-<robot>.sqlite3      PRAGMA application_id 'mmbv', user_version 1
      store(key TEXT PRIMARY KEY, value TEXT)         'store_id' (the ETags' suffix), 'created_at',
                                                      'startup_config' (the last run's, JSON: a resume's merge base)
      versions(version INTEGER PRIMARY KEY,           unique: two writers can never commit the same number
               at REAL, actor TEXT, kind TEXT,        initial | patch | rollback | startup
               config TEXT, changes TEXT, restart_required TEXT,   JSON
               rollback_of INTEGER)

- Writes run in BEGIN IMMEDIATE: the write lock is taken before the newest version is read, so writers in
  several threads, processes or stores on the same file serialize, and the later one builds on (or, with an
  If-Match, is stale against) the earlier one's version. Journal WAL (readers never wait for a writer),
  synchronous FULL (a committed version is on disk).
- A writer waits up to busy_timeout_s for another writer's lock, then StoreLocked (nothing applied). Any other
  failure while running (disk full, read-only file, damage found) is StoreUnavailable.
- Opening never rewrites what it does not recognise: a file that is not SQLite, fails PRAGMA quick_check, belongs
  to another application, has a newer schema, or stays locked raises StoreFileError (a ConfigError naming the
  file: the control plane exits 2). An empty or new file becomes a new history with a new store_id.
- WAL needs the file on a local file system (not NFS/SMB); the folder must be writable (the -wal/-shm files).
"""
from __future__ import annotations

import contextlib
import json
import sqlite3
import time
from pathlib import Path
from typing import Iterator, Optional, Union

from mmbev.config.store import (StaleVersion, StoreError, StoreFileError, StoreLocked, StoreUnavailable, Version,
                                new_store_id)

APPLICATION_ID = 0x6D6D6276  # "mmbv": marks the file as an mm-bev config history
SCHEMA_VERSION = 1
_BUSY = (5, 6)  # SQLITE_BUSY, SQLITE_LOCKED (primary codes)
_COLUMNS = "version, at, actor, kind, changes, restart_required, rollback_of"
_SCHEMA = (
    "CREATE TABLE IF NOT EXISTS store (key TEXT PRIMARY KEY, value TEXT NOT NULL)",
    "CREATE TABLE IF NOT EXISTS versions ("
    " version INTEGER PRIMARY KEY CHECK (version >= 1),"
    " at REAL NOT NULL,"
    " actor TEXT NOT NULL,"
    " kind TEXT NOT NULL CHECK (kind IN ('initial', 'patch', 'rollback', 'startup')),"
    " config TEXT NOT NULL,"
    " changes TEXT NOT NULL DEFAULT '[]',"
    " restart_required TEXT NOT NULL DEFAULT '[]',"
    " rollback_of INTEGER)",
)


def history_file(data_dir: Union[str, Path], robot: str) -> Path:
    """The history database of one robot's control plane under control.data_dir."""
    return Path(data_dir).expanduser() / f"control-{robot}.sqlite3"


def _busy(err: sqlite3.Error) -> bool:
    code = getattr(err, "sqlite_errorcode", None)
    return (code is not None and code & 0xFF in _BUSY) or "locked" in str(err) or "busy" in str(err)


class SqliteBackend:
    """A store backend on one SQLite file; see the module docstring. Not shared between threads by itself: the
    ConfigStore's lock serializes its calls (check_same_thread is off for that reason)."""

    def __init__(self, path: Union[str, Path], busy_timeout_s: float = 5.0):
        self.path = Path(path)
        self.location = str(self.path)
        self.busy_timeout_s = float(busy_timeout_s)
        self._conn: Optional[sqlite3.Connection] = None
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise StoreFileError(f"{self.path.parent}: cannot create the config history folder "
                                 f"(control.data_dir): {err}") from None
        try:
            self._conn = sqlite3.connect(self.location, timeout=self.busy_timeout_s, isolation_level=None,
                                         check_same_thread=False)
            self.store_id = self._open()
        except StoreFileError:
            self.close()
            raise
        except (sqlite3.Error, StoreError, OSError) as err:
            self.close()
            raise StoreFileError(self._describe(err)) from None

    def _describe(self, err: Exception) -> str:
        if isinstance(err, StoreLocked) or (isinstance(err, sqlite3.Error) and _busy(err)):
            return (f"{self.location}: the config history is locked by another process (waited "
                    f"{self.busy_timeout_s:g} s; another control plane or an sqlite3 shell with an open transaction?)")
        if isinstance(err, sqlite3.DatabaseError) and not isinstance(err, sqlite3.OperationalError):
            return (f"{self.location}: not a readable SQLite database ({err}): the config history is damaged. It "
                    "was left as it is: restore it from a backup, or move it away to start a new history")
        return f"{self.location}: cannot open the config history: {err}"

    def _open(self) -> str:
        c = self._conn
        # identify the file before writing anything to it (a garbage file fails here: "file is not a database")
        app_id = c.execute("PRAGMA application_id").fetchone()[0]
        user_version = c.execute("PRAGMA user_version").fetchone()[0]
        tables = {r[0] for r in c.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        if app_id != APPLICATION_ID and (app_id != 0 or tables):
            raise StoreFileError(f"{self.location}: not an mm-bev config history (a SQLite database of another "
                                 "application); it was left as it is: set control.data_dir to another folder")
        if user_version > SCHEMA_VERSION:
            raise StoreFileError(f"{self.location}: written by a newer mm-bev (history schema {user_version}, this "
                                 f"one reads {SCHEMA_VERSION}); it was left as it is")
        problems = [r[0] for r in c.execute("PRAGMA quick_check").fetchall()]
        if problems != ["ok"]:
            raise StoreFileError(f"{self.location}: the config history is damaged (quick_check: "
                                 f"{'; '.join(map(str, problems[:3]))}); it was left as it is: restore it from a "
                                 "backup, or move it away to start a new history")
        c.execute("PRAGMA journal_mode = WAL")
        c.execute("PRAGMA synchronous = FULL")
        with self.transaction():
            for statement in _SCHEMA:
                c.execute(statement)
            c.execute(f"PRAGMA application_id = {APPLICATION_ID}")
            c.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
            c.execute("INSERT OR IGNORE INTO store (key, value) VALUES ('store_id', ?), ('created_at', ?)",
                      (new_store_id(), repr(time.time())))
            store_id = c.execute("SELECT value FROM store WHERE key = 'store_id'").fetchone()[0]
        if not (isinstance(store_id, str) and store_id.isalnum()):
            raise StoreFileError(f"{self.location}: the config history's store id {store_id!r} is damaged")
        self.newest()  # the newest row decodes, or the file is damaged (StoreUnavailable -> StoreFileError)
        self._data_version = self._pragma("data_version")
        return store_id

    # ---- plumbing
    def _pragma(self, name: str):
        return self._conn.execute(f"PRAGMA {name}").fetchone()[0]

    def _error(self, err: sqlite3.Error, doing: str) -> StoreError:
        if _busy(err):
            return StoreLocked(self.location, self.busy_timeout_s)
        return StoreUnavailable(f"cannot {doing} the config history {self.location}: {err}; nothing was applied")

    def _rows(self, sql: str, args: tuple = ()) -> list:
        try:
            return self._conn.execute(sql, args).fetchall()
        except sqlite3.Error as err:
            raise self._error(err, "read") from None

    def _version(self, row, config: Optional[str] = None) -> Version:
        version, at, actor, kind, changes, restart, rollback_of = row
        try:
            return Version(int(version), json.loads(config) if config is not None else {}, str(actor), float(at),
                           str(kind), tuple(json.loads(changes)), tuple(json.loads(restart)),
                           None if rollback_of is None else int(rollback_of))
        except (TypeError, ValueError) as err:
            raise StoreUnavailable(f"the config history {self.location} has a damaged version {version}: "
                                   f"{err}") from None

    # ---- the Backend protocol
    @contextlib.contextmanager
    def transaction(self) -> Iterator[None]:
        try:
            self._conn.execute("BEGIN IMMEDIATE")  # the write lock now, before anything is read
        except sqlite3.Error as err:
            raise self._error(err, "write") from None
        try:
            yield
        except BaseException:
            with contextlib.suppress(sqlite3.Error):
                self._conn.execute("ROLLBACK")
            raise
        try:
            self._conn.execute("COMMIT")
        except sqlite3.Error as err:
            with contextlib.suppress(sqlite3.Error):
                self._conn.execute("ROLLBACK")
            raise self._error(err, "write") from None

    def newest(self) -> Optional[Version]:
        rows = self._rows(f"SELECT {_COLUMNS}, config FROM versions ORDER BY version DESC LIMIT 1")
        return self._version(rows[0][:-1], rows[0][-1]) if rows else None

    def get(self, version: int) -> Optional[Version]:
        if not -2**63 <= version < 2**63:
            return None
        rows = self._rows(f"SELECT {_COLUMNS}, config FROM versions WHERE version = ?", (version,))
        return self._version(rows[0][:-1], rows[0][-1]) if rows else None

    def bounds(self) -> tuple:
        lo, hi = self._rows("SELECT min(version), max(version) FROM versions")[0]
        return (lo or 0, hi or 0)

    def summaries(self, since: int, limit: Optional[int]) -> list:
        since = max(min(int(since), 2**63 - 1), -2**63)
        rows = self._rows(f"SELECT {_COLUMNS} FROM versions WHERE version > ? ORDER BY version DESC LIMIT ?",
                          (since, int(limit) if limit else -1))
        return [self._version(r).summary() for r in reversed(rows)]

    def append(self, version: Version, limit: int) -> None:
        dump = json.dumps
        try:
            self._conn.execute(
                f"INSERT INTO versions ({_COLUMNS}, config) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (version.version, version.at, version.actor, version.kind, dump(list(version.changes)),
                 dump(list(version.restart_required)), version.rollback_of, dump(version.config)))
            self._conn.execute("DELETE FROM versions WHERE version <= ?", (version.version - limit,))
        except sqlite3.IntegrityError:  # the UNIQUE version: cannot happen under BEGIN IMMEDIATE, never lost
            raise StaleVersion(version.version - 1, self.bounds()[1]) from None
        except sqlite3.Error as err:
            raise self._error(err, "write") from None

    def changed(self) -> bool:
        try:
            now = self._pragma("data_version")
        except sqlite3.Error as err:
            raise self._error(err, "read") from None
        changed, self._data_version = now != self._data_version, now
        return changed

    def startup_config(self) -> Optional[dict]:
        rows = self._rows("SELECT value FROM store WHERE key = 'startup_config'")
        try:
            value = json.loads(rows[0][0]) if rows else None
        except ValueError:
            value = None  # damaged: no merge base, the stored values stay
        return value if isinstance(value, dict) else None

    def set_startup_config(self, config: dict) -> None:
        try:
            self._conn.execute("INSERT OR REPLACE INTO store (key, value) VALUES ('startup_config', ?)",
                               (json.dumps(config),))
        except sqlite3.Error as err:
            raise self._error(err, "write") from None

    def close(self) -> None:
        if self._conn is not None:
            with contextlib.suppress(sqlite3.Error):
                self._conn.close()
            self._conn = None
