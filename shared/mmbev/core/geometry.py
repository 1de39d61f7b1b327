"""Rigid-body geometry in nuScenes conventions (pure numpy).

Frames: global (map), ego (x forward, y left, z up, origin on the ground under the rear axle), sensor.
Quaternions are (w, x, y, z), as nuScenes stores them. Box size is (w, l, h) with l along the heading.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def quat_to_rotmat(q) -> np.ndarray:
    w, x, y, z = (float(v) for v in q)
    n = w * w + x * x + y * y + z * z
    s = 2.0 / n
    return np.array([
        [1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w)],
        [s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w)],
        [s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y)],
    ])


def rotmat_to_quat(r: np.ndarray) -> np.ndarray:
    r = np.asarray(r, dtype=float)
    tr = np.trace(r)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    return q if q[0] >= 0 else -q


def yaw_to_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2.0), 0.0, 0.0, np.sin(yaw / 2.0)])


def quat_to_yaw(q) -> float:
    r = quat_to_rotmat(q)
    return float(np.arctan2(r[1, 0], r[0, 0]))


def make_transform(translation, rotation_quat) -> np.ndarray:
    """4x4 matrix mapping child-frame points into the parent frame (nuScenes calibrated_sensor / ego_pose)."""
    t = np.eye(4)
    t[:3, :3] = quat_to_rotmat(rotation_quat)
    t[:3, 3] = np.asarray(translation, dtype=float)
    return t


def invert_transform(t: np.ndarray) -> np.ndarray:
    inv = np.eye(4)
    r = t[:3, :3]
    inv[:3, :3] = r.T
    inv[:3, 3] = -r.T @ t[:3, 3]
    return inv


def transform_points(t: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points."""
    p = np.asarray(points, dtype=float)
    return p @ t[:3, :3].T + t[:3, 3]


def box_corners(center, size_wlh, yaw: float) -> np.ndarray:
    """The 8 corners (8, 3) of a yaw-only box; the first four are the front face (+l/2), as the devkit orders them."""
    w, l, h = size_wlh
    x = np.array([1, 1, 1, 1, -1, -1, -1, -1]) * l / 2
    y = np.array([1, -1, -1, 1, 1, -1, -1, 1]) * w / 2
    z = np.array([1, 1, -1, -1, 1, 1, -1, -1]) * h / 2
    c, s = np.cos(yaw), np.sin(yaw)
    xr = c * x - s * y
    yr = s * x + c * y
    return np.stack([xr, yr, z], axis=1) + np.asarray(center, dtype=float)


def project_to_image(points_cam: np.ndarray, intrinsic: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection of (N, 3) camera-frame points; returns pixel (N, 2) and depth (N,)."""
    p = np.asarray(points_cam, dtype=float)
    depth = p[:, 2]
    uvw = p @ np.asarray(intrinsic, dtype=float).T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[:, :2] / uvw[:, 2:3]
    return uv, depth


def points_in_box(points: np.ndarray, center, size_wlh, yaw: float) -> np.ndarray:
    """Boolean mask of (N, 3) points inside a yaw-only box (same frame)."""
    d = np.asarray(points, dtype=float)[:, :3] - np.asarray(center, dtype=float)
    c, s = np.cos(yaw), np.sin(yaw)
    lx = c * d[:, 0] + s * d[:, 1]
    ly = -s * d[:, 0] + c * d[:, 1]
    w, l, h = size_wlh
    return (np.abs(lx) <= l / 2) & (np.abs(ly) <= w / 2) & (np.abs(d[:, 2]) <= h / 2)


def beyond_range(points: np.ndarray, range_m: float) -> np.ndarray:
    """(N,) bool: points whose x, y lie farther than range_m from the origin (the range-split sweeps' far cut)."""
    xy = np.asarray(points)[:, :2]
    return np.einsum("ij,ij->i", xy, xy) > float(range_m) ** 2


def wrap_angle(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def global_to_ego_motion(centers_global, velocities_global, ego_to_global, ego_velocity_global=None) -> tuple:
    """The one global -> ego move of object motion: centres (N, 3) through the inverse pose, planar velocities
    (N, 2) rotated only (a direction), relative to the ego's own velocity when it is given. Returns (centres in
    the ego frame (N, 3), velocities in the ego frame (N, 2))."""
    pose = np.asarray(ego_to_global, dtype=float)
    rot = pose[:3, :3]
    c = np.asarray(centers_global, dtype=float).reshape(-1, 3)
    v = np.asarray(velocities_global, dtype=float).reshape(-1, 2)
    if ego_velocity_global is not None:
        v = v - np.asarray(ego_velocity_global, dtype=float).reshape(-1)[:2]
    return (c - pose[:3, 3]) @ rot, (np.column_stack([v, np.zeros(len(v))]) @ rot)[:, :2]


def boxes_to_global(boxes: list, t, q) -> list:
    """Box3D in the ego frame at pose (t, q) -> the same boxes in the global frame (centre, yaw and the planar
    velocity rotated; a NaN velocity stays NaN). The one ego -> global move of detections (fusion head, lane)."""
    from dataclasses import replace
    pose = make_transform(t, q)
    yaw0 = quat_to_yaw(q)
    rot2 = pose[:2, :2]
    return [replace(b, center=pose[:3, :3] @ np.asarray(b.center) + pose[:3, 3],
                    yaw=float(wrap_angle(b.yaw + yaw0)),
                    velocity=rot2 @ np.asarray(b.velocity, float)[:2]) for b in boxes]


@dataclass(frozen=True)
class BevGrid:
    """A square BEV grid centred on the ego: cells of cell_m over [-range_m, range_m) in x and y (ego frame)."""
    cell_m: float = 0.5
    range_m: float = 50.0  # the grid covers [-range, range) in x and y, ego frame

    @property
    def size(self) -> int:
        return int(round(2 * self.range_m / self.cell_m))

    def cell_centers(self) -> tuple[np.ndarray, np.ndarray]:
        c = -self.range_m + (np.arange(self.size) + 0.5) * self.cell_m
        return np.meshgrid(c, c, indexing="ij")  # [ix, iy] -> x, y

    def to_cell(self, xy: np.ndarray) -> np.ndarray:
        return np.floor((np.asarray(xy) + self.range_m) / self.cell_m).astype(np.int64)
