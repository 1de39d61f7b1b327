"""Sparse ROI-aware inputs (DESIGN section 1, mechanism 2).

Camera: every camera's ROI window is cropped to one SHARED shape (coordinator.crops.plan_camera_crops: the
largest ROI, snapped to the backbone stride), so the backbone runs as one batch without padding; cameras without an
ROI get a fallback window of the same shape on the horizon. With `downsample` = 2 (context-adaptive resolution)
the crop is halved before the backbone and its features are upsampled back. Features are pasted onto the full-image feature canvas at
offset / stride, and a binary mask marks the cells that hold real features, so the view transform lifts only those.
The crop and downsample are carried in each camera's image transform (crop_image_transforms), so a point
projected through the crop lands on the same BEV cell as through the full image.

LiDAR: points inside the ROI boxes (BEV footprint, padded by a margin) are kept, the others with probability
rho_out.

All pixel coordinates here are network-input pixels (the tensor the dense backbone sees, e.g. 256x144), in the
intrinsic's convention (pixel (0, 0)'s centre at (0, 0)).
"""
from __future__ import annotations

import numpy as np
import torch

from mmbev.coordinator.crops import CropPlan, Roi
from mmbev.core.geometry import project_to_image, transform_points, box_corners


def _as_boxes(boxes) -> np.ndarray:
    b = np.asarray(boxes, dtype=float)
    if b.size == 0:
        return b.reshape(0, 7)
    if b.ndim != 2 or b.shape[1] < 7:
        raise ValueError(f"boxes must be (M, >=7) x, y, z, w, l, h, yaw; got {b.shape}")
    return b


def crop_image_transforms(image_transforms: np.ndarray, plan: CropPlan) -> np.ndarray:
    """(N, 3, 3) original -> network-input transforms composed with each camera's crop and downsample: the
    transform from original pixels to the pixels of the tensor the backbone sees on the sparse path."""
    base = np.asarray(image_transforms, dtype=float)
    if base.shape != (plan.num_cameras, 3, 3):
        raise ValueError(f"image_transforms must be ({plan.num_cameras}, 3, 3), got {base.shape}")
    r = plan.downsample
    # Area downsampling by r maps pixel centres as u' = (u + 0.5) / r - 0.5.
    down = np.array([[1 / r, 0, 0.5 / r - 0.5], [0, 1 / r, 0.5 / r - 0.5], [0, 0, 1]])
    out = np.empty_like(base)
    for k, (x0, y0) in enumerate(plan.offsets_xy):
        shift = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1]], dtype=float)
        out[k] = down @ shift @ base[k]
    return out


def crop_batch(images: torch.Tensor, plan: CropPlan) -> torch.Tensor:
    """(B, N, 3, H, W) -> (B*N, 3, hc, wc): each camera's window, the shared shape."""
    b, n = images.shape[:2]
    if n != plan.num_cameras:
        raise ValueError(f"plan has {plan.num_cameras} cameras, images have {n}")
    h, w = plan.shape_hw
    crops = [images[:, k, :, y0:y0 + h, x0:x0 + w] for k, (x0, y0) in enumerate(plan.offsets_xy.tolist())]
    return torch.stack(crops, dim=1).flatten(0, 1)


def paste_features(features: torch.Tensor, plan: CropPlan, canvas_hw: tuple[int, int], stride: int):
    """(B, N, C, hc/stride, wc/stride) crop features -> canvas (B, N, C, h, w) and mask (B, N, h, w) bool that is
    True on the pasted cells."""
    b, n, c, fh, fw = features.shape
    h, w = canvas_hw
    if (fh * stride, fw * stride) != tuple(plan.shape_hw):
        raise ValueError(f"crop features {fh}x{fw} at stride {stride} do not match the crop shape {plan.shape_hw}")
    canvas = features.new_zeros((b, n, c, h, w))
    mask = torch.zeros((b, n, h, w), dtype=torch.bool, device=features.device)
    for k, (x0, y0) in enumerate(plan.offsets_xy.tolist()):
        if x0 % stride or y0 % stride:
            raise ValueError(f"camera {k}: crop offset ({x0}, {y0}) is not on the stride-{stride} grid")
        fx, fy = x0 // stride, y0 // stride
        canvas[:, k, :, fy:fy + fh, fx:fx + fw] = features[:, k]
        mask[:, k, fy:fy + fh, fx:fx + fw] = True
    return canvas, mask


def rois_from_boxes(boxes: np.ndarray, cam_to_ego: np.ndarray, intrinsic: np.ndarray, image_transform: np.ndarray,
                    image_hw: tuple[int, int], margin_px: float = 4.0, min_depth_m: float = 0.5) -> list[Roi]:
    """ROI_C: the ego-frame boxes (M, >=7: x, y, z, w, l, h, yaw) projected into each camera (N cameras:
    (N, 4, 4), (N, 3, 3), (N, 3, 3)), the union of their corner hulls padded by margin_px (network-input pixels),
    clipped to the image; None for a camera that sees none of them."""
    boxes = _as_boxes(boxes)
    h_img, w_img = image_hw
    out: list[Roi] = []
    for k in range(len(cam_to_ego)):
        ego_to_cam = np.linalg.inv(cam_to_ego[k])
        lo, hi = np.array([np.inf, np.inf]), np.array([-np.inf, -np.inf])
        for box in boxes:
            corners = transform_points(ego_to_cam, box_corners(box[:3], box[3:6], box[6]))
            front = corners[:, 2] > min_depth_m
            if not front.any():
                continue
            uv, _ = project_to_image(corners[front], intrinsic[k])
            uv = uv @ image_transform[k][:2, :2].T + image_transform[k][:2, 2]
            if uv[:, 0].max() < 0 or uv[:, 1].max() < 0 or uv[:, 0].min() >= w_img or uv[:, 1].min() >= h_img:
                continue
            lo, hi = np.minimum(lo, uv.min(axis=0)), np.maximum(hi, uv.max(axis=0))
        if not np.isfinite(lo).all():
            out.append(None)
            continue
        x0, y0 = max(0.0, lo[0] - margin_px), max(0.0, lo[1] - margin_px)
        x1, y1 = min(float(w_img), hi[0] + margin_px), min(float(h_img), hi[1] + margin_px)
        out.append((x0, y0, x1, y1) if x1 > x0 and y1 > y0 else None)
    return out


def roi_point_mask(points: np.ndarray, roi_boxes: np.ndarray, rho_out: float, generator: np.random.Generator,
                   margin_m: float = 0.0) -> np.ndarray:
    """Which points to voxelize: every point whose BEV position lies in an ROI box's footprint (padded by
    margin_m), and each other point independently with probability rho_out. points (P, >=2) and roi_boxes
    (M, >=7: x, y, z, w, l, h, yaw) in the same frame. Returns a (P,) bool mask."""
    if not 0.0 <= rho_out <= 1.0:
        raise ValueError(f"rho_out must be in [0, 1], got {rho_out}")
    if not isinstance(generator, np.random.Generator):
        raise ValueError("generator must be a numpy.random.Generator (a seeded one keeps runs reproducible)")
    if margin_m < 0:
        raise ValueError(f"margin_m must be >= 0, got {margin_m}")
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 2:
        raise ValueError(f"points must be (P, >=2), got {pts.shape}")
    boxes = _as_boxes(roi_boxes)
    inside = np.zeros(len(pts), dtype=bool)
    xy = pts[:, :2].astype(float)
    for x, y, _, w, l, _, yaw in boxes[:, :7]:
        half_l, half_w = l / 2 + margin_m, w / 2 + margin_m
        reach = np.hypot(half_l, half_w)
        near = np.flatnonzero((np.abs(xy[:, 0] - x) <= reach) & (np.abs(xy[:, 1] - y) <= reach))
        d = xy[near] - (x, y)
        c, s = np.cos(yaw), np.sin(yaw)
        along, across = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
        inside[near[(np.abs(along) <= half_l) & (np.abs(across) <= half_w)]] = True
    # Draw for every point (not only the outside ones) so the draw sequence does not depend on the ROI.
    lucky = generator.random(len(pts)) < rho_out
    return inside | lucky


def sample_points_roi(points: np.ndarray, roi_boxes: np.ndarray, rho_out: float, generator: np.random.Generator,
                      margin_m: float = 0.0) -> np.ndarray:
    """The points roi_point_mask keeps."""
    return np.asarray(points)[roi_point_mask(points, roi_boxes, rho_out, generator, margin_m)]
