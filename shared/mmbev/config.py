"""The one configuration schema (pydantic). YAML file first, then environment overrides.

Every section and key can be overridden as MMBEV_<SECTION>__<KEY>=value (e.g. MMBEV_CRITICALITY__D_MIN_M=12).
Every numeric value carries its bounds, so an out-of-range value is refused with the field and the reason.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping, Optional, Union

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from .sensors import CONFIG_DIR

DEFAULT_CONFIG = CONFIG_DIR / "default.yaml"
ENV_PREFIX = "MMBEV_"


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class CriticalityConfig(_Section):
    """Geometry-critical braking cone and safety-critical TTC thresholds (DESIGN section 1)."""
    d_min_m: float = Field(10.0, gt=0, le=200, description="Minimum braking-cone range (m)")
    a_brake_mps2: float = Field(6.0, gt=0, le=15, description="Assumed braking deceleration for d_max = v^2/2a (m/s^2)")
    theta_max_deg: float = Field(60.0, gt=0, le=90, description="Cone half-angle at or below speed_low (deg)")
    theta_min_deg: float = Field(15.0, gt=0, le=90, description="Cone half-angle at or above speed_high (deg)")
    speed_low_mps: float = Field(2.0, ge=0, le=60, description="Speed at which the cone is widest (m/s)")
    speed_high_mps: float = Field(20.0, gt=0, le=80, description="Speed at which the cone is narrowest (m/s)")
    tau_vulnerable_s: float = Field(1.5, ge=0, le=20, description="TTC threshold, pedestrians and cycles (s)")
    tau_motorized_s: float = Field(2.5, ge=0, le=20, description="TTC threshold, motorized classes (s)")
    collision_radius_m: float = Field(2.5, gt=0, le=20, description="R_coll: closest approach that counts as a collision (m)")

    @model_validator(mode="after")
    def _ordered(self):
        if self.theta_min_deg > self.theta_max_deg:
            raise ValueError("theta_min_deg must not exceed theta_max_deg")
        if self.speed_low_mps >= self.speed_high_mps:
            raise ValueError("speed_low_mps must be below speed_high_mps")
        return self


class EvalConfig(_Section):
    match_distance_m: float = Field(2.0, gt=0, le=10, description="Centre distance for a recall match (m)")
    max_range_m: float = Field(50.0, gt=0, le=200, description="Boxes beyond this BEV range are not scored by bucketed recall (m)")


class SimConfig(_Section):
    """Sensor timing of the synthetic world; the scene content lives in configs/scenarios/*.yaml."""
    lidar_hz: float = Field(20.0, gt=0, le=50)
    camera_hz: float = Field(12.0, gt=0, le=60)
    ego_hz: float = Field(50.0, ge=50, le=500, description="Ego / CAN rate (Hz)")
    keyframe_hz: float = Field(2.0, gt=0, le=20, description="nuScenes sample (keyframe) rate (Hz)")
    clock_jitter_ms: float = Field(0.5, ge=0, le=20, description="Std of sensor-stamp jitter (ms)")
    camera_dropout: float = Field(0.0, ge=0, lt=1, description="Probability a camera frame is lost")
    lidar_dropout: float = Field(0.0, ge=0, lt=1, description="Probability a LiDAR sweep is lost")
    image_width: int = Field(1600, ge=64, le=4096)
    image_height: int = Field(900, ge=64, le=4096)
    cache_dir: str = Field(".cache/mmbev", description="Where the live source keeps rendered exports")


class Config(_Section):
    robot: str = Field("ego", pattern=r"^[A-Za-z0-9_\-]+$", description="Robot id in key expressions mmbev/<robot>/...")
    criticality: CriticalityConfig = CriticalityConfig()
    eval: EvalConfig = EvalConfig()
    sim: SimConfig = SimConfig()


class ConfigError(ValueError):
    """An invalid configuration value, with the offending field and why."""


def _coerce(text: str) -> Any:
    return yaml.safe_load(text) if text.strip() else text


def env_overrides(environ: Mapping[str, str]) -> dict:
    """MMBEV_<SECTION>__<KEY>=value -> nested dict (values parsed as YAML scalars)."""
    out: dict = {}
    for name, value in environ.items():
        if not name.startswith(ENV_PREFIX):
            continue
        path = [p.lower() for p in name[len(ENV_PREFIX):].split("__") if p]
        if not path:
            continue
        node = out
        for p in path[:-1]:
            node = node.setdefault(p, {})
        node[path[-1]] = _coerce(value)
    return out


def deep_merge(base: dict, patch: Mapping) -> dict:
    merged = dict(base)
    for k, v in patch.items():
        if isinstance(v, Mapping) and isinstance(merged.get(k), Mapping):
            merged[k] = deep_merge(merged[k], v)
        else:
            merged[k] = v
    return merged


def load_config(path: Union[str, Path, None] = None, environ: Optional[Mapping[str, str]] = None,
                overrides: Optional[Mapping] = None) -> Config:
    """Load YAML (default configs/default.yaml), apply env overrides, validate. Raises ConfigError."""
    p = Path(path) if path else DEFAULT_CONFIG
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except (OSError, yaml.YAMLError) as e:
        raise ConfigError(f"cannot read config {p}: {e}") from e
    if not isinstance(data, dict):
        raise ConfigError(f"config {p} must be a mapping, got {type(data).__name__}")
    data = deep_merge(data, env_overrides(os.environ if environ is None else environ))
    if overrides:
        data = deep_merge(data, overrides)
    try:
        return Config.model_validate(data)
    except ValidationError as e:
        raise ConfigError(format_validation_error(e)) from e


def format_validation_error(e: ValidationError) -> str:
    parts = []
    for err in e.errors():
        loc = ".".join(str(x) for x in err["loc"]) or "<root>"
        parts.append(f"{loc}: {err['msg']} (got {err.get('input')!r})")
    return "invalid config: " + "; ".join(parts)
