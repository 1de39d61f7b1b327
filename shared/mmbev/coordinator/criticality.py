"""Which objects are mandatory this frame: geometry-critical (braking cone) or safety-critical (short TTC).

DESIGN section 1. Everything is vectorised over N objects; every threshold comes from
`mmbev.config.schema.CriticalityConfig`. Positions and velocities are in the ego frame (x forward, y left), BEV only:
a (N, 3) array is accepted and its z column ignored, because the cone and the TTC are planar.

- geometry-critical: x >= 0, ||p|| <= d_max(v) = max(d_min, v^2 / 2 a_brake) and |atan(y/x)| <= theta(v),
  theta piecewise-linear in the ego speed v: theta_max at or below speed_low, theta_min at or above speed_high.
- safety-critical: TTC <= tau of the object's class group (vulnerable / motorized); static classes never are.
  With v_rel the object's velocity relative to the ego, t* = -(p . v_rel) / ||v_rel||^2 is the time of closest
  approach; TTC = t* when t* > 0 and the miss distance ||p + t* v_rel|| <= R_coll, else infinity.
- mandatory = geometry-critical or safety-critical.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from mmbev.core.classes import CLASSES, MOTORIZED, STATIC, VULNERABLE
from mmbev.config.schema import CriticalityConfig

# The criticality buckets every report and metric counts in (DESIGN section 1).
BUCKETS: tuple[str, ...] = ("all", "geometry_critical", "safety_critical", "mandatory", "optional")


@dataclass(frozen=True)
class Criticality:
    """Per-object criticality flags (all arrays of length N)."""
    geometry_critical: np.ndarray  # bool
    safety_critical: np.ndarray  # bool
    ttc_s: np.ndarray  # float, inf when there is no collision course

    @property
    def mandatory(self) -> np.ndarray:
        return self.geometry_critical | self.safety_critical

    @property
    def optional(self) -> np.ndarray:
        return ~self.mandatory

    def __len__(self) -> int:
        return int(self.geometry_critical.shape[0])


def _check_speed(ego_speed_mps: float) -> float:
    speed = float(ego_speed_mps)
    if not np.isfinite(speed) or speed < 0:
        raise ValueError(f"ego speed must be a finite non-negative number (m/s), got {ego_speed_mps!r}")
    return speed


def _planar(name: str, values, n: int | None = None) -> np.ndarray:
    """(N, 2) float array from (N, 2) or (N, 3) input; refuses other shapes and non-finite values."""
    arr = np.asarray(values, dtype=float)
    if arr.ndim == 1 and arr.shape[0] == 0:
        arr = arr.reshape(0, 2)
    if arr.ndim != 2 or arr.shape[1] not in (2, 3):
        raise ValueError(f"{name} must have shape (N, 2) or (N, 3), got {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise ValueError(f"{name} has {arr.shape[0]} rows, expected {n}")
    arr = arr[:, :2]
    if not np.all(np.isfinite(arr)):
        bad = np.flatnonzero(~np.all(np.isfinite(arr), axis=1))
        raise ValueError(f"{name} has non-finite values at rows {bad[:10].tolist()}")
    return arr


def braking_range_m(ego_speed_mps: float, cfg: CriticalityConfig) -> float:
    """d_max(v) = max(d_min, v^2 / (2 a_brake)): the cone reaches at least the stopping distance."""
    v = _check_speed(ego_speed_mps)
    return max(cfg.d_min_m, v * v / (2.0 * cfg.a_brake_mps2))


def cone_half_angle_rad(ego_speed_mps: float, cfg: CriticalityConfig) -> float:
    """theta(v): wide when slow (theta_max at <= speed_low), narrow when fast (theta_min at >= speed_high)."""
    v = _check_speed(ego_speed_mps)
    deg = np.interp(v, [cfg.speed_low_mps, cfg.speed_high_mps], [cfg.theta_max_deg, cfg.theta_min_deg])
    return float(np.deg2rad(deg))


def geometry_critical(positions, ego_speed_mps: float, cfg: CriticalityConfig) -> np.ndarray:
    """Bool (N,): object centre inside the forward braking cone."""
    p = _planar("positions", positions)
    x, y = p[:, 0], p[:, 1]
    # For x >= 0, atan2(|y|, x) equals |atan(y/x)| and stays defined at x = 0.
    bearing = np.arctan2(np.abs(y), x)
    in_range = np.hypot(x, y) <= braking_range_m(ego_speed_mps, cfg)
    return (x >= 0) & in_range & (bearing <= cone_half_angle_rad(ego_speed_mps, cfg))


def time_to_collision(positions, relative_velocities, collision_radius_m: float) -> np.ndarray:
    """Float (N,): TTC in seconds under constant relative velocity, inf when the closest approach is in the
    past, never comes within collision_radius_m, or there is no relative motion."""
    if not np.isfinite(collision_radius_m) or collision_radius_m <= 0:
        raise ValueError(f"collision radius must be positive, got {collision_radius_m!r}")
    p = _planar("positions", positions)
    v = _planar("relative_velocities", relative_velocities, n=p.shape[0])
    speed_sq = np.einsum("ij,ij->i", v, v)
    moving = speed_sq > 0
    t_star = np.full(p.shape[0], -np.inf)
    t_star[moving] = -np.einsum("ij,ij->i", p[moving], v[moving]) / speed_sq[moving]
    closest = p + np.where(np.isfinite(t_star), t_star, 0.0)[:, None] * v
    miss = np.hypot(closest[:, 0], closest[:, 1])
    hits = (t_star > 0) & (miss <= collision_radius_m)
    return np.where(hits, t_star, np.inf)


def ttc_thresholds_s(class_names: Sequence[str], cfg: CriticalityConfig) -> np.ndarray:
    """Float (N,): the TTC threshold of each object's class group; NaN for static classes (never safety-critical,
    since every comparison with NaN is false)."""
    out = np.empty(len(class_names), dtype=float)
    for i, name in enumerate(class_names):
        if name in VULNERABLE:
            out[i] = cfg.tau_vulnerable_s
        elif name in MOTORIZED:
            out[i] = cfg.tau_motorized_s
        elif name in STATIC:
            out[i] = np.nan
        else:
            raise ValueError(f"unknown class {name!r} at index {i}; expected one of {list(CLASSES)}")
    return out


def safety_critical(positions, relative_velocities, class_names: Sequence[str],
                    cfg: CriticalityConfig) -> tuple[np.ndarray, np.ndarray]:
    """(bool (N,), ttc (N,)): TTC at or under the class threshold."""
    ttc = time_to_collision(positions, relative_velocities, cfg.collision_radius_m)
    if len(class_names) != ttc.shape[0]:
        raise ValueError(f"{len(class_names)} class names for {ttc.shape[0]} objects")
    tau = ttc_thresholds_s(class_names, cfg)
    with np.errstate(invalid="ignore"):
        critical = ttc <= tau
    return critical, ttc


def classify(positions, relative_velocities, class_names: Sequence[str], ego_speed_mps: float,
             cfg: CriticalityConfig) -> Criticality:
    """Geometry- and safety-criticality of N objects (ego frame) for an ego moving at ego_speed_mps."""
    geometry = geometry_critical(positions, ego_speed_mps, cfg)
    safety, ttc = safety_critical(positions, relative_velocities, class_names, cfg)
    return Criticality(geometry_critical=geometry, safety_critical=safety, ttc_s=ttc)


def mandatory_fractions(class_names: Sequence[str], mandatory: np.ndarray) -> dict:
    """{"overall": {...}, "per_class": {class: {...}}} with counts and the mandatory fraction (None when a class
    has no objects). Classes follow the project order."""
    names = np.asarray(list(class_names), dtype=object)
    flags = np.asarray(mandatory, dtype=bool)
    if names.shape[0] != flags.shape[0]:
        raise ValueError(f"{names.shape[0]} class names for {flags.shape[0]} flags")

    def entry(mask: np.ndarray) -> dict:
        total = int(mask.sum())
        count = int((flags & mask).sum())
        return {"objects": total, "mandatory": count, "fraction": (count / total) if total else None}

    per_class = {name: entry(names == name) for name in CLASSES if np.any(names == name)}
    return {"overall": entry(np.ones(flags.shape[0], dtype=bool)), "per_class": per_class}
