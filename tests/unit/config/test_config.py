"""The config schema is the single source: the shipped YAML is complete and valid, env overrides work,
and an invalid value is refused with its field and reason."""
import pytest
import yaml

from mmbev.config.schema import DEFAULT_CONFIG, Config, ConfigError, env_overrides, load_config


def _keys(d, prefix=""):
    out = set()
    for k, v in d.items():
        out.add(prefix + k)
        if isinstance(v, dict):
            out |= _keys(v, prefix + k + ".")
    return out


def test_default_yaml_names_every_schema_key():
    shipped = yaml.safe_load(DEFAULT_CONFIG.read_text())
    assert _keys(shipped) == _keys(Config().model_dump())
    load_config(environ={})  # validates


def test_env_override_nested_and_typed():
    cfg = load_config(environ={"MMBEV_CRITICALITY__D_MIN_M": "12.5", "MMBEV_ROBOT": "truck7", "OTHER": "x"})
    assert cfg.criticality.d_min_m == 12.5
    assert cfg.robot == "truck7"


def test_env_overrides_parse_yaml_scalars():
    assert env_overrides({"MMBEV_SIM__IMAGE_WIDTH": "800"}) == {"sim": {"image_width": 800}}


@pytest.mark.parametrize("env,field", [
    ({"MMBEV_CRITICALITY__D_MIN_M": "-1"}, "criticality.d_min_m"),
    ({"MMBEV_SIM__CAMERA_DROPOUT": "1.5"}, "sim.camera_dropout"),
    ({"MMBEV_CRITICALITY__NOT_A_KEY": "1"}, "criticality.not_a_key"),
    ({"MMBEV_CRITICALITY__THETA_MIN_DEG": "80"}, "criticality"),
])
def test_invalid_value_names_the_field(env, field):
    with pytest.raises(ConfigError) as e:
        load_config(environ=env)
    assert field in str(e.value)


def test_unreadable_config_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("criticality: [1, 2")
    with pytest.raises(ConfigError, match="cannot read config"):
        load_config(bad, environ={})
    with pytest.raises(ConfigError, match="cannot read config"):
        load_config(tmp_path / "missing.yaml", environ={})


def test_tool_variables_are_not_config():
    cfg = load_config(environ={"MMBEV_ZENOH_CONNECT": "tcp/127.0.0.1:1", "MMBEV_PROFILE": "dense"})
    assert cfg.robot == "ego"


def test_profile_merges_over_default():
    cfg = load_config(environ={}, profile="dense")
    assert cfg.pipeline.mode == "lockstep" and cfg.pipeline.sweeps == 10
    assert not cfg.pipeline.roi and not cfg.lane.enabled  # the baseline: no MM-BEV mechanism


def test_the_default_config_runs_mmbev():
    """The main job runs the product: the MM-BEV mechanisms are on without a profile, and the mmbev profile
    changes nothing the default does not already do."""
    cfg = load_config(environ={})
    assert cfg.pipeline.mode == "lockstep" and cfg.pipeline.roi and cfg.pipeline.adaptive
    assert cfg.pipeline.lowres == "adaptive" and cfg.lane.enabled
    assert load_config(environ={}, profile="mmbev").model_dump() == cfg.model_dump()
    with pytest.raises(ConfigError, match="unknown profile"):
        load_config(environ={}, profile="nope")


# ---------------------------------------------------------------- one source per parameter
def test_default_yaml_and_the_readme_table_are_what_the_schema_renders():
    """CI fails when configs/default.yaml or the README's configuration table is edited by hand (or the schema
    changed without `mmbev config --write`)."""
    from mmbev.commands.config import drift
    assert drift() == []
    assert yaml.safe_load(DEFAULT_CONFIG.read_text()) == Config().model_dump()


def test_a_hand_edited_default_or_table_is_drift(tmp_path):
    from mmbev.commands.config import README, drift
    y, r = tmp_path / "default.yaml", tmp_path / "README.md"
    y.write_text(DEFAULT_CONFIG.read_text().replace("tau_motorized_s: 2.5", "tau_motorized_s: 3.0"))
    r.write_text(README.read_text())
    assert [p for p in drift(r, y) if "default.yaml" in p]
    y.write_text(DEFAULT_CONFIG.read_text())
    r.write_text(README.read_text().replace("| `criticality.tau_motorized_s` | `2.5` |",
                                            "| `criticality.tau_motorized_s` | `3.0` |"))
    assert [p for p in drift(r, y) if "README" in p]


def test_every_key_has_a_description_and_the_table_lists_every_key():
    from mmbev.commands.config import fields, render_markdown
    rows = list(fields())
    assert [k for k, *_, desc in rows if not desc] == []
    table = render_markdown()
    assert all(f"| `{k}` |" in table for k, *_ in rows)
    live = {k for k, _, _, is_live, _, _ in rows if is_live}
    assert {"criticality.tau_motorized_s", "pipeline.sweeps", "pipeline.camera_deadline_s"} <= live


def test_the_package_has_no_import_circle():
    """Module-level and function-level imports inside mmbev form no cycle (the schema used to import the
    algorithms it configured, which import the schema)."""
    import ast
    from pathlib import Path
    import mmbev
    root = Path(mmbev.__file__).parent
    mods = {}
    for f in root.rglob("*.py"):
        parts = f.relative_to(root.parent).with_suffix("").parts
        mods[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f

    def targets(cur, node):
        pkg = cur if mods[cur].name == "__init__.py" else cur.rsplit(".", 1)[0]
        if isinstance(node, ast.ImportFrom):
            base = pkg
            for _ in range(max(node.level - 1, 0)):
                base = base.rsplit(".", 1)[0]
            mod = (f"{base}.{node.module}" if node.module else base) if node.level else (node.module or "")
            names = [mod] + [f"{mod}.{a.name}" for a in node.names]
        else:
            names = [a.name for a in node.names]
        return {t for t in names if t in mods and t != cur and not cur.startswith(t + ".")}
    graph = {m: set() for m in mods}
    for m, f in mods.items():
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                graph[m] |= targets(m, node)
    state, cycles = {}, []

    def visit(m, path):
        state[m] = "open"
        for t in sorted(graph[m]):
            if state.get(t) == "open":
                cycles.append(path[path.index(t):] + [t])
            elif t not in state:
                visit(t, path + [t])
        state[m] = "done"
    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert cycles == []


def test_algorithms_take_the_schema_sections_and_have_no_defaults_of_their_own():
    import inspect
    from mmbev.coordinator import planner
    from mmbev.stages.lidar import proposer
    from mmbev.coordinator import roi
    from mmbev.config.schema import KeyframeConfig, PlannerConfig, ProposerConfig, RoiConfig, SyncGroupConfig
    for fn, section in ((roi.select_rois, RoiConfig), (planner.slop_window_s, SyncGroupConfig),
                        (planner.KeyframeScheduler, KeyframeConfig), (planner.BudgetPlanner, PlannerConfig),
                        (planner.LatencyModel, PlannerConfig), (proposer.propose, ProposerConfig)):
        params = inspect.signature(fn).parameters
        p = next(p for p in params.values() if p.annotation in (section.__name__, section))
        assert p.default is inspect.Parameter.empty, f"{fn.__name__}({p.name}) has a default of its own"
    for module in (planner, roi, proposer):
        assert not [n for n in dir(module) if n.endswith("Params")], module.__name__
