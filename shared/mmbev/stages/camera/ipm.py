"""Classical camera BEV features by inverse perspective mapping (IPM) onto the ground plane.

Until the learned view transform exists, this is the camera branch: every BEV cell on the ground (z = 0 in the ego
frame) is projected into each camera with the real calibration and the image is sampled there (cv2.remap), giving
per-cell intensity, gradient energy and a coverage mask. These are real image measurements in BEV, not stand-ins;
the fusion head uses the gradient energy in a box's footprint as camera evidence for that box.
Pure numpy / OpenCV.
"""
from __future__ import annotations

import cv2
import numpy as np

from mmbev.core.geometry import BevGrid, project_to_image, transform_points
from mmbev.core.sensors import Rig

FEATURES = ("intensity", "gradient", "coverage")


class IpmEncoder:
    """Per-camera remap tables from the BEV grid into a `scale`-downsampled image."""

    def __init__(self, rig: Rig, grid: BevGrid = BevGrid(), scale: float = 0.25, max_range_m: float = 45.0):
        self.rig, self.grid, self.scale = rig, grid, scale
        x, y = grid.cell_centers()
        ground = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
        near = np.hypot(x, y).ravel() <= max_range_m
        self.maps: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for ch in rig.cameras:
            cam = rig[ch]
            pc = transform_points(cam.ego_to_sensor, ground)
            uv, depth = project_to_image(pc, cam.intrinsic)
            w, h = cam.width * scale, cam.height * scale
            u, v = uv[:, 0] * scale, uv[:, 1] * scale
            ok = near & (depth > 1.0) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
            mx = np.where(ok, u, -1).astype(np.float32).reshape(x.shape)
            my = np.where(ok, v, -1).astype(np.float32).reshape(x.shape)
            self.maps[ch] = (mx, my)

    def encode(self, images: dict) -> np.ndarray:
        """images: channel -> BGR image at `scale` of the calibrated size (or full size; it is resized).
        Returns (3, S, S) float32: intensity 0..1, gradient energy 0..1, coverage (1 where some camera sees it)."""
        s = self.grid.size
        out = np.zeros((3, s, s), dtype=np.float32)
        for ch, img in images.items():
            if ch not in self.maps:
                raise ValueError(f"unknown camera {ch!r}")
            cam = self.rig[ch]
            want = (int(round(cam.width * self.scale)), int(round(cam.height * self.scale)))
            if (img.shape[1], img.shape[0]) != want:
                img = cv2.resize(img, want, interpolation=cv2.INTER_AREA)
            gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
            g = gray.astype(np.float32) / 255.0
            grad = np.abs(cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)) + np.abs(cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3))
            mx, my = self.maps[ch]
            valid = mx >= 0
            i = cv2.remap(g, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            gr = cv2.remap(grad, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            take = valid & (out[2] == 0)  # first camera that sees a cell owns it (overlaps are narrow)
            out[0][take] = i[take]
            out[1][take] = np.minimum(gr[take], 1.0)
            out[2][take] = 1.0
        return out

    def footprint_support(self, features: np.ndarray, centers_xy: np.ndarray, radius_m: float = 1.5) -> np.ndarray:
        """Mean gradient energy around each box centre (ego frame), NaN where no camera covers it."""
        s = self.grid.size
        r = max(1, int(round(radius_m / self.grid.cell_m)))
        out = np.full(len(centers_xy), np.nan, dtype=np.float32)
        for k, c in enumerate(self.grid.to_cell(np.asarray(centers_xy).reshape(-1, 2))):
            x0, x1 = max(c[0] - r, 0), min(c[0] + r + 1, s)
            y0, y1 = max(c[1] - r, 0), min(c[1] + r + 1, s)
            if x0 >= x1 or y0 >= y1:
                continue
            cov = features[2, x0:x1, y0:y1] > 0
            if cov.any():
                out[k] = float(features[1, x0:x1, y0:y1][cov].mean())
        return out
