"""The versioned config store (pure core of the control plane) and the services' LiveConfig."""
from __future__ import annotations

import pytest

from mmbev.config.schema import Config, flagged_paths
from mmbev.config.store import (BadPrecondition, ConfigStore, InvalidPatch, StaleVersion, UnknownVersion,
                                changed_paths, merge_patch, restore_config)
from mmbev.config.live import LiveConfig
from mmbev.config.sqlite_backend import SqliteBackend
from mmbev.transport.messages import Message


class Clock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        self.t += 1.0
        return self.t


@pytest.fixture(params=["memory", "sqlite"])
def store(request, tmp_path):
    """Every store test runs on both backends: the semantics do not depend on where the versions live."""
    if request.param == "memory":
        yield ConfigStore(Config(), clock=Clock(), store_id="abc123")
        return
    backend = SqliteBackend(tmp_path / "history.sqlite3")
    backend.store_id = "abc123"  # a fixed id for the ETag assertions (a new file's id is random)
    s = ConfigStore(Config(), clock=Clock(), backend=backend)
    yield s
    s.close()


# ---- RFC 7396 (the examples of its appendix A)
@pytest.mark.parametrize("target,patch,result", [
    ({"a": "b"}, {"a": "c"}, {"a": "c"}),
    ({"a": "b"}, {"b": "c"}, {"a": "b", "b": "c"}),
    ({"a": "b"}, {"a": None}, {}),
    ({"a": "b", "b": "c"}, {"a": None}, {"b": "c"}),
    ({"a": ["b"]}, {"a": "c"}, {"a": "c"}),
    ({"a": "c"}, {"a": ["b"]}, {"a": ["b"]}),
    ({"a": {"b": "c"}}, {"a": {"b": "d", "c": None}}, {"a": {"b": "d"}}),
    ({"a": [{"b": "c"}]}, {"a": [1]}, {"a": [1]}),
    (["a", "b"], ["c", "d"], ["c", "d"]),
    ({"a": "b"}, ["c"], ["c"]),
    ({"a": "foo"}, None, None),
    ({"a": "foo"}, "bar", "bar"),
    ({"e": None}, {"a": 1}, {"e": None, "a": 1}),
    ([1, 2], {"a": "b", "c": None}, {"a": "b"}),
    ({}, {"a": {"bb": {"ccc": None}}}, {"a": {"bb": {}}}),
])
def test_merge_patch_rfc7396_examples(target, patch, result):
    assert merge_patch(target, patch) == result


def test_merge_patch_leaves_its_inputs_alone():
    target, patch = {"a": {"b": 1}}, {"a": {"c": 2}}
    merge_patch(target, patch)
    assert target == {"a": {"b": 1}} and patch == {"a": {"c": 2}}


def test_changed_paths():
    assert changed_paths({"a": {"b": 1, "c": 2}}, {"a": {"b": 1, "c": 3}, "d": 4}) == [
        {"path": "a.c", "old": 2, "new": 3}, {"path": "d", "old": None, "new": 4}]
    assert changed_paths({"a": 1}, {"a": 1.0}) == [{"path": "a", "old": 1, "new": 1.0}]


# ---- versions, all or nothing
def test_patch_makes_a_version_with_who_what_when(store):
    v, created = store.patch({"criticality": {"tau_motorized_s": 1.0}}, "alice", expected_version=1)
    assert created and v.version == 2 and store.current is v
    assert store.model.criticality.tau_motorized_s == 1.0
    entry = store.history()[-1]
    assert entry["actor"] == "alice" and entry["kind"] == "patch" and entry["at"] > store.history()[0]["at"]
    assert entry["changes"] == [{"path": "criticality.tau_motorized_s", "old": 2.5, "new": 1.0}]
    assert entry["restart_required"] == [] and entry["at_utc"].endswith("+00:00")


def test_invalid_patch_changes_nothing_and_names_every_field(store):
    before = store.current
    with pytest.raises(InvalidPatch) as err:
        store.patch({"criticality": {"tau_motorized_s": 1.0, "d_min_m": -3, "nope": 1},
                     "pipeline": {"mode": "fast", "sweeps": "5"}}, "bob")
    fields = {e["field"]: e for e in err.value.errors}
    assert set(fields) == {"criticality.d_min_m", "criticality.nope", "pipeline.mode", "pipeline.sweeps"}
    assert "greater than 0" in fields["criticality.d_min_m"]["reason"] and fields["criticality.d_min_m"]["value"] == -3
    assert "not permitted" in fields["criticality.nope"]["reason"]
    assert store.current is before and store.model.criticality.tau_motorized_s == 2.5  # the good value too
    assert len(store.history()) == 1


def test_cross_field_rule_is_refused_with_its_reason(store):
    with pytest.raises(InvalidPatch) as err:
        store.patch({"criticality": {"theta_min_deg": 70.0}}, "bob")
    assert err.value.errors[0]["field"] == "criticality"
    assert "theta_min_deg must not exceed theta_max_deg" in err.value.errors[0]["reason"]


@pytest.mark.parametrize("patch", [[1, 2], "x", 3, True])
def test_a_non_object_patch_replaces_the_document_and_is_refused(store, patch):
    with pytest.raises(InvalidPatch):
        store.patch(patch, "bob")
    assert store.current.version == 1


def test_read_only_values_are_refused(store):
    with pytest.raises(InvalidPatch) as err:
        store.patch({"robot": "other", "control": {"port": 9000}, "criticality": {"d_min_m": 12.0}}, "bob")
    fields = {e["field"]: e["reason"] for e in err.value.errors}
    assert set(fields) == {"robot", "control.port"}
    assert "MMBEV_CONTROL__PORT" in fields["control.port"]
    assert store.current.version == 1


def test_start_only_values_are_accepted_and_flagged(store):
    v, _ = store.patch({"pipeline": {"mode": "sync", "slop_s": 0.05}}, "bob")
    assert v.restart_required == ("pipeline.mode",)  # slop_s is live


def test_null_resets_to_the_default(store):
    store.patch({"criticality": {"d_min_m": 20.0}}, "a")
    v, _ = store.patch({"criticality": {"d_min_m": None}}, "a")
    assert v.model().criticality.d_min_m == 10.0


def test_noop_patch_makes_no_version(store):
    v, created = store.patch({"criticality": {"d_min_m": 10.0}}, "a")
    assert not created and v.version == 1
    v, created = store.patch({}, "a")
    assert not created and len(store.history()) == 1


def test_stale_version_is_refused(store):
    store.patch({"criticality": {"d_min_m": 11.0}}, "a", expected_version=1)
    with pytest.raises(StaleVersion) as err:
        store.patch({"criticality": {"d_min_m": 12.0}}, "b", expected_version=1)
    assert err.value.current == 2 and store.model.criticality.d_min_m == 11.0


def test_rollback_is_a_new_version(store):
    store.patch({"criticality": {"d_min_m": 11.0}}, "a")
    store.patch({"criticality": {"d_min_m": 12.0, "tau_vulnerable_s": 2.0}}, "a")
    v, created = store.rollback(2, "c", expected_version=3)
    assert created and v.version == 4 and v.kind == "rollback" and v.rollback_of == 2
    assert v.model().criticality.d_min_m == 11.0 and v.model().criticality.tau_vulnerable_s == 1.5
    assert store.history()[-1]["rollback_to"] == 2 and [e["version"] for e in store.history()] == [1, 2, 3, 4]
    with pytest.raises(UnknownVersion):
        store.rollback(9, "c")
    with pytest.raises(StaleVersion):
        store.rollback(1, "c", expected_version=3)


def test_history_is_bounded_and_filterable():
    s = ConfigStore(Config(), limit=3)
    for i in range(5):
        s.patch({"criticality": {"d_min_m": 11.0 + i}}, "a")
    assert [e["version"] for e in s.history()] == [4, 5, 6]
    assert [e["version"] for e in s.history(since=4)] == [5, 6]
    assert [e["version"] for e in s.history(limit=1)] == [6]
    with pytest.raises(UnknownVersion):
        s.get(2)


def test_if_match_forms(store):
    store.patch({"criticality": {"d_min_m": 11.0}}, "a")
    assert store.parse_if_match("*") is None
    for header in ("2", '"2"', '"2-abc123"', '"1-abc123", "2-abc123"', 'W/"2-abc123", "2-abc123"'):
        assert store.parse_if_match(header) == 2, header
    assert store.parse_if_match('"1"') == 1  # then patch() says it is stale
    with pytest.raises(StaleVersion):
        store.parse_if_match('"2-otherstore"')  # another store's ETag never matches
    for weak in ('W/"2-abc123"', 'W/"2"', 'W/"1-abc123", W/"2-abc123"'):
        with pytest.raises(StaleVersion):  # If-Match compares strongly (RFC 9110 13.1.1): a weak tag never matches
            store.parse_if_match(weak)
    for bad in ("", "abc", "-1", '"2-a/b"', "1" * 40):
        with pytest.raises(BadPrecondition):
            store.parse_if_match(bad)
    assert store.etag() == '"2-abc123"'


def test_listeners_see_every_commit_in_order(store):
    seen = []
    store.add_listener(lambda v, sid: seen.append((v.version, sid)))
    store.patch({"criticality": {"d_min_m": 11.0}}, "a")
    store.patch({}, "a")
    store.rollback(1, "a")
    assert seen == [(2, "abc123"), (3, "abc123")]


def test_every_numeric_value_has_bounds():
    schema = Config.model_json_schema()

    def walk(node, path):
        if "$ref" in node:
            node = schema["$defs"][node["$ref"].split("/")[-1]]
        for name, prop in node.get("properties", {}).items():
            p = f"{path}{name}"
            if "$ref" in prop:
                walk(prop, p + ".")
            elif prop.get("type") in ("number", "integer") and "enum" not in prop:
                assert {"minimum", "exclusiveMinimum"} & set(prop), f"{p} has no lower bound"
                assert {"maximum", "exclusiveMaximum"} & set(prop), f"{p} has no upper bound"
    walk(schema, "")


def test_schema_flags():
    assert "criticality" in flagged_paths("x-live") and "pipeline.sweeps" in flagged_paths("x-live")
    assert {"robot", "transport", "metrics", "control"} == flagged_paths("readOnly")


# ---- LiveConfig: what the services run
class Feed:
    def __init__(self):
        self.items = []

    def poll(self):
        return self.items.pop(0) if self.items else None


def _announce(version, config, store="s1"):
    return Message("config_update", 1, "", meta={"version": version, "store": store, "config": config})


def test_live_config_takes_live_values_only():
    feed = Feed()
    live = LiveConfig(Config(), feed, "coordinator")
    new = Config().model_dump(mode="json")
    new["criticality"]["tau_motorized_s"] = 1.0
    new["pipeline"]["mode"] = "sync"  # start-only: the running service keeps its own
    new["pipeline"]["slop_s"] = 0.05
    feed.items.append(_announce(2, new))
    before = live.config
    cfg = live.poll()
    assert cfg is not before and before.criticality.tau_motorized_s == 2.5  # swapped, never mutated
    assert cfg.criticality.tau_motorized_s == 1.0 and cfg.pipeline.slop_s == 0.05 and cfg.pipeline.mode == "lockstep"
    assert live.version == 2 and live.status()["applied"] == 1


def test_live_config_rejects_bad_updates_and_keeps_running():
    feed = Feed()
    live = LiveConfig(Config(), feed, "coordinator")
    good = Config().model_dump(mode="json")
    bad = Config().model_dump(mode="json")
    bad["criticality"]["d_min_m"] = -1
    other = Config().model_dump(mode="json")
    other["robot"] = "truck"
    feed.items += [Message("config_update", 1, "", meta={"config": "x"}), _announce(2, bad), _announce(3, other),
                   _announce(5, good), _announce(4, good), _announce(5, good), _announce(1, good, store="s2")]
    cfg = live.poll()
    assert dict(live.rejected) == {"malformed": 1, "invalid": 1, "robot_mismatch": 1, "stale": 1}
    assert cfg == Config() and live.version == 1 and live.store == "s2"  # a new control-plane run is accepted


def test_restore_config_keeps_this_runs_read_only_values():
    announced = Config(criticality={"d_min_m": 15.0}, control={"port": 1234}).model_dump(mode="json")
    startup = Config(control={"port": 9999})
    cfg = restore_config(startup, {"version": 4, "store": "old", "config": announced})
    assert cfg.criticality.d_min_m == 15.0 and cfg.control.port == 9999
    assert restore_config(startup, {"version": 1, "store": None, "config": announced}) is None  # supervisor's
    assert restore_config(startup, None) is None
    bad = dict(announced, criticality={"d_min_m": -1})
    assert restore_config(startup, {"version": 2, "store": "old", "config": bad}) is None
