"""Shared-shape camera crops (DESIGN section 1, mechanism 2): which window of each camera's image the backbone
sees for an ROI frame. Every camera's ROI is snapped outward to the backbone stride and all cameras share the
largest shape, so the backbone runs as one batch without padding; cameras without an ROI get a fallback window of
the same shape on the horizon. The coordinator plans them (coordination.camera_crops); the model cuts and pastes
them (model.sparse). Pixels are network-input pixels (the tensor the dense backbone sees, e.g. 256x144).

Pure: numpy only.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

Roi = Optional[tuple[float, float, float, float]]  # (x0, y0, x1, y1) network-input pixels, or None


@dataclass(frozen=True)
class CropPlan:
    shape_hw: tuple[int, int]  # crop size in network-input pixels, a multiple of stride * downsample
    offsets_xy: np.ndarray  # (N, 2) int top-left corner per camera, multiples of the feature stride
    has_roi: np.ndarray  # (N,) bool: False where the camera got the fallback window
    downsample: int = 1  # 1: full resolution, 2: the crop is halved before the backbone

    def __post_init__(self):
        if self.downsample not in (1, 2):
            raise ValueError(f"downsample must be 1 or 2, got {self.downsample}")
        if np.asarray(self.offsets_xy).ndim != 2 or np.asarray(self.offsets_xy).shape[1] != 2:
            raise ValueError("offsets_xy must be (N, 2)")

    @property
    def num_cameras(self) -> int:
        return len(self.offsets_xy)

    def area_fraction(self, image_hw: tuple[int, int]) -> float:
        """Pixels the backbone sees, relative to the dense pass."""
        return self.shape_hw[0] * self.shape_hw[1] / (image_hw[0] * image_hw[1] * self.downsample ** 2)


def plan_camera_crops(rois: Sequence[Roi], image_hw: tuple[int, int], stride: int, downsample: int = 1,
                      fallback_hw: tuple[int, int] = (48, 96)) -> CropPlan:
    """One shared crop shape for all cameras: every ROI snapped outward to the stride grid, the largest height and
    width rounded up to stride * downsample and clipped to the image; each camera's window covers its ROI
    (shifted inside the image where it would overhang). With no ROI anywhere the shape is `fallback_hw`."""
    h_img, w_img = image_hw
    unit = stride * downsample
    if h_img % unit or w_img % unit:
        raise ValueError(f"image {w_img}x{h_img} is not a multiple of stride*downsample = {unit}")
    snapped = []
    for k, roi in enumerate(rois):
        if roi is None:
            snapped.append(None)
            continue
        x0, y0, x1, y1 = (float(v) for v in roi)
        if not (x1 > x0 and y1 > y0):
            raise ValueError(f"camera {k}: ROI {roi} is empty (need x1 > x0 and y1 > y0)")
        x0, y0 = max(0.0, x0), max(0.0, y0)
        x1, y1 = min(float(w_img), x1), min(float(h_img), y1)
        if x1 <= x0 or y1 <= y0:  # entirely outside the image: treat as no ROI
            snapped.append(None)
            continue
        sx0, sy0 = int(np.floor(x0 / stride)) * stride, int(np.floor(y0 / stride)) * stride
        sx1, sy1 = int(np.ceil(x1 / stride)) * stride, int(np.ceil(y1 / stride)) * stride
        snapped.append((sx0, sy0, sx1, sy1))
    real = [s for s in snapped if s is not None]
    if real:
        h = max(s[3] - s[1] for s in real)
        w = max(s[2] - s[0] for s in real)
    else:
        h, w = fallback_hw
    h = min(int(np.ceil(h / unit)) * unit, h_img)
    w = min(int(np.ceil(w / unit)) * unit, w_img)
    offsets = np.zeros((len(rois), 2), dtype=np.int64)
    for k, s in enumerate(snapped):
        if s is None:  # fallback window: centred, on the horizon (the image middle for these rigs)
            x0 = (w_img - w) // 2 // stride * stride
            y0 = (h_img - h) // 2 // stride * stride
        else:
            x0, y0 = min(s[0], w_img - w), min(s[1], h_img - h)
        offsets[k] = (x0, y0)
    return CropPlan(shape_hw=(h, w), offsets_xy=offsets, has_roi=np.array([s is not None for s in snapped]),
                    downsample=downsample)
