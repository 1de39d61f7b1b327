"""Criticality-ranked temporal regions of interest (DESIGN section 1, mechanism 1). Pure numpy.

Frames. The cache holds the previous frame's detections in the *global* frame (centres, yaw, and the tracker's
velocities, which are global too). `select_rois` is given the ego pose of the frame the ROIs are *for*; each box b
(at the cache stamp) and its extrapolation b + v*dt (at the target stamp) are moved into that target ego frame.
Working in global + target pose means the ego's own motion between the two stamps is accounted for exactly by the
pose, not approximated by a relative velocity, and both b and b + v*dt are expressed where the sensors will be.

LiDAR ROIs. One oriented BEV rectangle per object, in the target ego frame, rows (cx, cy, length, width, yaw):
the tightest rectangle aligned with the object's heading that holds b and b + v*dt, grown by the margin r on every
side. The union of these rectangles is ROI_L = U (b U (b + v dt)) (+) r; the padding is applied in the heading frame,
so it contains the Minkowski sum of the swept footprint with a disc of radius r. ROIs are BEV columns (z is not
bounded): ROI-aware voxelization builds pillars, and ground points inside a column cost nothing.

Camera ROIs. The 16 corners of b and b + v*dt go into each camera through its real calibration. The corners' hull is
clipped at the camera's near plane first (a corner behind the camera has no meaningful projection), then projected;
the pixel bounding box is padded by eps and clipped to the image. A camera "sees" an object when the unpadded box
meets the image. Rows (u0, v0, u1, v1), pixels of the full-resolution image.

Ranking. Mandatory (criticality.classify on the extrapolated position and the velocity relative to the ego) first,
then by TTC ascending, then by distance ascending. Mandatory ROIs are always kept at full size; optional ROIs are
kept in rank order while they fit the budgets (a count limit, a LiDAR area budget, the decode budget, a per-camera
pixel budget on the bounding box of the camera's ROIs, which is what its crop covers), first shrunk (margin /
padding removed), then dropped.

Empty (or stale) cache -> a full-frame pass: no ROIs, every camera in full.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Optional, Sequence

import numpy as np

from mmbev.config.schema import CriticalityConfig, RoiConfig
from mmbev.coordinator.criticality import Criticality, classify
from mmbev.core.geometry import box_corners, global_to_ego_motion, invert_transform, transform_points
from mmbev.core.sensors import Box3D, Rig


# ------------------------------------------------------------------------------------------- object cache

@dataclass(frozen=True)
class ObjectCache:
    """The previous frame's detections, global frame, as arrays. velocities (N, 2) global, unknown -> 0."""
    stamp_ns: int
    centers: np.ndarray  # (N, 3)
    sizes_wlh: np.ndarray  # (N, 3)
    yaws: np.ndarray  # (N,)
    velocities: np.ndarray  # (N, 2)
    class_names: tuple = ()

    def __post_init__(self):
        n = len(self.class_names)
        shapes = {"centers": (n, 3), "sizes_wlh": (n, 3), "yaws": (n,), "velocities": (n, 2)}
        for name, shape in shapes.items():
            arr = getattr(self, name)
            if arr.shape != shape:
                raise ValueError(f"ObjectCache.{name} has shape {arr.shape}, expected {shape} for {n} classes")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"ObjectCache.{name} has non-finite values")
        if np.any(self.sizes_wlh <= 0):
            raise ValueError("ObjectCache.sizes_wlh must be positive")

    @classmethod
    def from_boxes(cls, boxes: Sequence[Box3D], stamp_ns: int) -> "ObjectCache":
        """From global-frame Box3D (e.g. the tracker's output); a NaN velocity counts as standing still."""
        n = len(boxes)
        vel = np.array([np.asarray(b.velocity, dtype=float)[:2] for b in boxes]).reshape(n, 2)
        return cls(stamp_ns=int(stamp_ns),
                   centers=np.array([b.center for b in boxes], dtype=float).reshape(n, 3),
                   sizes_wlh=np.array([b.size_wlh for b in boxes], dtype=float).reshape(n, 3),
                   yaws=np.array([b.yaw for b in boxes], dtype=float).reshape(n),
                   velocities=np.nan_to_num(vel, nan=0.0),
                   class_names=tuple(b.class_name for b in boxes))

    @classmethod
    def empty(cls, stamp_ns: int = 0) -> "ObjectCache":
        return cls(stamp_ns, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros((0, 2)), ())

    def __len__(self) -> int:
        return len(self.class_names)


@dataclass(frozen=True)
class EgoFrameObjects:
    """The cache moved into the target ego frame: b (at the cache stamp) and b + v*dt (at the target stamp)."""
    centers_now: np.ndarray  # (N, 3) b
    centers_next: np.ndarray  # (N, 3) b + v dt
    sizes_wlh: np.ndarray  # (N, 3)
    yaws: np.ndarray  # (N,)
    velocities_rel: np.ndarray  # (N, 2) object velocity minus ego velocity, ego axes
    class_names: tuple
    dt_s: float


def _yaw_of(transform: np.ndarray) -> float:
    return float(np.arctan2(transform[1, 0], transform[0, 0]))


def to_target_ego(cache: ObjectCache, ego_to_global: np.ndarray, target_stamp_ns: int,
                  ego_velocity_global) -> EgoFrameObjects:
    """Extrapolate the cache by v*dt (global) and express b and b + v*dt in the target ego frame."""
    t = _check_transform(ego_to_global)
    dt = (int(target_stamp_ns) - cache.stamp_ns) * 1e-9
    if dt < 0:
        raise ValueError(f"target stamp {target_stamp_ns} precedes the cache stamp {cache.stamp_ns}")
    v_ego = _ego_velocity(ego_velocity_global)
    shift = np.column_stack([cache.velocities * dt, np.zeros(len(cache))])
    now, v_rel = global_to_ego_motion(cache.centers, cache.velocities, t, v_ego)
    nxt, _ = global_to_ego_motion(cache.centers + shift, cache.velocities, t)
    return EgoFrameObjects(
        centers_now=now,
        centers_next=nxt,
        sizes_wlh=cache.sizes_wlh.copy(),
        yaws=cache.yaws - _yaw_of(t),
        velocities_rel=v_rel,
        class_names=cache.class_names, dt_s=dt)


def _check_transform(t) -> np.ndarray:
    arr = np.asarray(t, dtype=float)
    if arr.shape != (4, 4) or not np.all(np.isfinite(arr)):
        raise ValueError(f"ego_to_global must be a finite 4x4 transform, got shape {arr.shape}")
    return arr


def _ego_velocity(v) -> np.ndarray:
    arr = np.asarray(v, dtype=float).reshape(-1)
    if arr.shape[0] not in (2, 3) or not np.all(np.isfinite(arr)):
        raise ValueError(f"ego velocity must be a finite (2,) or (3,) vector, got {v!r}")
    return arr[:2]


# ------------------------------------------------------------------------------------------- LiDAR ROIs

def swept_bev_rois(centers_now: np.ndarray, centers_next: np.ndarray, sizes_wlh: np.ndarray, yaws: np.ndarray,
                   margin_m: float) -> np.ndarray:
    """(N, 5) rows (cx, cy, length, width, yaw): heading-aligned rectangle holding b and b + v dt, padded by margin."""
    c0 = np.asarray(centers_now, dtype=float)[:, :2]
    c1 = np.asarray(centers_next, dtype=float)[:, :2]
    yaws = np.asarray(yaws, dtype=float)
    w, l = sizes_wlh[:, 0], sizes_wlh[:, 1]
    cos, sin = np.cos(yaws), np.sin(yaws)
    d = c1 - c0
    # the displacement in the object's own axes (x along the heading)
    dx = cos * d[:, 0] + sin * d[:, 1]
    dy = -sin * d[:, 0] + cos * d[:, 1]
    lo_x, hi_x = np.minimum(0.0, dx) - l / 2, np.maximum(0.0, dx) + l / 2
    lo_y, hi_y = np.minimum(0.0, dy) - w / 2, np.maximum(0.0, dy) + w / 2
    mid_x, mid_y = (lo_x + hi_x) / 2, (lo_y + hi_y) / 2
    cx = c0[:, 0] + cos * mid_x - sin * mid_y
    cy = c0[:, 1] + sin * mid_x + cos * mid_y
    return np.column_stack([cx, cy, hi_x - lo_x + 2 * margin_m, hi_y - lo_y + 2 * margin_m, yaws])


def _as_rois(rois) -> np.ndarray:
    arr = np.asarray(rois, dtype=float)
    if arr.size == 0:
        return arr.reshape(0, 5)
    if arr.ndim != 2 or arr.shape[1] != 5 or not np.all(np.isfinite(arr)):
        raise ValueError(f"LiDAR ROIs must be a finite (M, 5) array (cx, cy, length, width, yaw), got {arr.shape}")
    if np.any(arr[:, 2:4] < 0):
        raise ValueError("LiDAR ROI length and width must be non-negative")
    return arr


def points_in_lidar_rois(points, rois) -> np.ndarray:
    """Bool (N,): point (ego frame, (N, >=2), z ignored) inside any ROI row (cx, cy, length, width, yaw)."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 2:
        raise ValueError(f"points must have shape (N, >=2), got {pts.shape}")
    boxes = _as_rois(rois)
    x = pts[:, 0].astype(np.float64, copy=False)
    y = pts[:, 1].astype(np.float64, copy=False)
    inside = np.zeros(pts.shape[0], dtype=bool)
    for cx, cy, length, width, yaw in boxes:
        # cheap circumscribed-circle pre-test keeps the per-ROI cost on the few candidate points
        radius = 0.5 * np.hypot(length, width)
        dx, dy = x - cx, y - cy
        near = np.flatnonzero((np.abs(dx) <= radius) & (np.abs(dy) <= radius) & ~inside)
        if near.size == 0:
            continue
        c, s = np.cos(yaw), np.sin(yaw)
        lx = c * dx[near] + s * dy[near]
        ly = -s * dx[near] + c * dy[near]
        inside[near[(np.abs(lx) <= length / 2) & (np.abs(ly) <= width / 2)]] = True
    return inside


def lidar_roi_area_m2(rois) -> float:
    """Summed ROI area (an upper bound on the union, which overlaps would make smaller)."""
    boxes = _as_rois(rois)
    return float(np.sum(boxes[:, 2] * boxes[:, 3]))


# ------------------------------------------------------------------------------------------ camera ROIs

def _clip_hull_to_near_plane(points_cam: np.ndarray, near: float) -> np.ndarray:
    """Points whose convex hull is hull(points) cut at z >= near: the points in front plus every crossing of a
    segment between a front and a behind point (the clipped hull's vertices are among these)."""
    front = points_cam[:, 2] >= near
    if front.all() or not front.any():
        return points_cam[front]
    f, b = points_cam[front], points_cam[~front]
    fi, bi = np.meshgrid(np.arange(len(f)), np.arange(len(b)), indexing="ij")
    pf, pb = f[fi.ravel()], b[bi.ravel()]
    t = (near - pf[:, 2]) / (pb[:, 2] - pf[:, 2])
    return np.vstack([f, pf + t[:, None] * (pb - pf)])


def project_hull_bbox(corners_ego: np.ndarray, ego_to_cam: np.ndarray, intrinsic: np.ndarray,
                      near: float) -> Optional[np.ndarray]:
    """Pixel bounding box (u0, v0, u1, v1) of the hull of ego-frame points, unclipped; None when all are behind."""
    pts = _clip_hull_to_near_plane(transform_points(ego_to_cam, corners_ego), near)
    if pts.shape[0] == 0:
        return None
    uvw = pts @ np.asarray(intrinsic, dtype=float).T
    uv = uvw[:, :2] / uvw[:, 2:3]
    return np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])


def swept_corners(center_now, center_next, size_wlh, yaw) -> np.ndarray:
    """(16, 3): the 8 corners of b and of b + v dt."""
    return np.vstack([box_corners(center_now, size_wlh, yaw), box_corners(center_next, size_wlh, yaw)])


def bbox_area(rects) -> float:
    """Area of the bounding box of axis-aligned rectangles (u0, v0, u1, v1): what a camera's crop covers, since
    the sparse camera path crops the bounding box of each camera's ROIs (coordination.camera_crops)."""
    r = np.asarray(rects, dtype=float).reshape(-1, 4)
    if r.shape[0] == 0:
        return 0.0
    return float(max(0.0, r[:, 2].max() - r[:, 0].min()) * max(0.0, r[:, 3].max() - r[:, 1].min()))


def rect_union_area(rects) -> float:
    """Exact area of the union of axis-aligned rectangles (u0, v0, u1, v1) by coordinate compression."""
    r = np.asarray(rects, dtype=float).reshape(-1, 4)
    r = r[(r[:, 2] > r[:, 0]) & (r[:, 3] > r[:, 1])]
    if r.shape[0] == 0:
        return 0.0
    xs, ys = np.unique(r[:, [0, 2]]), np.unique(r[:, [1, 3]])
    xm, ym = (xs[:-1] + xs[1:]) / 2, (ys[:-1] + ys[1:]) / 2
    covered = np.zeros((len(xm), len(ym)), dtype=bool)
    for u0, v0, u1, v1 in r:
        covered |= ((xm >= u0) & (xm <= u1))[:, None] & ((ym >= v0) & (ym <= v1))[None, :]
    return float(np.sum(covered * np.diff(xs)[:, None] * np.diff(ys)[None, :]))


# ----------------------------------------------------------------------------------------------- result

@dataclass(frozen=True)
class LidarRoi:
    box: tuple  # (cx, cy, length, width, yaw), target ego frame
    object_index: int  # row in the cache; -1: a braking-cone ROI (braking_cone_rois); SCAN_ROI_INDEX: a scan stripe
    rank: int  # 0 = most critical
    mandatory: bool
    shrunk: bool = False  # optional ROI whose margin was removed to hold the area budget


SCAN_ROI_INDEX = -2  # LidarRoi.object_index of the rolling scan's stripe (coordination.with_scan_part)


@dataclass(frozen=True)
class CameraRoi:
    box: tuple  # (u0, v0, u1, v1) full-resolution pixels, inside the image
    object_index: int
    rank: int
    mandatory: bool
    shrunk: bool = False  # optional ROI whose padding was removed to hold the pixel budget


@dataclass(frozen=True)
class RoiSet:
    """The selector's answer for one frame."""
    full_frame: bool
    reason: str
    image_sizes: Mapping  # camera -> (width, height), every camera of the rig
    lidar: tuple = ()  # LidarRoi, in rank order
    cameras: Mapping = field(default_factory=dict)  # camera -> tuple of CameraRoi (only cameras that hold one)
    criticality: Optional[Criticality] = None
    ranking: tuple = ()  # object indices, most critical first
    dropped: tuple = ()  # optional objects dropped by the count limit or the decode budget
    dt_s: float = 0.0

    def lidar_boxes(self, mandatory_only: bool = False) -> np.ndarray:
        rows = [r.box for r in self.lidar if r.mandatory or not mandatory_only]
        return np.asarray(rows, dtype=float).reshape(-1, 5)

    def camera_boxes(self, camera: str, mandatory_only: bool = False) -> np.ndarray:
        rows = [r.box for r in self.cameras.get(camera, ()) if r.mandatory or not mandatory_only]
        return np.asarray(rows, dtype=float).reshape(-1, 4)

    @property
    def roi_cameras(self) -> tuple:
        return tuple(c for c in self.image_sizes if self.cameras.get(c))

    @property
    def mandatory_indices(self) -> np.ndarray:
        if self.criticality is None:
            return np.zeros(0, dtype=int)
        return np.flatnonzero(self.criticality.mandatory)

    @property
    def min_ttc_s(self) -> float:
        if self.criticality is None or len(self.criticality) == 0:
            return float("inf")
        return float(np.min(self.criticality.ttc_s))


def braking_cone_rois(ego_speed_mps: float, cfg: CriticalityConfig, margin_m: float, pieces: int = 3) -> np.ndarray:
    """(pieces, 5) LiDAR ROI rows (cx, cy, length, width, yaw) that cover the braking cone of
    mmbev.coordinator.criticality.geometry_critical (x >= 0, ||p|| <= d_max(v), |atan(y/x)| <= theta(v)), each padded by
    margin_m. The cone is cut into equal slices along x; each slice's half-width is the cone's widest point in it.
    Whatever enters the cone is then inside a mandatory ROI, held in the cache or not."""
    from mmbev.coordinator.criticality import braking_range_m, cone_half_angle_rad
    d, theta = braking_range_m(ego_speed_mps, cfg), cone_half_angle_rad(ego_speed_mps, cfg)
    edges = np.linspace(0.0, d, pieces + 1)
    x_widest = d * np.cos(theta)  # where the straight edge meets the arc: the cone's widest point, d sin(theta)
    rows = []
    for x0, x1 in zip(edges[:-1], edges[1:]):
        if x1 <= x_widest:
            half = x1 * np.tan(theta)
        elif x0 >= x_widest:
            half = np.sqrt(max(d * d - x0 * x0, 0.0))
        else:
            half = d * np.sin(theta)
        rows.append([(x0 + x1) / 2, 0.0, (x1 - x0) + 2 * margin_m, 2 * (half + margin_m), 0.0])
    return np.asarray(rows, dtype=float)


def threat_corridor_rois(ego_speed_mps: float, cfg: CriticalityConfig, margin_m: float, pieces: int = 4,
                         reach_m: float = np.inf, phase: int = 0, revisit: int = 1) -> np.ndarray:
    """(M, 5) LiDAR ROI rows (cx, cy, length, width, yaw; ego frame) covering the threat corridor: every position
    from which a road user of either class group, moving at most its plausible lateral / longitudinal speed
    (cfg.corridor_*), could come within R_coll of the ego -- going straight on at its speed -- within the group's
    tau. That is the union over t in [0, tau] of |x - v t| <= R + u t, |y| <= R + w t; each of `pieces` time slices
    [t_a, t_b] is bounded by the x range that union spans over the slice, (v - u) t - R to (v + u) t + R at its
    ends, and by its half-width at t_b, so the rows cover the union (and no more along x: at 27 m/s a car at
    40 m/s reaches 35 m back, not the grid's 51). Computed from the ego speed and
    the thresholds alone (no detections): an object the full frame never saw lies in it before it can be
    safety-critical. Rows are clipped to |x| <= reach_m (the BEV grid) and padded by margin_m. Empty when
    cfg.corridor_enabled is off.

    Scheduled (revisit > 1): the vulnerable group's part (tau 1.5 s, the short horizon) is in every phase; the
    motorized group's (tau 2.5 s, as long as the grid) is cut into `revisit` equal bands along x, front first,
    and phase k holds band k % revisit -- so each place of the corridor is decoded at least every `revisit`
    steps (0.2 s at the lane's 10 Hz with 2), at about half the cost."""
    v = max(float(ego_speed_mps), 0.0)
    if not cfg.corridor_enabled:
        return np.zeros((0, 5))
    rows = []
    r = cfg.collision_radius_m
    for tau, lat, lon in ((cfg.tau_vulnerable_s, cfg.corridor_vulnerable_lateral_mps,
                           cfg.corridor_vulnerable_longitudinal_mps),
                          (cfg.tau_motorized_s, cfg.corridor_motorized_lateral_mps,
                           cfg.corridor_motorized_longitudinal_mps)):
        if tau <= 0:
            continue
        edges = np.linspace(0.0, tau, pieces + 1)
        group = []
        for ta, tb in zip(edges[:-1], edges[1:]):
            # the union over t in [ta, tb] of [(v - u) t - R, (v + u) t + R]: each end is linear in t
            x0 = max(min((v - lon) * ta, (v - lon) * tb) - r, -reach_m)
            x1 = min(max((v + lon) * ta, (v + lon) * tb) + r, reach_m)
            if x1 > x0:
                group.append((x0, x1, r + lat * tb))
        if revisit > 1 and tau == cfg.tau_motorized_s and group:
            lo, hi = min(g[0] for g in group), max(g[1] for g in group)
            k = int(phase) % int(revisit)
            b1 = hi - k * (hi - lo) / revisit  # band k, counted from the front
            b0 = b1 - (hi - lo) / revisit
            group = [(max(x0, b0), min(x1, b1), half) for x0, x1, half in group if min(x1, b1) > max(x0, b0)]
        rows += [[(x0 + x1) / 2, 0.0, (x1 - x0) + 2 * margin_m, 2 * (half + margin_m), 0.0]
                 for x0, x1, half in group]
    return np.asarray(rows, dtype=float).reshape(-1, 5)


def rank_objects(criticality: Criticality, distances_m: np.ndarray) -> np.ndarray:
    """Object indices: mandatory first, then TTC ascending (inf last), then distance ascending."""
    return np.lexsort((np.asarray(distances_m, dtype=float), criticality.ttc_s, ~criticality.mandatory))


def _image_sizes(rig: Rig) -> dict:
    sizes = {}
    for cam in rig.cameras:
        s = rig[cam]
        if s.intrinsic is None or s.width <= 0 or s.height <= 0:
            raise ValueError(f"camera {cam} has no intrinsic or image size in the rig")
        sizes[cam] = (int(s.width), int(s.height))
    return sizes


def full_frame_rois(rig: Rig, reason: str, dt_s: float = 0.0) -> RoiSet:
    return RoiSet(full_frame=True, reason=reason, image_sizes=_image_sizes(rig), dt_s=dt_s)


@dataclass(frozen=True)
class DecodeBudget:
    """What an ROI frame's sparse decode may cost: the BEV cells its windows' spans (each window plus context_cells
    on every side, coordination.window_span) may cover, as a share of the model's grid (`grid`: any object
    with size and to_cell(xy), e.g. core.geometry.BevGrid). The decode, the LiDAR encoder's span-only branch
    and the camera crops all follow the ROIs this admits, so each stage's cost follows the decoded area."""
    grid: object
    context_cells: int
    fraction: float

    @property
    def cells(self) -> int:
        return int(self.fraction * self.grid.size * self.grid.size)

    def span_mask(self, roi_row) -> np.ndarray:
        """(size, size) bool: the cells one LiDAR ROI's window span covers (roi_windows' window of the row, pad 1,
        plus the context, clipped to the grid)."""
        n, m = self.grid.size, int(self.context_cells)
        out = np.zeros((n, n), dtype=bool)
        for x0, x1, y0, y1 in roi_windows(np.asarray(roi_row, float).reshape(1, 5), self.grid, context_cells=m):
            out[max(0, x0 - m):min(n, x1 + m), max(0, y0 - m):min(n, y1 + m)] = True
        return out


def select_rois(cache: ObjectCache, ego_to_global, target_stamp_ns: int, ego_velocity_global, rig: Rig,
                criticality_cfg: CriticalityConfig, params: RoiConfig,
                decode: Optional[DecodeBudget] = None) -> RoiSet:
    """The ROIs of the frame at target_stamp_ns, whose ego pose (ego -> global) is ego_to_global. decode: the
    sparse decode's cell budget (DecodeBudget; None: none). Mandatory ROIs (the braking cone, mandatory objects)
    are always kept and spend it first; optional ones are admitted in rank order while their window spans' union
    fits (shrunk first), the rest dropped: not decoded, not cropped, coasted by the fusion head's tracker until a
    keyframe or a later ROI frame sees them (roi.coast_max_s)."""
    sizes = _image_sizes(rig)
    if len(cache) == 0:
        return full_frame_rois(rig, "empty detection cache: full-frame pass")
    objs = to_target_ego(cache, ego_to_global, target_stamp_ns, ego_velocity_global)
    if objs.dt_s > params.max_extrapolation_s:
        return full_frame_rois(rig, f"cache is {objs.dt_s:.2f} s old (> {params.max_extrapolation_s} s): "
                                    "full-frame pass", objs.dt_s)
    speed = float(np.hypot(*_ego_velocity(ego_velocity_global)))
    crit = classify(objs.centers_next, objs.velocities_rel, list(objs.class_names), speed, criticality_cfg)
    distance = np.hypot(objs.centers_next[:, 0], objs.centers_next[:, 1])
    order = rank_objects(crit, distance)
    mandatory = crit.mandatory

    kept, dropped, optional_count = [], [], 0
    for i in order:
        if mandatory[i]:
            kept.append(i)
        elif optional_count < params.max_optional_rois:
            kept.append(i)
            optional_count += 1
        else:
            dropped.append(int(i))
    rank_of = {int(i): r for r, i in enumerate(order)}

    full_rois = swept_bev_rois(objs.centers_now, objs.centers_next, objs.sizes_wlh, objs.yaws,
                               params.lidar_margin_m)
    tight_rois = swept_bev_rois(objs.centers_now, objs.centers_next, objs.sizes_wlh, objs.yaws, 0.0)
    cone = braking_cone_rois(speed, criticality_cfg, params.cone_margin_m) if params.cone_rois else np.zeros((0, 5))
    covered = None
    if decode is not None:  # the mandatory spans first: always decoded, they spend the budget before any optional
        covered = np.zeros((decode.grid.size,) * 2, dtype=bool)
        for row in list(cone) + [full_rois[i] for i in kept if mandatory[i]]:
            covered |= decode.span_mask(row)

    def fits(row) -> bool:
        nonlocal covered
        if covered is None:
            return True
        grown = covered | decode.span_mask(row)
        if int(grown.sum()) > decode.cells:
            return False
        covered = grown
        return True

    lidar, area_used, over_budget = [], 0.0, []
    for i in kept:
        area_full = full_rois[i, 2] * full_rois[i, 3]
        if mandatory[i] or (area_used + area_full <= params.max_lidar_area_m2 and fits(full_rois[i])):
            lidar.append(LidarRoi(tuple(float(v) for v in full_rois[i]), int(i), rank_of[int(i)], bool(mandatory[i])))
            area_used += area_full
            continue
        area_tight = tight_rois[i, 2] * tight_rois[i, 3]
        if area_used + area_tight <= params.max_lidar_area_m2 and fits(tight_rois[i]):
            lidar.append(LidarRoi(tuple(float(v) for v in tight_rois[i]), int(i), rank_of[int(i)], False, True))
            area_used += area_tight
        elif decode is not None:
            over_budget.append(int(i))
    if over_budget:  # not decoded this frame: no camera crop either (the fusion head coasts their tracks)
        shed = set(over_budget)
        kept = [i for i in kept if int(i) not in shed]
        dropped += over_budget

    for row in cone:  # the cone itself, last in rank: mandatory, never shed, index -1 (no cached object)
        lidar.append(LidarRoi(tuple(float(v) for v in row), -1, len(order), True))

    cameras = {}
    corners = [swept_corners(objs.centers_now[i], objs.centers_next[i], objs.sizes_wlh[i], objs.yaws[i])
               for i in range(len(cache))]
    eps = params.camera_margin_px
    for cam, (width, height) in sizes.items():
        calib = rig[cam]
        ego_to_cam = calib.ego_to_sensor
        budget_px = params.camera_area_fraction * width * height
        rois, boxes_kept = [], []
        for i in kept:
            raw = project_hull_bbox(corners[i], ego_to_cam, calib.intrinsic, params.near_plane_m)
            if raw is None:
                continue
            tight = np.array([max(raw[0], 0.0), max(raw[1], 0.0), min(raw[2], width), min(raw[3], height)])
            if tight[2] <= tight[0] or tight[3] <= tight[1]:
                continue  # the camera does not see this object
            padded = np.array([max(tight[0] - eps, 0.0), max(tight[1] - eps, 0.0),
                               min(tight[2] + eps, width), min(tight[3] + eps, height)])
            if mandatory[i]:
                choice, shrunk = padded, False
            elif bbox_area(boxes_kept + [padded]) <= budget_px:
                choice, shrunk = padded, False
            elif bbox_area(boxes_kept + [tight]) <= budget_px:
                choice, shrunk = tight, True
            else:
                continue
            boxes_kept.append(choice)
            rois.append(CameraRoi(tuple(float(v) for v in choice), int(i), rank_of[int(i)], bool(mandatory[i]),
                                  shrunk))
        if rois:
            cameras[cam] = tuple(rois)

    n_mand = int(mandatory.sum())
    reason = (f"{len(cache)} cached objects, {n_mand} mandatory; {len(lidar)} LiDAR ROIs, "
              f"{sum(len(v) for v in cameras.values())} camera ROIs on {len(cameras)} cameras"
              + (f"; {len(dropped) - len(over_budget)} optional objects over the count limit dropped"
                 if len(dropped) > len(over_budget) else "")
              + (f"; {len(over_budget)} over the decode budget ({decode.fraction:.0%} of the grid) shed"
                 if over_budget else ""))
    return RoiSet(full_frame=False, reason=reason, image_sizes=sizes, lidar=tuple(lidar), cameras=cameras,
                  criticality=crit, ranking=tuple(int(i) for i in order), dropped=tuple(dropped), dt_s=objs.dt_s)


# ------------------------------------------------------------------------------------- change metrics

def _mask_iou_change(a: np.ndarray, b: np.ndarray) -> float:
    union = np.count_nonzero(a | b)
    if union == 0:
        return 0.0
    return 1.0 - np.count_nonzero(a & b) / union


def transform_lidar_rois(rois, transform: np.ndarray) -> np.ndarray:
    """ROI rows moved by a planar-dominant 4x4 transform (e.g. previous ego frame -> current ego frame)."""
    boxes = _as_rois(rois).copy()
    t = _check_transform(transform)
    xy = np.column_stack([boxes[:, :2], np.zeros(len(boxes))])
    boxes[:, :2] = transform_points(t, xy)[:, :2]
    boxes[:, 4] = boxes[:, 4] + _yaw_of(t)
    return boxes


def lidar_roi_change(previous, current, previous_to_current: Optional[np.ndarray] = None,
                     cell_m: float = 0.5, range_m: float = 60.0) -> float:
    """Delta ROI_L in [0, 1]: 1 - IoU of the two ROI unions rasterised on a BEV grid (|x|, |y| <= range_m).
    previous_to_current moves the previous ROIs into the current ego frame, so ego motion alone is no change.
    Both empty -> 0; one empty -> 1."""
    if cell_m <= 0 or range_m <= 0:
        raise ValueError(f"cell_m and range_m must be positive, got {cell_m}, {range_m}")
    prev = _as_rois(previous)
    if previous_to_current is not None:
        prev = transform_lidar_rois(prev, previous_to_current)
    cur = _as_rois(current)
    axis = np.arange(-range_m + cell_m / 2, range_m, cell_m)
    gx, gy = np.meshgrid(axis, axis, indexing="ij")
    grid = np.column_stack([gx.ravel(), gy.ravel()])
    return _mask_iou_change(points_in_lidar_rois(grid, prev), points_in_lidar_rois(grid, cur))


def camera_roi_change(previous: Mapping, current: Mapping, image_sizes: Mapping, cell_px: int = 16) -> float:
    """Delta ROI_C in [0, 1]: 1 - IoU of the camera ROI unions over all cameras, rasterised at cell_px.
    previous / current map camera -> (K, 4) pixel boxes. Both empty -> 0; one empty -> 1."""
    if cell_px < 1:
        raise ValueError(f"cell_px must be >= 1, got {cell_px}")
    unknown = (set(previous) | set(current)) - set(image_sizes)
    if unknown:
        raise ValueError(f"ROIs for cameras without an image size: {sorted(unknown)}")
    masks_prev, masks_cur = [], []
    for cam, (width, height) in image_sizes.items():
        us = np.arange(cell_px / 2, width, cell_px)
        vs = np.arange(cell_px / 2, height, cell_px)
        for source, out in ((previous, masks_prev), (current, masks_cur)):
            m = np.zeros((len(us), len(vs)), dtype=bool)
            for u0, v0, u1, v1 in np.asarray(source.get(cam, ()), dtype=float).reshape(-1, 4):
                m |= ((us >= u0) & (us <= u1))[:, None] & ((vs >= v0) & (vs <= v1))[None, :]
            out.append(m.ravel())
    if not masks_prev:
        return 0.0
    return _mask_iou_change(np.concatenate(masks_prev), np.concatenate(masks_cur))


def bev_footprints(cache: ObjectCache, ego_to_global) -> np.ndarray:
    """(N, 5) unpadded BEV rectangles of the cached boxes in an ego frame: the clusters whose shift the
    speed + cluster-shift keyframe policy measures (with lidar_roi_change)."""
    g2e = invert_transform(_check_transform(ego_to_global))
    centers = transform_points(g2e, cache.centers)
    yaws = cache.yaws - _yaw_of(np.asarray(ego_to_global, dtype=float))
    return np.column_stack([centers[:, :2], cache.sizes_wlh[:, 1], cache.sizes_wlh[:, 0], yaws]).reshape(-1, 5)


# What one more decode window costs beyond its cells (the per-call overhead of the convolutions), in cells: about a
# millisecond on a CPU core, where a cell costs ~7 us
WINDOW_OVERHEAD_CELLS = 128


def _disjoint_cover(wins: list) -> list:
    """Cell rectangles [x0, x1, y0, y1) -> disjoint rectangles whose union is theirs: x strips between every
    rectangle's x edges, each the union of the y intervals crossing it, then equal neighbouring strips joined."""
    xs = sorted({v for w in wins for v in w[:2]})
    strips = []
    for a, b in zip(xs[:-1], xs[1:]):
        ivs = sorted((w[2], w[3]) for w in wins if w[0] <= a and w[1] >= b)
        run: list = []
        for y0, y1 in ivs:
            if run and y0 <= run[-1][1]:
                run[-1][1] = max(run[-1][1], y1)
            else:
                run.append([y0, y1])
        strips += [[a, b, y0, y1] for y0, y1 in run]
    out: list = []
    for st in sorted(strips, key=lambda r: (r[2], r[3], r[0])):
        if out and out[-1][2:] == st[2:] and out[-1][1] == st[0]:
            out[-1][1] = st[1]
        else:
            out.append(st)
    return out


def roi_windows(rois: np.ndarray, grid, pad_cells: int = 1, context_cells: int = 14) -> list:
    """BEV ROIs (M, 5: cx, cy, length, width, yaw; ego frame) -> cell windows (ix0, ix1, iy0, iy1) covering them
    (axis-aligned bounds of each rotated rectangle plus pad_cells), clipped to the grid. Empty when there are no
    ROIs. The rectangles' union is first cut into disjoint rectangles (_disjoint_cover: a wedge such as the braking
    cone, or the cone under the wider corridor, is not decoded as its bounding box, and no cell twice). Each window
    is decoded with context_cells of context around it, so what a window costs is the area of that span, plus
    WINDOW_OVERHEAD_CELLS; two windows merge into their bounding window whenever its span costs no more than their
    two (overlapping contexts, neighbours in a row), the biggest saving first. `grid` is any object
    with `size` and `to_cell(xy)` (camera_bev.BevGrid)."""
    rois = np.asarray(rois, dtype=float).reshape(-1, 5)
    n = grid.size
    wins = []
    for cx, cy, length, width, yaw in rois:
        c, s_ = abs(np.cos(yaw)), abs(np.sin(yaw))
        ex, ey = 0.5 * (length * c + width * s_), 0.5 * (length * s_ + width * c)
        x0, y0 = grid.to_cell(np.array([cx - ex, cy - ey])) - pad_cells
        x1, y1 = grid.to_cell(np.array([cx + ex, cy + ey])) + 1 + pad_cells
        x0, y0, x1, y1 = max(0, x0), max(0, y0), min(n, x1), min(n, y1)
        if x1 > x0 and y1 > y0:
            wins.append([int(x0), int(x1), int(y0), int(y1)])
    if len(wins) < 2:
        return [tuple(w) for w in wins]
    w = np.array(_disjoint_cover(wins), dtype=np.int64)
    m = int(context_cells)

    def span_area(a):  # a: (..., 4) windows -> the cells their decode computes
        return ((np.minimum(n, a[..., 1] + m) - np.maximum(0, a[..., 0] - m))
                * (np.minimum(n, a[..., 3] + m) - np.maximum(0, a[..., 2] - m)))
    while len(w) > 1:
        merged = np.stack([np.minimum.outer(w[:, 0], w[:, 0]), np.maximum.outer(w[:, 1], w[:, 1]),
                           np.minimum.outer(w[:, 2], w[:, 2]), np.maximum.outer(w[:, 3], w[:, 3])], axis=-1)
        own = span_area(w)
        saving = own[:, None] + own[None, :] + WINDOW_OVERHEAD_CELLS - span_area(merged)
        np.fill_diagonal(saving, -1)
        i, j = np.unravel_index(int(np.argmax(saving)), saving.shape)
        if saving[i, j] < 0:
            break
        w[i] = merged[i, j]
        w = np.delete(w, j, axis=0)
    return [tuple(int(v) for v in r) for r in w]
