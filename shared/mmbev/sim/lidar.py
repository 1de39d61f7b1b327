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

HIT_NONE = -2
HIT_GROUND = -1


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
    incidence angle (R,). The boxes are slab-tested all at once: (boxes x rays) broadcasting in box-local frames.
    """
    r = dirs.shape[0]
    t_best = np.full(r, np.inf)
    hit = np.full(r, HIT_NONE, np.int64)
    cos_inc = np.zeros(r)
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = np.where(dirs[:, 2] < -1e-6, -origin[2] / dirs[:, 2], np.inf)
    ground = tg < max_range
    t_best[ground] = tg[ground]
    hit[ground] = HIT_GROUND
    cos_inc[ground] = -dirs[ground, 2]
    if len(yaw):
        # Box-local axes: x along the heading (length l), y across (width w), z up (height h).
        half = np.asarray(size_wlh, float)[:, [1, 0, 2]] / 2
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        o = origin[None, :2] - center[:, :2]
        ox = c[:, 0] * o[:, 0] + s[:, 0] * o[:, 1]
        oy = -s[:, 0] * o[:, 0] + c[:, 0] * o[:, 1]
        oz = origin[2] - center[:, 2]
        dx = c * dirs[None, :, 0] + s * dirs[None, :, 1]
        dy = -s * dirs[None, :, 0] + c * dirs[None, :, 1]
        dz = np.broadcast_to(dirs[None, :, 2], dx.shape)
        tnear = np.full(dx.shape, -np.inf)
        tfar = np.full(dx.shape, np.inf)
        axis = np.zeros(dx.shape, np.int8)
        for k, (oo, dd) in enumerate(((ox, dx), (oy, dy), (oz, dz))):
            h = half[:, k][:, None]
            with np.errstate(divide="ignore", invalid="ignore"):
                inv = 1.0 / dd
                t1 = (-h - oo[:, None]) * inv
                t2 = (h - oo[:, None]) * inv
            lo = np.minimum(t1, t2)
            hi = np.maximum(t1, t2)
            # A ray parallel to a slab hits it only if its origin lies between the slab's planes.
            parallel = np.abs(dd) < 1e-12
            inside = np.abs(oo)[:, None] <= h
            lo = np.where(parallel, np.where(inside, -np.inf, np.inf), lo)
            hi = np.where(parallel, np.where(inside, np.inf, -np.inf), hi)
            better = lo > tnear
            axis = np.where(better, k, axis)
            tnear = np.maximum(tnear, lo)
            tfar = np.minimum(tfar, hi)
        valid = (tnear <= tfar) & (tnear > 0) & (tnear < max_range)
        tnear = np.where(valid, tnear, np.inf)
        best_box = np.argmin(tnear, axis=0)
        t_box = tnear[best_box, np.arange(r)]
        closer = t_box < t_best
        t_best[closer] = t_box[closer]
        hit[closer] = best_box[closer]
        ax = axis[best_box, np.arange(r)]
        comp = np.stack([dx[best_box, np.arange(r)], dy[best_box, np.arange(r)], dz[best_box, np.arange(r)]], 1)
        cos_box = np.abs(comp[np.arange(r), ax])
        cos_inc[closer] = cos_box[closer]
    return t_best, hit, cos_inc


def sector_candidates(origin_xy: np.ndarray, center_xy: np.ndarray, radius: np.ndarray, sector_mid_az: float,
                      sector_half_width: float) -> np.ndarray:
    """Indices of boxes whose bounding circle can meet a sector of azimuths seen from origin_xy (global frame)."""
    d = center_xy - origin_xy
    dist = np.hypot(d[:, 0], d[:, 1])
    ang = np.arctan2(d[:, 1], d[:, 0])
    diff = np.abs(np.arctan2(np.sin(ang - sector_mid_az), np.cos(ang - sector_mid_az)))
    with np.errstate(invalid="ignore"):
        spread = np.arcsin(np.clip(radius / np.maximum(dist, 1e-6), 0, 1))
    near = dist <= radius + 0.5
    reach = dist - radius < MAX_RANGE_M
    return np.nonzero(reach & (near | (diff <= sector_half_width + spread + 1e-3)))[0]
