"""The fast LiDAR proposer: ground removal, a BEV occupancy grid, connected components, one box per cluster.

It is the detector until the learned model exists and stays as the fast proposer and LiDAR-only fallback.
Pure numpy / scipy / OpenCV; input and output in the ego frame (x forward, y left, z up, ground near z = 0).
"""
from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

from mmbev.core.classes import CLASSES, MEAN_SIZE_WLH
from mmbev.config.schema import ProposerConfig
from mmbev.core.sensors import Box3D


_SIZE_TABLE = np.log(np.array([MEAN_SIZE_WLH[c] for c in CLASSES]))


def classify_by_size(w: float, l: float, h: float) -> tuple[int, float]:
    """Nearest class in log-size space; returns (class index, similarity 0..1)."""
    s = np.log(np.maximum([w, l, h], 0.05))
    d = np.linalg.norm(_SIZE_TABLE - s, axis=1)
    k = int(np.argmin(d))
    return k, float(np.exp(-d[k]))


def propose(points_ego: np.ndarray, params: ProposerConfig, range_m: float) -> list[Box3D]:
    """Boxes (ego frame) for the clusters of above-ground points within the square window of half-width range_m.
    `points_ego` is (N, >=3); NaN rows are ignored."""
    p = np.asarray(points_ego, dtype=np.float32)
    if p.ndim != 2 or p.shape[1] < 3:
        raise ValueError(f"points must be (N, >=3), got {p.shape}")
    keep = np.isfinite(p[:, :3]).all(axis=1)
    keep &= (p[:, 2] > params.ground_z_m) & (p[:, 2] < params.max_z_m)
    keep &= (np.abs(p[:, 0]) < range_m) & (np.abs(p[:, 1]) < range_m)
    p = p[keep]
    if len(p) == 0:
        return []
    n = int(np.ceil(2 * range_m / params.cell_m))
    ix = ((p[:, 0] + range_m) / params.cell_m).astype(np.int64).clip(0, n - 1)
    iy = ((p[:, 1] + range_m) / params.cell_m).astype(np.int64).clip(0, n - 1)
    occ = np.zeros((n, n), dtype=bool)
    occ[ix, iy] = True
    if params.dilate_cells:
        occ = ndimage.binary_dilation(occ, iterations=params.dilate_cells)
    labels, count = ndimage.label(occ, structure=np.ones((3, 3), dtype=bool))
    point_label = labels[ix, iy]
    order = np.argsort(point_label, kind="stable")
    sorted_labels = point_label[order]
    bounds = np.searchsorted(sorted_labels, np.arange(1, count + 2))
    boxes: list[Box3D] = []
    for k in range(count):
        idx = order[bounds[k]:bounds[k + 1]]
        if len(idx) < params.min_points:
            continue
        cluster = p[idx]
        (cx, cy), (a, b), angle = cv2.minAreaRect(cluster[:, :2].astype(np.float32))
        length, width = (a, b) if a >= b else (b, a)
        if length > params.max_footprint_m:
            continue
        yaw = np.deg2rad(angle if a >= b else angle + 90.0)
        yaw = float((yaw + np.pi / 2) % np.pi - np.pi / 2)  # heading is ambiguous by pi for a point cluster
        z_top = float(cluster[:, 2].max())
        height = max(z_top, 0.3)  # objects stand on the ground; the ground band was cut away
        width, length = max(width, 0.3), max(length, 0.3)
        cls, similarity = classify_by_size(width, length, height)
        score = float(similarity * (1.0 - np.exp(-len(idx) / 20.0)))
        boxes.append(Box3D(
            class_name=CLASSES[cls],
            center=np.array([cx, cy, height / 2.0]),
            size_wlh=np.array([width, length, height]),
            yaw=yaw,
            velocity=np.array([np.nan, np.nan]),
            num_lidar_pts=int(len(idx)),
            score=score,
        ))
    return boxes
