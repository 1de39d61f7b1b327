"""CenterPoint targets, losses, decoding and circle NMS; boxes in and out in the ego frame.

A box array row is (x, y, z, w, l, h, yaw, vx, vy): the geometric centre, nuScenes size (w, l, h; l along the
heading), yaw about z, velocity in ego axes (NaN when unknown). Labels index mmbev.core.classes.CLASSES.

Regression targets at a box's centre cell (ix, iy), in the head's channel order:
    offset (2)  x / cell - ix, y / cell - iy in [0, 1) (positions measured from the grid corner)
    z (1)       centre height in metres
    size (3)    log w, log l, log h
    rot (2)     sin yaw, cos yaw
    vel (2)     vx, vy in m/s (masked out where unknown)
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from mmbev.core.geometry import BevGrid
from mmbev.core.classes import CLASSES
from mmbev.core.sensors import Box3D

REGRESSION_KEYS = ("offset", "z", "size", "rot", "vel")
REGRESSION_WIDTH = 10
# Circle-NMS radius per class (metres, BEV centre distance): about half the class's typical footprint, so two
# real neighbours (parked cars, a pedestrian group) survive while duplicates of one object do not.
NMS_RADIUS_M = {
    "car": 2.0, "truck": 3.0, "construction_vehicle": 3.0, "bus": 4.0, "trailer": 4.0,
    "barrier": 0.8, "motorcycle": 0.8, "bicycle": 0.8, "pedestrian": 0.4, "traffic_cone": 0.4,
}
# Room for the centre-offset targets around the centres (encode_targets' offset_radius): the most crowded cached
# training sample sampled (45 objects) needs 471 at radius 4; beyond the room, the later cells are left out.
AUX_OFFSET_CELLS = 1536
# L1 weight per regression channel (CenterPoint's nuScenes code weights: velocity counts a fifth).
REGRESSION_WEIGHTS = torch.tensor([1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2])


def _check_boxes(boxes: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 9) if np.size(boxes) else np.zeros((0, 9))
    lab = np.asarray(labels, dtype=np.int64).reshape(-1)
    if len(b) != len(lab):
        raise ValueError(f"{len(b)} boxes but {len(lab)} labels")
    if len(lab) and (lab.min() < 0 or lab.max() >= len(CLASSES)):
        raise ValueError(f"labels must index the {len(CLASSES)} classes, got {lab.min()}..{lab.max()}")
    if len(b) and (b[:, 3:6] <= 0).any():
        raise ValueError("box sizes must be positive")
    return b, lab


def gaussian_radius(length_cells: float, width_cells: float, min_overlap: float = 0.1) -> float:
    """CenterNet / CenterPoint's radius: the largest centre shift that keeps IoU >= min_overlap (three cases)."""
    h, w = length_cells, width_cells
    b1 = h + w
    c1 = w * h * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + np.sqrt(b1 ** 2 - 4 * c1)) / 2
    b2 = 2 * (h + w)
    c2 = (1 - min_overlap) * w * h
    r2 = (b2 + np.sqrt(b2 ** 2 - 16 * c2)) / 2
    a3 = 4 * min_overlap
    b3 = -2 * min_overlap * (h + w)
    c3 = (min_overlap - 1) * w * h
    r3 = (b3 + np.sqrt(b3 ** 2 - 4 * a3 * c3)) / 2
    return float(min(r1, r2, r3))


def draw_gaussian(heatmap: np.ndarray, ix: int, iy: int, radius: int) -> None:
    """Max-combine a 2D Gaussian (sigma = diameter / 6, peak 1 at (ix, iy)) into heatmap (nx, ny) in place."""
    d = 2 * radius + 1
    sigma = d / 6.0
    g = np.exp(-(np.arange(-radius, radius + 1)[:, None] ** 2 + np.arange(-radius, radius + 1)[None, :] ** 2)
               / (2 * sigma * sigma))
    nx, ny = heatmap.shape
    x0, x1 = max(0, ix - radius), min(nx, ix + radius + 1)
    y0, y1 = max(0, iy - radius), min(ny, iy + radius + 1)
    patch = g[x0 - ix + radius:x1 - ix + radius, y0 - iy + radius:y1 - iy + radius]
    np.maximum(heatmap[x0:x1, y0:y1], patch, out=heatmap[x0:x1, y0:y1])


def _offset_cells(box, fx: float, fy: float, ix: int, iy: int, radius: int, offset_radius: int,
                  grid: BevGrid) -> list:
    """encode_targets' centre-offset cells of one box: (cell, dx, dy, weight) for each cell other than the centre
    one within r = min(offset_radius, max(radius, half the box length)) cells of the centre cell and inside the
    box's footprint grown by a cell (along a long box the disc reaches past the Gaussian radius, but only where the
    evidence is the object's)."""
    n = grid.size
    half_l, half_w = 0.5 * box[4] / grid.cell_m, 0.5 * box[3] / grid.cell_m
    r = min(offset_radius, max(radius, int(half_l)))
    if r <= 0:
        return []
    jx, jy = np.meshgrid(np.arange(max(0, ix - r), min(n, ix + r + 1)),
                         np.arange(max(0, iy - r), min(n, iy + r + 1)), indexing="ij")
    jx, jy = jx.ravel(), jy.ravel()
    d2 = (jx - ix) ** 2 + (jy - iy) ** 2
    ux, uy = jx + 0.5 - fx, jy + 0.5 - fy  # cell centre relative to the box centre, in cells
    c, sn = np.cos(box[6]), np.sin(box[6])
    keep = ((d2 > 0) & (d2 <= r * r) & (np.abs(ux * c + uy * sn) <= half_l + 1.0)
            & (np.abs(-ux * sn + uy * c) <= half_w + 1.0))
    sigma = (2 * r + 1) / 6.0
    w = np.exp(-d2[keep] / (2 * sigma * sigma))
    return list(zip((jx[keep] * n + jy[keep]).tolist(), (fx - jx[keep]).tolist(), (fy - jy[keep]).tolist(),
                    w.tolist()))


def _free_peak_cell(fx: float, fy: float, ix: int, iy: int, peaks: list, taken: set, gap: int,
                    n: int) -> tuple[int, int]:
    """The centre cell when no same-class peak lies within gap - 1 cells of it, else the cell nearest (fx, fy)
    (within 2 * gap cells) at least gap cells from every such peak and holding no other box; the centre cell when
    there is none."""
    def clear(jx, jy):
        return all(max(abs(jx - px), abs(jy - py)) >= gap for px, py in peaks)

    if clear(ix, iy):
        return ix, iy
    r = 2 * gap
    cand = [(jx, jy) for jx in range(max(0, ix - r), min(n, ix + r + 1))
            for jy in range(max(0, iy - r), min(n, iy + r + 1))]
    cand.sort(key=lambda c: ((c[0] + 0.5 - fx) ** 2 + (c[1] + 0.5 - fy) ** 2, c))
    for jx, jy in cand:
        if jx * n + jy not in taken and clear(jx, jy):
            return jx, jy
    return ix, iy


def encode_targets(boxes: np.ndarray, labels: np.ndarray, grid: BevGrid, max_objects: int = 256,
                   min_radius: int = 1, min_overlap: float = 0.1, offset_radius: int = 0,
                   max_offset_cells: int = AUX_OFFSET_CELLS, peak_gap: int = 0) -> dict:
    """Ego-frame boxes (M, 9) + labels (M,) -> {"heatmap": (C, n, n), "index": (K,), "mask": (K,),
    "regression": (K, 10), "vel_mask": (K,)} numpy arrays, K = max_objects. Boxes whose centre falls outside the
    grid are skipped; two boxes in one cell keep the first.

    offset_radius > 0 adds centre-offset targets around each centre (keys "aux_index", "aux_offset" (K2, 2),
    "aux_weight" (K2,), K2 = max_offset_cells): every cell of the box's footprint (grown by one cell) within
    min(offset_radius, max(its Gaussian radius, half its length)) cells of the centre cell, other than a centre
    cell, regresses the offset from itself to the true centre (which may then lie cells away), weighted by a
    Gaussian of its distance. The decode reads the offset at the heatmap peak, so a peak a few cells off the
    centre (a long vehicle seen only from one end) still places the box on it.

    peak_gap >= 2: a box whose centre cell lies within peak_gap - 1 cells (Chebyshev) of an earlier same-class
    box's peak cell gets its peak (Gaussian, index and regression) at the free cell nearest its centre that keeps
    that gap, its offset then pointing beyond the cell to the true centre. The decode's 3x3 peak rule keeps one
    peak per 3x3 window, so without it two pedestrians or barriers 0.8 m apart (adjacent 0.8 m cells, common in
    nuScenes crowds) decode to one box whatever the training; 0 (default): the centre cell always."""
    b, lab = _check_boxes(boxes, labels)
    n = grid.size
    heatmap = np.zeros((len(CLASSES), n, n), dtype=np.float32)
    index = np.zeros(max_objects, dtype=np.int64)
    mask = np.zeros(max_objects, dtype=bool)
    vel_mask = np.zeros(max_objects, dtype=bool)
    regression = np.zeros((max_objects, REGRESSION_WIDTH), dtype=np.float32)
    taken = set()
    peaks: dict = {}  # class -> peak cells (ix, iy) so far (peak_gap)
    k = 0
    aux = []  # (cell, dx, dy, weight) candidates, filtered against the centre cells at the end
    for box, cls in zip(b, lab):
        fx, fy = (box[0] + grid.range_m) / grid.cell_m, (box[1] + grid.range_m) / grid.cell_m
        ix, iy = int(np.floor(fx)), int(np.floor(fy))
        if not (0 <= ix < n and 0 <= iy < n):
            continue
        if peak_gap >= 2:
            ix, iy = _free_peak_cell(fx, fy, ix, iy, peaks.setdefault(int(cls), []), taken, int(peak_gap), n)
            peaks[int(cls)].append((ix, iy))
        radius = max(min_radius, int(gaussian_radius(box[4] / grid.cell_m, box[3] / grid.cell_m, min_overlap)))
        draw_gaussian(heatmap[cls], ix, iy, radius)
        if offset_radius > 0:
            aux.extend(_offset_cells(box, fx, fy, ix, iy, radius, int(offset_radius), grid))
        cell = ix * n + iy
        if cell in taken or k >= max_objects:
            continue
        taken.add(cell)
        index[k], mask[k] = cell, True
        vel = box[7:9]
        vel_mask[k] = bool(np.isfinite(vel).all())
        regression[k] = [fx - ix, fy - iy, box[2], *np.log(box[3:6]), np.sin(box[6]), np.cos(box[6]),
                         *(vel if vel_mask[k] else (0.0, 0.0))]
        k += 1
    out = {"heatmap": heatmap, "index": index, "mask": mask, "regression": regression, "vel_mask": vel_mask}
    if offset_radius > 0:
        aux_index = np.zeros(max_offset_cells, dtype=np.int64)
        aux_offset = np.zeros((max_offset_cells, 2), dtype=np.float32)
        aux_weight = np.zeros(max_offset_cells, dtype=np.float32)
        seen = set(taken)  # a centre cell keeps its own object's target; a shared neighbour goes to the first box
        j = 0
        for cell, dx, dy, w in aux:
            if cell in seen or j >= max_offset_cells:
                continue
            seen.add(cell)
            aux_index[j], aux_offset[j], aux_weight[j] = cell, (dx, dy), w
            j += 1
        out.update(aux_index=aux_index, aux_offset=aux_offset, aux_weight=aux_weight)
    return out


def gather_regression(out: dict) -> torch.Tensor:
    """The head's regression maps as one (B, n*n, 10) tensor in REGRESSION_KEYS order."""
    maps = torch.cat([out[k] for k in REGRESSION_KEYS], dim=1)  # (B, 10, nx, ny)
    return maps.flatten(2).transpose(1, 2)


def gaussian_focal_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float = 2.0, beta: float = 4.0):
    """CornerNet / CenterPoint focal loss on Gaussian heatmaps, normalised by the number of peaks."""
    pred = logits.sigmoid().clamp(1e-4, 1 - 1e-4)
    pos = target.eq(1).float()
    pos_loss = torch.log(pred) * (1 - pred) ** alpha * pos
    neg_loss = torch.log(1 - pred) * pred ** alpha * (1 - target) ** beta * (1 - pos)
    return -(pos_loss.sum() + neg_loss.sum()) / pos.sum().clamp(min=1.0)


def detection_loss(out: dict, targets: dict, velocity_weight: float = 0.2) -> dict:
    """targets: the encode_targets dicts stacked as tensors (B, ...). Returns {"heatmap", "regression"}.
    velocity_weight: the L1 weight of the two velocity channels (REGRESSION_WEIGHTS' 0.2 by default)."""
    heat = gaussian_focal_loss(out["heatmap"], targets["heatmap"])
    pred = gather_regression(out)
    index = targets["index"]
    picked = torch.gather(pred, 1, index[..., None].expand(-1, -1, REGRESSION_WIDTH))
    code = REGRESSION_WEIGHTS.clone()
    code[8:] = float(velocity_weight)
    weight = targets["mask"].float()[..., None] * code.to(pred.device)
    weight = torch.cat([weight[..., :8], weight[..., 8:] * targets["vel_mask"].float()[..., None]], dim=-1)
    reg = (F.l1_loss(picked, targets["regression"], reduction="none") * weight).sum()
    reg = reg / targets["mask"].float().sum().clamp(min=1.0)
    parts = {"heatmap": heat, "regression": reg}
    if "aux_index" in targets:  # centre offsets from the cells around each centre (encode_targets' offset_radius)
        off = torch.gather(pred[..., :2], 1, targets["aux_index"][..., None].expand(-1, -1, 2))
        w = targets["aux_weight"].float()[..., None]
        parts["offset_aux"] = ((off - targets["aux_offset"]).abs() * w).sum() / targets["mask"].float().sum().clamp(
            min=1.0)
    return parts


def depth_bin_targets(depth: torch.Tensor, stride: int, depth_min_m: float, depth_step_m: float,
                      depth_bins: int) -> torch.Tensor:
    """Depth maps (B, N, H, W) in metres (0 = none) -> per feature cell the bin of its NEAREST valid depth
    (B, N, H/stride, W/stride) long, -1 where the cell holds no depth or it falls outside the bins."""
    b, n, h, w = depth.shape
    d = torch.where(depth > 0, depth, torch.full_like(depth, float("inf")))
    nearest = -F.max_pool2d(-d.reshape(b * n, 1, h, w), stride).reshape(b, n, h // stride, w // stride)
    bins = torch.floor((nearest - depth_min_m) / depth_step_m)
    valid = torch.isfinite(nearest) & (bins >= 0) & (bins < depth_bins)
    return torch.where(valid, bins, torch.full_like(bins, -1)).long()


def depth_loss(depth_logits: torch.Tensor, bin_targets: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of the depth distribution (B, N, D, h, w) against bin targets (B, N, h, w), -1 ignored."""
    logits = depth_logits.permute(0, 1, 3, 4, 2).reshape(-1, depth_logits.shape[2])
    t = bin_targets.reshape(-1)
    if not (t >= 0).any():
        return depth_logits.sum() * 0.0
    return F.cross_entropy(logits, t, ignore_index=-1)


def circle_nms(centers_xy: np.ndarray, scores: np.ndarray, radius_m) -> np.ndarray:
    """Greedy NMS by BEV centre distance: keep the best box, drop every lower one within its radius, repeat.
    radius_m: a scalar or one radius per box (the kept box's radius applies). Returns kept indices, best first."""
    c = np.asarray(centers_xy, dtype=float).reshape(-1, 2)
    s = np.asarray(scores, dtype=float).reshape(-1)
    if len(c) != len(s):
        raise ValueError(f"{len(c)} centres but {len(s)} scores")
    r = np.broadcast_to(np.asarray(radius_m, dtype=float), s.shape)
    order = np.argsort(-s, kind="stable")
    suppressed = np.zeros(len(s), dtype=bool)
    keep = []
    for i in order:
        if suppressed[i]:
            continue
        keep.append(i)
        suppressed |= np.hypot(*(c - c[i]).T) <= r[i]
    return np.asarray(keep, dtype=np.int64)


@torch.no_grad()
def decode(out: dict, grid: BevGrid, top_k: int = 100, score_threshold: float = 0.1,
           nms: bool = True) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Head outputs -> per batch element (boxes (M, 9), scores (M,), labels (M,)), best first: heatmap peaks (3x3
    max-pool), top-k over all classes, the regression at each peak, then class-wise circle NMS."""
    heat = out["heatmap"].sigmoid()
    b, c, n, _ = heat.shape
    peaks = heat * (F.max_pool2d(heat, 3, 1, 1) == heat).float()
    scores, flat = peaks.flatten(1).topk(min(top_k, c * n * n), dim=1)
    labels, cell = flat // (n * n), flat % (n * n)
    reg = torch.gather(gather_regression(out), 1, cell[..., None].expand(-1, -1, REGRESSION_WIDTH))
    ix, iy = (cell // n).float(), (cell % n).float()
    x = (ix + reg[..., 0]) * grid.cell_m - grid.range_m
    y = (iy + reg[..., 1]) * grid.cell_m - grid.range_m
    size = reg[..., 3:6].clamp(max=4.0).exp()  # e^4 = 55 m: a diverged log-size cannot overflow
    yaw = torch.atan2(reg[..., 6], reg[..., 7])
    boxes = torch.cat([x[..., None], y[..., None], reg[..., 2:3], size, yaw[..., None], reg[..., 8:10]], dim=-1)
    results = []
    for i in range(b):
        keep = scores[i] >= score_threshold
        bx, sc, lb = boxes[i][keep].cpu().numpy(), scores[i][keep].cpu().numpy(), labels[i][keep].cpu().numpy()
        if nms and len(sc):
            chosen = []
            for cls in np.unique(lb):
                idx = np.flatnonzero(lb == cls)
                chosen.extend(idx[circle_nms(bx[idx, :2], sc[idx], NMS_RADIUS_M[CLASSES[cls]])])
            chosen = np.asarray(sorted(chosen, key=lambda j: -sc[j]), dtype=np.int64)
            bx, sc, lb = bx[chosen], sc[chosen], lb[chosen]
        results.append((bx.astype(np.float64), sc.astype(np.float64), lb.astype(np.int64)))
    return results


def to_box3d(boxes: np.ndarray, scores: np.ndarray, labels: np.ndarray) -> list[Box3D]:
    """Decoded rows -> Box3D (ego frame, nuScenes conventions)."""
    return [Box3D(class_name=CLASSES[int(lab)], center=np.asarray(b[:3], float), size_wlh=np.asarray(b[3:6], float),
                  yaw=float(b[6]), velocity=np.asarray(b[7:9], float), score=float(s))
            for b, s, lab in zip(boxes, scores, labels)]


def boxes_to_array(boxes: list[Box3D]) -> tuple[np.ndarray, np.ndarray]:
    """Box3D list (ego frame) -> (M, 9) rows and (M,) labels; boxes of other classes are refused."""
    from mmbev.core.classes import CLASS_INDEX

    rows, labels = [], []
    for b in boxes:
        if b.class_name not in CLASS_INDEX:
            raise ValueError(f"unknown class {b.class_name!r}")
        v = np.asarray(b.velocity, float).reshape(-1)[:2] if b.velocity is not None else np.array([np.nan, np.nan])
        rows.append([*np.asarray(b.center, float), *np.asarray(b.size_wlh, float), float(b.yaw), *v])
        labels.append(CLASS_INDEX[b.class_name])
    return np.asarray(rows, float).reshape(-1, 9), np.asarray(labels, np.int64)
