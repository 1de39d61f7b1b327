"""The config schema is the single source: the shipped YAML is complete and valid, env overrides work,
and an invalid value is refused with its field and reason."""
import pytest
import yaml

from mmbev.config import DEFAULT_CONFIG, Config, ConfigError, env_overrides, load_config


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
    assert cfg.pipeline.mode == "async" and cfg.pipeline.roi and cfg.pipeline.adaptive
    assert cfg.pipeline.lowres == "adaptive" and cfg.lane.enabled
    assert load_config(environ={}, profile="mmbev").model_dump() == cfg.model_dump()
    with pytest.raises(ConfigError, match="unknown profile"):
        load_config(environ={}, profile="nope")
