"""A 32-beam spinning LiDAR like nuScenes' Velodyne HDL-32E, ray-cast against the ground plane and oriented boxes.

Beams: 32 elevations evenly from +10.67 deg (ring 31) down to -30.67 deg (ring 0, as nuScenes numbers its rings),
1085 azimuth steps a revolution, 20 Hz. The head spins clockwise seen from above, starting at the sensor's -x axis
(the ego's left, where nuScenes' sweeps start and end). The revolution is cast in azimuth sectors, each at its own
time with the ego and the actors where they are at that time (the rolling "shutter" of a spinning LiDAR); points
are then expressed in the sensor frame at the sweep's stamp (its end), i.e. ego-motion compensated as nuScenes
stores them, while moving objects keep the smear of their own motion.
"""
from __future__ import annotations

import numpy as np

from mmbev.sim import kernels

N_RINGS = 32
N_AZIMUTH = 1085
ELEVATION_TOP_DEG = 10.67
ELEVATION_BOTTOM_DEG = -30.67
MAX_RANGE_M = 100.0
MIN_RANGE_M = 1.0
RANGE_NOISE_STD_M = 0.012
RANGE_NOISE_CLIP_M = 0.03  # truncated at 2.5 sigma so a return never lands deep inside or far off its surface
GEOMETRY_INSET_M = 0.04  # solids are cast this much smaller than their annotated box (boxes are drawn snug)
BASE_DROPOUT = 0.015
# Per-beam ray drop, drawn once per world (a real unit's 32 lasers differ): every beam loses up to RING_DROP_MAX of
# its returns, and each beam is a weak one with probability WEAK_BEAM_P, losing WEAK_BEAM_DROP more.
RING_DROP_MAX = 0.04
WEAK_BEAM_P = 0.1
WEAK_BEAM_DROP = (0.1, 0.3)
# Return intensity gain (kernels.emit_points): lognormal around 1, and a share of the returns off upright surfaces
# retro-reflective (plates, signs, lamps: RETRO_GAIN x brighter), as in a real sweep's long bright tail.
INTENSITY_GAIN_SIGMA = 0.75
RETRO_P = 0.015
RETRO_GAIN = (3.0, 8.0)
# What a real sweep sees of an actor is less than its annotation box: a pedestrian's body is narrower than the box
# drawn around its swinging limbs, a cone tapers, cars have glass and dark paint that return nothing. Per class
# (mmbev.sim.layout.KIND_OF_CLASS kinds): the footprint scale the LiDAR casts (width, length; height kept) and the
# range each actor's return probability is drawn from (once per actor). Matched to the real nuScenes keyframe:
# pedestrians at 12-18 m show 7-14 returns there against ~50 from a full box.
BODY_SCALE = {8: (0.55, 0.55), 9: (0.65, 0.65), 6: (0.8, 1.0), 7: (0.7, 1.0)}
RETURN_PROB = {0: (0.6, 1.0), 1: (0.7, 1.0), 2: (0.7, 1.0), 3: (0.7, 1.0), 4: (0.75, 1.0), 5: (0.6, 1.0),
               6: (0.5, 0.9), 7: (0.45, 0.9), 8: (0.35, 0.85), 9: (0.6, 1.0)}
GROUND_GAIN = 3.2  # road and grass return brighter than their camera-side reflectivity says (real ground: ~11)

HIT_NONE = kernels.HIT_NONE
HIT_GROUND = kernels.HIT_GROUND


def ring_drop_rates(rng) -> np.ndarray:
    """(N_RINGS,) extra drop probability of each beam of one unit (RING_DROP_MAX, WEAK_BEAM_*)."""
    rates = rng.uniform(0.0, RING_DROP_MAX, N_RINGS)
    weak = rng.random(N_RINGS) < WEAK_BEAM_P
    rates[weak] += rng.uniform(*WEAK_BEAM_DROP, int(weak.sum()))
    return rates


def intensity_gain(rng, upright: np.ndarray) -> np.ndarray:
    """Per-return intensity gains (N,) for returns off upright surfaces (`upright`, bool (N,)) or the ground."""
    gain = rng.lognormal(0.0, INTENSITY_GAIN_SIGMA, len(upright))
    gain[~upright] *= GROUND_GAIN
    retro = upright & (rng.random(len(upright)) < RETRO_P)
    gain[retro] *= rng.uniform(*RETRO_GAIN, int(retro.sum()))
    return gain


def body_scale(kinds) -> np.ndarray:
    """(N, 3) factors on each actor's (w, l, h) as the LiDAR casts it (BODY_SCALE; 1 for other kinds)."""
    out = np.ones((len(kinds), 3))
    for i, k in enumerate(kinds):
        if int(k) in BODY_SCALE:
            out[i, :2] = BODY_SCALE[int(k)]
    return out


def return_probabilities(rng, kinds) -> np.ndarray:
    """(N,) the probability that a ray hitting each actor returns (RETURN_PROB by kind; 1 for other kinds)."""
    out = np.ones(len(kinds))
    for i, k in enumerate(kinds):
        if int(k) in RETURN_PROB:
            out[i] = rng.uniform(*RETURN_PROB[int(k)])
    return out


def beam_directions() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit directions (N_AZIMUTH, N_RINGS, 3) in the sensor frame in firing order, azimuths (N_AZIMUTH,), rings."""
    elev = np.radians(np.linspace(ELEVATION_BOTTOM_DEG, ELEVATION_TOP_DEG, N_RINGS))
    az = np.pi - 2 * np.pi * np.arange(N_AZIMUTH) / N_AZIMUTH  # clockwise from sensor -x
    ce, se = np.cos(elev), np.sin(elev)
    d = np.stack([np.cos(az)[:, None] * ce[None, :], np.sin(az)[:, None] * ce[None, :],
                  np.broadcast_to(se[None, :], (N_AZIMUTH, N_RINGS))], axis=-1)
    return d, az, np.arange(N_RINGS)


def cast_rays(origin: np.ndarray, dirs: np.ndarray, center: np.ndarray, size_wlh: np.ndarray, yaw: np.ndarray,
              max_range: float = MAX_RANGE_M):
    """Nearest hit of rays (R, 3) from one origin against the ground (z = 0) and yaw-only boxes.

    Returns range (R,) (inf on no hit), hit id (R,) (box index, HIT_GROUND or HIT_NONE) and the cosine of the
    incidence angle (R,). The slab test runs compiled (kernels.cast_rays), skipping boxes whose bounding sphere
    the ray misses.
    """
    size = np.asarray(size_wlh, float).reshape(-1, 3)
    yaw = np.asarray(yaw, float).reshape(-1)
    half = np.ascontiguousarray(size[:, [1, 0, 2]] / 2)
    return kernels.cast_rays(np.asarray(origin, float), np.ascontiguousarray(dirs, dtype=float),
                             np.ascontiguousarray(np.asarray(center, float).reshape(-1, 3)), half, np.cos(yaw),
                             np.sin(yaw), float(max_range))


def count_points_in_boxes(points: np.ndarray, center: np.ndarray, size_wlh: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """How many of the points (N, >=3) lie in each yaw-only box (B,): geometry.points_in_box's rule, compiled."""
    size = np.asarray(size_wlh, float).reshape(-1, 3)
    yaw = np.asarray(yaw, float).reshape(-1)
    return kernels.count_points_in_boxes(np.ascontiguousarray(points[:, :3], dtype=float),
                                         np.ascontiguousarray(np.asarray(center, float).reshape(-1, 3)),
                                         np.ascontiguousarray(size[:, [1, 0, 2]] / 2), np.cos(yaw), np.sin(yaw))
