"""The config store's SQLite backend: the history survives a reopen (same store id, the next version number, every
audit field), a resume merges this run's startup config three ways and records it as a "startup" version, a damaged, foreign, newer or locked
file is a clear StoreFileError and is never rewritten, a lock while running is StoreLocked with nothing applied,
and concurrent writers (threads, two stores on one file, two processes) never commit the same version."""
from __future__ import annotations

import json
import os
import sqlite3
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from mmbev.config.schema import Config, ConfigError
from mmbev.config.sqlite_backend import SqliteBackend, history_file
from mmbev.config.store import (ConfigStore, StaleVersion, StoreFileError, StoreLocked, StoreUnavailable,
                                UnknownVersion)

REPO = Path(__file__).resolve().parents[3]


class Clock:
    def __init__(self, t: float = 1000.0):
        self.t = t

    def __call__(self):
        self.t += 1.0
        return self.t


def open_store(path, cfg=None, **kw) -> ConfigStore:
    return ConfigStore(cfg or Config(), backend=SqliteBackend(path, kw.pop("busy_timeout_s", 5.0)), **kw)


def test_history_file_is_per_robot(tmp_path):
    assert history_file(tmp_path, "ego") == tmp_path / "control-ego.sqlite3"
    assert history_file("~/x", "r2").parts[-1] == "control-r2.sqlite3" and "~" not in str(history_file("~/x", "r"))


def test_the_history_survives_a_reopen(tmp_path):
    path = tmp_path / "h.sqlite3"
    s = open_store(path, clock=Clock())
    assert s.resumed is None and s.current.kind == "initial"
    s.patch({"criticality": {"d_min_m": 12.0}, "pipeline": {"mode": "sync"}}, "alice", expected_version=1)
    s.patch({"criticality": {"d_min_m": 13.0}}, "bob", expected_version=2)
    before, etag, store_id = s.history(), s.etag(), s.store_id
    s.close()

    again = open_store(path, clock=Clock(5000.0))
    assert again.store_id == store_id and again.etag() == etag  # same store: an ETag from before still matches
    assert again.current.version == 3 and again.resumed == {  # the same startup config: the PATCHes stay
        "from_version": 3, "startup_version": None, "changes": [], "fallback": None,
        "kept": [{"path": "criticality.d_min_m", "old": 10.0, "new": 13.0},
                 {"path": "pipeline.mode", "old": "lockstep", "new": "sync"}]}
    assert again.history() == before  # actor, time, changes, kind, restart_required: all kept
    assert before[1]["actor"] == "alice" and before[1]["restart_required"] == ["pipeline.mode"]
    assert again.parse_if_match(etag) == 3
    v, created = again.patch({"criticality": {"d_min_m": 14.0}}, "carol", expected_version=again.parse_if_match(etag))
    assert created and v.version == 4
    v, _ = again.rollback(2, "dave", expected_version=4)  # a version from before the reopen
    assert v.version == 5 and v.kind == "rollback" and v.rollback_of == 2
    assert v.model().criticality.d_min_m == 12.0 and again.model.criticality.d_min_m == 12.0
    assert again.get(2).config["criticality"]["d_min_m"] == 12.0
    assert [(h["version"], h["actor"], h["kind"]) for h in again.history()] == [
        (1, "startup", "initial"), (2, "alice", "patch"), (3, "bob", "patch"), (4, "carol", "patch"),
        (5, "dave", "rollback")]


def test_a_resume_merges_what_this_runs_config_changed_and_keeps_the_patches(tmp_path):
    """Three ways: the previous run's startup config (the base), the history's newest version, this run's startup
    config. What the file/profile/env changed since the last start is applied, PATCHed values it left alone stay,
    read-only values are this run's; a "startup" version records it."""
    path = tmp_path / "h.sqlite3"
    s = open_store(path)
    s.patch({"criticality": {"d_min_m": 12.0}, "pipeline": {"sweeps": 3}}, "alice")
    s.close()
    startup = Config(control={"port": 9123}, criticality={"tau_vulnerable_s": 2.0})  # a new port, a file edit
    again = open_store(path, startup)
    cur = again.current
    assert cur.version == 3 and cur.kind == "startup" and cur.actor == "startup" and cur.restart_required == ()
    assert list(cur.changes) == [{"path": "criticality.tau_vulnerable_s", "old": 1.5, "new": 2.0},
                                 {"path": "control.port", "old": 8470, "new": 9123}]
    m = again.model
    assert m.control.port == 9123 and m.criticality.tau_vulnerable_s == 2.0  # this run's changes
    assert m.criticality.d_min_m == 12.0 and m.pipeline.sweeps == 3  # the PATCHes the file did not touch
    assert again.resumed["startup_version"] == 3 and again.resumed["fallback"] is None
    assert {c["path"] for c in again.resumed["kept"]} == {"criticality.d_min_m", "pipeline.sweeps"}
    again.close()
    same = open_store(path, startup)  # the same startup config again: nothing to merge, no new version
    assert same.current.version == 3 and same.resumed["changes"] == []
    same.patch({"criticality": {"tau_vulnerable_s": 3.0}}, "bob")  # a PATCH of a value the file set: it stays
    same.close()
    assert open_store(path, startup).model.criticality.tau_vulnerable_s == 3.0
    back = open_store(path, Config())  # back to the defaults: the file's changes are undone, the PATCHes stay
    assert back.model.control.port == 8470 and back.model.criticality.tau_vulnerable_s == 1.5
    assert back.model.criticality.d_min_m == 12.0 and back.current.kind == "startup"


def test_a_merge_that_does_not_validate_takes_this_runs_config_and_keeps_the_history(tmp_path):
    path = tmp_path / "h.sqlite3"
    open_store(path).close()
    c = sqlite3.connect(path)  # a stored version with a field this schema does not know (an older mm-bev's)
    cfg = json.loads(c.execute("SELECT config FROM versions").fetchone()[0])
    cfg["criticality"]["renamed_away"] = 1.0
    c.execute("UPDATE versions SET config = ?", (json.dumps(cfg),))
    c.commit()
    c.close()
    s = open_store(path)
    assert "renamed_away" in s.resumed["fallback"] and s.current.kind == "startup" and s.current.version == 2
    assert list(s.current.changes) == [{"path": "criticality.renamed_away", "old": 1.0, "new": None}]
    assert s.model == Config() and s.get(1).config["criticality"]["renamed_away"] == 1.0  # kept, not rewritten


def test_a_field_the_schema_dropped_leaves_with_the_merge(tmp_path):
    path = tmp_path / "h.sqlite3"
    s = open_store(path)
    s.patch({"criticality": {"d_min_m": 12.0}}, "alice")
    s.close()
    c = sqlite3.connect(path)  # as an older mm-bev with one more field would have written it
    for table, key in (("versions", "config"), ("store", "value")):
        where = "" if table == "versions" else " WHERE key = 'startup_config'"
        for rowid, text in c.execute(f"SELECT rowid, {key} FROM {table}{where}").fetchall():
            doc = json.loads(text)
            doc["lane"]["old_knob"] = 7
            c.execute(f"UPDATE {table} SET {key} = ? WHERE rowid = ?", (json.dumps(doc), rowid))
    c.commit()
    c.close()
    again = open_store(path)
    assert again.resumed["fallback"] is None and again.model.criticality.d_min_m == 12.0  # the PATCH survives
    assert list(again.current.changes) == [{"path": "lane.old_knob", "old": 7, "new": None}]


def _damaged(tmp_path) -> Path:
    path = tmp_path / "h.sqlite3"
    s = open_store(path)
    for i in range(40):
        s.patch({"criticality": {"d_min_m": 11.0 + i}}, "a")
    s.close()
    c = sqlite3.connect(path)
    c.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    c.close()
    data = bytearray(path.read_bytes())
    data[4096 * 3: 4096 * 3 + 3000] = b"\xab" * 3000  # a page in the middle
    path.write_bytes(bytes(data))
    return path


@pytest.mark.parametrize("make", [
    lambda d: (d / "garbage.sqlite3").write_bytes(os.urandom(8192)) and d / "garbage.sqlite3",
    lambda d: (d / "text.sqlite3").write_text("not a database at all\n") and d / "text.sqlite3",
    _damaged,
], ids=["random-bytes", "text", "damaged-page"])
def test_a_corrupt_file_is_a_config_error_naming_it_and_is_left_alone(tmp_path, make):
    path = make(tmp_path)
    before = path.read_bytes()
    with pytest.raises(StoreFileError, match="damaged") as err:
        open_store(path)
    assert str(path) in str(err.value) and isinstance(err.value, ConfigError)
    assert path.read_bytes() == before  # never silently reset


def test_another_applications_database_or_a_newer_schema_is_refused(tmp_path):
    def execute(path, statement):
        c = sqlite3.connect(path)
        c.execute(statement)
        c.commit()
        c.close()

    other = tmp_path / "other.sqlite3"
    execute(other, "CREATE TABLE t (x)")
    with pytest.raises(StoreFileError, match="not an mm-bev config history"):
        open_store(other)
    newer = tmp_path / "newer.sqlite3"
    open_store(newer).close()
    execute(newer, "PRAGMA user_version = 99")
    with pytest.raises(StoreFileError, match="newer mm-bev"):
        open_store(newer)


def test_an_empty_file_becomes_a_new_history(tmp_path):
    path = tmp_path / "h.sqlite3"
    path.write_bytes(b"")
    assert open_store(path).current.version == 1


def test_an_unwritable_folder_is_a_config_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(StoreFileError, match="cannot create the config history folder"):
        SqliteBackend(blocker / "sub" / "h.sqlite3")


def test_locked_at_open_is_a_config_error(tmp_path):
    path = tmp_path / "h.sqlite3"
    open_store(path).close()
    holder = sqlite3.connect(path, isolation_level=None)
    holder.execute("BEGIN IMMEDIATE")
    try:
        with pytest.raises(StoreFileError, match="locked by another process"):
            open_store(path, busy_timeout_s=0.2)
    finally:
        holder.execute("ROLLBACK")
        holder.close()


def test_locked_while_running_refuses_the_write_and_keeps_reading(tmp_path):
    path = tmp_path / "h.sqlite3"
    s = open_store(path, busy_timeout_s=0.2)
    holder = sqlite3.connect(path, isolation_level=None)
    holder.execute("BEGIN IMMEDIATE")  # another writer holds the lock
    try:
        with pytest.raises(StoreLocked) as err:
            s.patch({"criticality": {"d_min_m": 12.0}}, "a")
        assert str(path) in str(err.value) and err.value.extensions() == {"retry_after_s": 1}
        assert s.current.version == 1 and len(s.history()) == 1 and s.get(1).version == 1  # reads go on
    finally:
        holder.execute("ROLLBACK")
        holder.close()
    v, created = s.patch({"criticality": {"d_min_m": 12.0}}, "a", expected_version=1)  # the same request again
    assert created and v.version == 2


def test_a_failing_write_is_store_unavailable_and_applies_nothing(tmp_path):
    path = tmp_path / "h.sqlite3"
    s = open_store(path)
    s._backend._conn.execute("PRAGMA query_only = ON")  # as a read-only file would: every write fails
    with pytest.raises(StoreUnavailable, match="cannot write the config history.*readonly"):
        s.patch({"criticality": {"d_min_m": 12.0}}, "a")
    assert s.current.version == 1 and s.model.criticality.d_min_m == 10.0


def test_the_history_limit_applies_to_the_file(tmp_path):
    s = open_store(tmp_path / "h.sqlite3", limit=3)
    for i in range(5):
        s.patch({"criticality": {"d_min_m": 11.0 + i}}, "a")
    assert [e["version"] for e in s.history()] == [4, 5, 6]
    assert [e["version"] for e in s.history(since=4)] == [5, 6] and [e["version"] for e in s.history(limit=1)] == [6]
    with pytest.raises(UnknownVersion, match="versions 4..6"):
        s.get(2)
    with pytest.raises(UnknownVersion):
        s.rollback(1, "a")


# ---- concurrency
def test_threads_patching_the_same_version_exactly_one_wins(tmp_path):
    s = open_store(tmp_path / "h.sqlite3")
    results, barrier = [], threading.Barrier(8)

    def writer(i):
        barrier.wait()
        try:
            results.append(s.patch({"criticality": {"d_min_m": 20.0 + i}}, f"w{i}", expected_version=1)[0].version)
        except StaleVersion as err:
            results.append(("stale", err.current))
    threads = [threading.Thread(target=writer, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(results, key=str) == sorted([2] + [("stale", 2)] * 7, key=str)
    assert s.current.version == 2


def test_two_stores_on_one_file_never_commit_the_same_version(tmp_path):
    path = tmp_path / "h.sqlite3"
    a, b = open_store(path), open_store(path)
    assert a.store_id == b.store_id
    seen_by_b = []
    b.add_listener(lambda v, sid: seen_by_b.append(v.version))
    a.patch({"criticality": {"d_min_m": 12.0}}, "a", expected_version=1)
    with pytest.raises(StaleVersion) as err:  # b has not read since: its If-Match of version 1 is stale now
        b.patch({"criticality": {"d_min_m": 13.0}}, "b", expected_version=1)
    assert err.value.current == 2
    assert b.current.version == 2 and b.model.criticality.d_min_m == 12.0 and seen_by_b == [2]  # and announced

    def hammer(store, name):
        for i in range(15):
            store.patch({"criticality": {"d_min_m": 20.0 + i + (0.5 if name == "b" else 0.0)}}, name)
    threads = [threading.Thread(target=hammer, args=(st, n)) for st, n in ((a, "a"), (b, "b"))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    versions = [h["version"] for h in a.history()]
    assert versions == list(range(1, 33))  # 2 + 30 writes, every one landed, each number once
    assert a.current.version == b.current.version == versions[-1]


WRITER = """
import sys
from mmbev.config.schema import Config
from mmbev.config.sqlite_backend import SqliteBackend
from mmbev.config.store import ConfigStore
name, path, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
s = ConfigStore(Config(), backend=SqliteBackend(path, 30.0))
print("ready", flush=True)
sys.stdin.readline()
offset = 0.5 if name == "q" else 0.0  # every patch a different value: none is a no-op
made = [s.patch({"criticality": {"d_min_m": 11.0 + i + offset}}, f"{name}-{i}")[0].version for i in range(n)]
print(" ".join(map(str, made)), flush=True)
"""


def test_two_processes_writing_one_file_lose_nothing(tmp_path):
    path = tmp_path / "h.sqlite3"
    open_store(path).close()
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO / "shared"), os.environ.get("PYTHONPATH", "")]))
    procs = [subprocess.Popen([sys.executable, "-c", WRITER, name, str(path), "20"], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True, env=env) for name in ("p", "q")]
    for p in procs:
        assert p.stdout.readline().strip() == "ready"
    for p in procs:  # both start writing together
        p.stdin.write("go\n")
        p.stdin.flush()
    made = []
    for p in procs:
        out, _ = p.communicate(timeout=120)
        assert p.returncode == 0
        made.append([int(x) for x in out.split()])
    assert len(set(made[0]) | set(made[1])) == 40  # no version number committed twice
    history = open_store(path).history()
    assert [h["version"] for h in history] == list(range(1, 42))
    assert sorted(h["actor"] for h in history[1:]) == sorted(f"{n}-{i}" for n in "pq" for i in range(20))
