"""MM-BEV inside the mesh: the pure logic the services share (coordinator, sync, encoders, fusion head) and the
offline benchmark runs through the same functions. No transport here.

- effective_planner_params(cfg): the config's planner section shaped by the pipeline switches (pipeline.adaptive,
  pipeline.lowres): a non-adaptive configuration has one sweep count (pipeline.sweeps) and a budget nothing exceeds;
  lowres "off" keeps one full resolution level, "always" one reduced level for the optional crops.
- CoordinatorCore: the ObjectCache of the last (tracked, global-frame) detections, the KeyframeScheduler, the
  BudgetPlanner fed with the stage latencies measured in the detections' frame meta, and the plan for the next frame
  (ROIs from the cache extrapolated by v*dt to the predicted stamp of the next frame, in its predicted ego frame).
  pipeline.roi off: every plan is a full-frame pass (the knobs still come from the planner).
- plan_for_bundle: the plan moved from the predicted ego frame into the bundle's actual ego frame (sync).
- lidar_keep_mask: ROI-aware point selection (points in LiDAR ROIs kept, outside ones with rho_out).
- camera_crops: the plan's camera ROIs as one shared crop shape (crops.plan_camera_crops) over a sub-rig of
  the ROI cameras, so the backbone batch holds only cameras that have work.
- mandatory_mask: which decoded boxes form the mandatory set (inside a mandatory LiDAR ROI, or mandatory now).
- select_sweeps: the newest k sweeps of a compensated multi-sweep cloud (dt column), and the far points of older ones
  (range-split sweeps: the plan's far_sweeps beyond far_range_m).
"""
from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, replace
from typing import Mapping, Optional, Sequence

import numpy as np

from mmbev.coordinator.criticality import classify
from mmbev.coordinator.crops import CropPlan, plan_camera_crops
from mmbev.core.geometry import (BevGrid, beyond_range, invert_transform, make_transform, quat_to_yaw, rotmat_to_quat,
                                 transform_points)
from mmbev.config.schema import PlannerConfig
from mmbev.coordinator.planner import SWEEP_PERIOD_S, BudgetPlanner, KeyframeScheduler, LatencyModel, Plan
from mmbev.coordinator.roi import (SCAN_ROI_INDEX, DecodeBudget, LidarRoi, ObjectCache, RoiSet, bev_footprints, braking_cone_rois, camera_roi_change, full_frame_rois,
                  lidar_roi_change, points_in_lidar_rois, roi_windows, select_rois, transform_lidar_rois)
from mmbev.core.sensors import Rig
from mmbev.transport.records import check_plan



def effective_planner_params(cfg) -> PlannerConfig:
    pc, pl = cfg.pipeline, cfg.planner
    levels = [float(v) for v in pl.resolution_levels]
    slow_sparse = float(pl.slow_sparse_resolution)
    if pc.lowres == "off":
        levels, slow_sparse = levels[:1], levels[0]
    elif pc.lowres == "always":
        levels, slow_sparse = levels[-1:], levels[-1]
    if pc.adaptive:  # pipeline.sweeps (live) caps what the context and the budget may ask for
        budget, smax = pl.budget_ms, min(pl.sweeps_max, pc.sweeps)
        smin = min(pl.sweeps_min, smax)
    else:
        budget, smax, smin = 10000.0, pc.sweeps, pc.sweeps
    return PlannerConfig.model_validate(dict(
        pl.model_dump(), budget_ms=budget, sweeps_max=smax, sweeps_min=smin, resolution_levels=levels,
        slow_sparse_resolution=slow_sparse,
        # the cap needs the movers' speeds, which only the temporal-ROI cache knows; the dense and
        # scheduler-only baselines keep BEVFusion's fixed sweep count
        max_smear_m=pl.max_smear_m if pc.roi else 0.0))


def lane_active(cfg) -> bool:
    """Whether the mandatory lane runs (lane.enabled with the learned detector): it then publishes the mandatory set
    and decodes the braking cone at sensor rate, so the full frame does neither."""
    return bool(cfg.lane.enabled and cfg.detector.kind == "learned")


def effective_roi_params(cfg):
    """The config's roi section as the selector applies it: with the mandatory lane on, the full frame's ROIs hold
    no braking-cone pieces. The lane decodes the cone at sensor rate and publishes what is in it; decoding the
    empty cone again on every ROI frame spent most of the decode budget at speed (at 30 m/s the cone's windows
    cover a quarter of the grid). The mandatory objects the cache knows keep their ROIs, and keyframes decode
    the whole grid."""
    if lane_active(cfg) and cfg.roi.cone_rois:
        return cfg.roi.model_copy(update={"cone_rois": False})
    return cfg.roi


def mover_speed(cache: ObjectCache, ego_speed_mps: float) -> float:
    """The speed the motion-smear cap plans for: the fastest cached detection (global frame), and at least the
    ego's own, since traffic the cache has not caught yet (a miss, a car just in range) moves with the road."""
    fastest = float(np.hypot(*cache.velocities.T).max()) if len(cache) else 0.0
    return max(fastest, float(ego_speed_mps))


def pose_matrix(t, q) -> np.ndarray:
    return make_transform(np.asarray(t, dtype=float), np.asarray(q, dtype=float))


def predict_pose(ego_to_global: np.ndarray, velocity_global, yaw_rate: float, dt_s: float) -> np.ndarray:
    """The ego pose dt_s later at constant velocity and yaw rate."""
    out = np.array(ego_to_global, dtype=float)
    v = np.asarray(velocity_global, dtype=float).reshape(-1)
    out[:2, 3] += v[:2] * dt_s
    a = float(yaw_rate) * dt_s
    c, s = math.cos(a), math.sin(a)
    out[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ out[:3, :3]
    return out


def pose_tq(m: np.ndarray) -> tuple:
    return [float(v) for v in m[:3, 3]], [float(v) for v in rotmat_to_quat(m[:3, :3])]


# The learned model's BEV grid (mmbev.model.bevfusion.NetworkConfig.grid of the shipped weights): the cells the
# decode budget counts. The coordinator loads no model; CoordinatorCore.decode_grid takes another where one runs.
MODEL_BEV_GRID = BevGrid(cell_m=0.8, range_m=51.2)

STAGE_KEYS = {"lidar": "lidar_encoder", "camera": "camera_encoder", "fusion": "fusion"}


@dataclass
class CoordinatorStep:
    plan: Plan
    meta: dict  # the published plan: plan.to_dict() plus plan_id, target pose/stamp, ego motion, ROI counts
    rois: RoiSet


class CoordinatorCore:
    """See the module docstring. One instance per coordinator (and per configuration in the offline bench)."""

    def __init__(self, cfg, rig: Rig, latency: Optional[LatencyModel] = None):
        self.cfg = cfg
        self.rig = rig
        self.roi_params = effective_roi_params(cfg)
        self.planner = BudgetPlanner(effective_planner_params(cfg), cfg.sync_group,
                                     latency if latency is not None else LatencyModel(cfg.planner))
        self.keyframes = KeyframeScheduler(cfg.keyframe)
        self.reconfigured = 0
        self.cache = ObjectCache.empty()
        self.plans: "OrderedDict[int, Plan]" = OrderedDict()
        self.next_id = 0
        self._prev: Optional[dict] = None  # previous plan's ROIs and pose (change metrics)
        self.points_per_sweep: Optional[float] = None
        self.roi_point_fraction: Optional[float] = None
        self.observed = 0
        self.decode_grid = MODEL_BEV_GRID
        self.coast_age_s: Optional[float] = None  # the newest full frame's oldest coasted track (observe)
        self.scan_part = 0  # the rolling scan's next stripe (keyframe.rolling_parts)

    def configure(self, cfg) -> bool:
        """Take the config in force now (config.live.LiveConfig.poll() of this frame): everything built from the old
        one (ROI thresholds, the planner's knobs and sync window, the keyframe policy) follows it at the next plan.
        What was learnt (latency model, detection cache, keyframe phase) is kept. True when something changed."""
        if cfg is self.cfg or cfg == self.cfg:
            self.cfg = cfg
            return False
        self.cfg = cfg
        self.roi_params = effective_roi_params(cfg)
        self.planner.params, self.planner.sync = effective_planner_params(cfg), cfg.sync_group
        self.keyframes.params = cfg.keyframe
        self.reconfigured += 1
        return True

    def decode_budget(self) -> Optional[DecodeBudget]:
        """The ROI frames' decode budget (roi.decode_budget_fraction of the model's BEV grid, with the decode's own
        context), or None when ROI frames decode densely or the budget is the whole grid."""
        cfg = self.cfg
        if not (cfg.pipeline.roi and cfg.pipeline.sparse_decode) or cfg.roi.decode_budget_fraction >= 1.0:
            return None
        return DecodeBudget(self.decode_grid, cfg.pipeline.decode_context_cells, cfg.roi.decode_budget_fraction)

    # ---------------------------------------------------------------- inputs
    def update_cache(self, boxes_global: Sequence, stamp_ns: int) -> None:
        self.cache = ObjectCache.from_boxes(list(boxes_global), int(stamp_ns))

    def observe(self, meta: Mapping) -> bool:
        """A finished frame's meta (stage_s seconds, plan_id, lidar point counts): the measured stage times go into
        the planner's latency model against the work of the plan the frame ran under. False when that plan is not
        known (an older coordinator's, or none)."""
        plan = self.plans.get(meta.get("plan_id"))
        stage = meta.get("stage_s") or {}
        pts, sweeps = meta.get("lidar_points"), meta.get("sweeps")
        if pts and sweeps:
            pps = float(pts) / max(int(sweeps), 1)
            self.points_per_sweep = pps if self.points_per_sweep is None else 0.7 * self.points_per_sweep + 0.3 * pps
        age = meta.get("coasted_age_max_s")  # the keyframe policy's coverage check (KeyframeScheduler.decide)
        self.coast_age_s = float(age) if isinstance(age, (int, float)) and math.isfinite(age) else None
        frac = meta.get("roi_point_fraction")
        if frac is not None and 0 <= frac <= 1:
            self.roi_point_fraction = frac if self.roi_point_fraction is None else \
                0.7 * self.roi_point_fraction + 0.3 * float(frac)
        if plan is None:
            return False
        measured = {}
        for name, key in STAGE_KEYS.items():
            v = stage.get(key)
            if v is not None and math.isfinite(v) and v >= 0:
                measured[name] = float(v) * 1e3
        if plan.lidar_only or meta.get("lidar_only"):
            measured.pop("camera", None)
        self.planner.observe(plan, measured)
        self.observed += 1
        return True

    # ---------------------------------------------------------------- the plan
    def plan(self, target_stamp_ns: int, ego_to_global: np.ndarray, ego_velocity_global, ego_speed_mps: float,
             source_frame: int = -1) -> CoordinatorStep:
        cfg = self.cfg
        v_ego = np.asarray(ego_velocity_global, dtype=float).reshape(-1)[:2]
        speed = max(float(ego_speed_mps), 0.0)
        pid = self.next_id
        self.next_id += 1
        if not cfg.pipeline.roi:
            rois = full_frame_rois(self.rig, "pipeline.roi off: every frame a full-frame pass")
            keyframe, key_reason = False, "pipeline.roi off"
        else:
            if len(self.cache) and target_stamp_ns < self.cache.stamp_ns:
                target_stamp_ns = self.cache.stamp_ns
            rois = select_rois(self.cache, ego_to_global, target_stamp_ns, v_ego, self.rig, cfg.criticality,
                               self.roi_params, self.decode_budget())
            d_l = d_c = shift = 0.0
            policy = cfg.keyframe.policy
            if self._prev is not None and policy != "interval":
                prev_to_cur = invert_transform(ego_to_global) @ self._prev["pose"]
                if policy == "roi_change":
                    d_l = lidar_roi_change(self._prev["lidar"], rois.lidar_boxes(), prev_to_cur)
                    d_c = camera_roi_change(self._prev["camera"], _camera_boxes(rois), rois.image_sizes)
                elif len(self.cache) and len(self._prev["cache"]):
                    shift = lidar_roi_change(bev_footprints(self._prev["cache"], ego_to_global),
                                             bev_footprints(self.cache, ego_to_global))
            decision = self.keyframes.decide(cache_empty=len(self.cache) == 0 or rois.full_frame,
                                             delta_roi_lidar=d_l, delta_roi_camera=d_c, ego_speed_mps=speed,
                                             cluster_shift=shift, coast_age_s=self.coast_age_s)
            keyframe, key_reason = decision.keyframe, decision.reason
            self._prev = {"pose": np.array(ego_to_global, dtype=float), "lidar": rois.lidar_boxes(),
                          "camera": _camera_boxes(rois), "cache": self.cache}
            parts = cfg.keyframe.rolling_parts
            if parts >= 2 and not decision.cold:  # (a full-frame ROI set or an empty cache is a cold start)
                # the rolling scan stands in for the full pass: only a cold start is a keyframe
                if keyframe:
                    key_reason = f"{key_reason}: a rolling ROI frame instead (keyframe.rolling_parts {parts})"
                    keyframe = False
                rois = with_scan_part(rois, self.scan_part, parts, self.decode_grid)
                self.scan_part += 1
        context = dict(ego_speed_mps=speed, n_objects=len(self.cache), points_per_sweep=self.points_per_sweep,
                       roi_point_fraction=None if rois.full_frame else self.roi_point_fraction,
                       mover_speed_mps=mover_speed(self.cache, speed) if cfg.pipeline.roi else None)
        plan = self._finish(self.planner.plan(pid, rois, keyframe=keyframe, **context), rois, key_reason)
        meta = self._meta(plan, pid, source_frame, target_stamp_ns, ego_to_global, v_ego, speed, rois)
        if plan.keyframe and not rois.full_frame:
            # A keyframe plan applies to one bundle. Async, the next bundle often goes out before the plan made
            # from the keyframe's detections arrives; it must not rerun the full pass under the same plan (that
            # made two of every five frames full), so the keyframe carries the ROI plan of the same instant for
            # the bundles after it (sync: "then"). Its own id, so its frame times train the latency model
            # against its own work.
            rid = self.next_id
            self.next_id += 1
            after = self._finish(self.planner.plan(rid, rois, keyframe=False, commit=False, **context), rois,
                                 f"after keyframe plan {pid}: its ROI plan until the next plan")
            meta["then"] = self._meta(after, rid, source_frame, target_stamp_ns, ego_to_global, v_ego, speed, rois)
        check_plan(meta, "the coordinator's new plan")  # the one contract its readers check it against
        return CoordinatorStep(plan, meta, rois)

    def _finish(self, plan: Plan, rois: RoiSet, key_reason: str) -> Plan:
        """The planner's plan bounded by the live pipeline section, kept under its id for observe()."""
        cfg = self.cfg
        if plan.slop_s > cfg.pipeline.slop_s:  # pipeline.slop_s bounds the ROI-guided window (sync applies it too)
            plan.slop_s = float(cfg.pipeline.slop_s)
            plan.reasons["slop"] = f"capped at pipeline.slop_s {cfg.pipeline.slop_s:g} s"
        if plan.full_frame:
            # Full passes run the dense camera path at full resolution whatever the ROI-frame resolution is.
            plan.resolution_scale = 1.0
            plan.camera_roi_scales = {c: [1.0] * len(v) for c, v in plan.camera_rois.items()}
            if not plan.lidar_only:
                plan.work["camera"] = sum(w * h for w, h in rois.image_sizes.values()) / 1e6
        plan.reasons["keyframe"] = key_reason
        self.plans[plan.frame] = plan
        while len(self.plans) > 64:
            self.plans.popitem(last=False)
        return plan

    def _meta(self, plan: Plan, pid: int, source_frame: int, target_stamp_ns: int, ego_to_global, v_ego,
              speed: float, rois: RoiSet) -> dict:
        """The published plan: plan.to_dict() plus its id, target pose and stamp, ego motion and ROI counts."""
        cfg = self.cfg
        t, q = pose_tq(ego_to_global)
        meta = plan.to_dict()
        meta.update({
            "plan_id": pid, "source_frame": int(source_frame), "target_stamp_ns": int(target_stamp_ns),
            "target_t": t, "target_q": q, "ego_velocity": [float(v) for v in v_ego], "ego_speed_mps": speed,
            "min_ttc_s": None if not math.isfinite(rois.min_ttc_s) else float(rois.min_ttc_s),
            "roi_enabled": bool(cfg.pipeline.roi), "cached_objects": len(self.cache),
            # the padded braking cone is a mandatory region on every frame (coordination.mandatory_mask), in every
            # configuration alike, so the mandatory score threshold applies there before any cache exists
            "cone_margin_m": float(cfg.roi.cone_margin_m) if cfg.roi.cone_rois else None,
            "lidar_roi_count": len(plan.lidar_rois), "mandatory_roi_count": int(sum(plan.lidar_roi_mandatory)),
            "camera_roi_count": int(sum(len(v) for v in plan.camera_rois.values())) if not plan.full_frame else 0,
            # the metrics' names for the knobs
            "resolution": float(plan.resolution_scale),
        })
        return meta


def _camera_boxes(rois: RoiSet) -> dict:
    return {c: rois.camera_boxes(c) for c in rois.roi_cameras}


# ------------------------------------------------------------------------------------------------ sync side
def scan_part_box(part: int, parts: int, grid) -> tuple:
    """Stripe `part` of `parts` of the BEV grid (BevGrid), along the ego's x axis across its whole width, as a
    LiDAR ROI box (cx, cy, length, width, yaw) in the ego frame; the middle stripes (ahead and behind the ego)
    first, alternating, then outwards."""
    order = sorted(range(parts), key=lambda k: (abs(k + 0.5 - parts / 2.0), -k))
    k = order[part % parts]
    length = 2.0 * grid.range_m / parts
    return (-grid.range_m + length * (k + 0.5), 0.0, length, 2.0 * grid.range_m, 0.0)


def with_scan_part(rois: RoiSet, part: int, parts: int, grid) -> RoiSet:
    """The frame's ROIs with the rolling scan's stripe added as the last, optional LiDAR ROI (no camera ROI: the
    stripe decodes on LiDAR features, with camera features only where the frame's crops reach)."""
    scan = LidarRoi(scan_part_box(part, parts, grid), object_index=SCAN_ROI_INDEX, rank=len(rois.lidar),
                    mandatory=False)
    return replace(rois, lidar=tuple(rois.lidar) + (scan,),
                   reason=f"{rois.reason}; rolling scan stripe {part % parts + 1} of {parts}")


def plan_for_bundle(plan_meta: Optional[Mapping], bundle_ego_to_global: np.ndarray) -> Optional[dict]:
    """The published plan with its LiDAR ROIs moved from the predicted ego frame into the bundle's actual one."""
    if not plan_meta:
        return None
    out = {k: v for k, v in plan_meta.items() if k != "then"}  # the follow-up plan is the sync stage's business
    rois = np.asarray(plan_meta.get("lidar_rois") or [], dtype=float).reshape(-1, 5)
    if len(rois) and "target_t" in plan_meta:
        planned = pose_matrix(plan_meta["target_t"], plan_meta["target_q"])
        moved = transform_lidar_rois(rois, invert_transform(bundle_ego_to_global) @ planned)
        out["lidar_rois"] = [[float(v) for v in r] for r in moved]
    return out


def parse_plan(meta: Optional[Mapping]) -> Optional[dict]:
    """A bundle's plan, checked (Plan.from_dict's rules); None when there is none. ValueError when malformed."""
    if not meta:
        return None
    Plan.from_dict(meta)
    return dict(meta)


def is_roi_frame(plan: Optional[Mapping]) -> bool:
    return bool(plan) and not plan.get("full_frame", True)


def windowed_frame(plan: Optional[Mapping]) -> bool:
    """An ROI frame (not a keyframe or full-frame pass) with LiDAR ROIs: its decode can run on their windows."""
    return is_roi_frame(plan) and not plan.get("keyframe") and bool(plan.get("lidar_rois"))


# ------------------------------------------------------------------------------------------------ LiDAR side
def lidar_keep_mask(points_ego: np.ndarray, plan: Optional[Mapping], rng: np.random.Generator) -> tuple:
    """(keep mask, fraction of points inside the ROIs). Full-frame plan or none: everything. ROI frame: points
    inside any LiDAR ROI (mandatory ones among them: always kept), the others with probability rho_out."""
    n = len(points_ego)
    if not is_roi_frame(plan):
        return np.ones(n, dtype=bool), None
    rois = np.asarray(plan.get("lidar_rois") or [], dtype=float).reshape(-1, 5)
    inside = fast_points_in_rois(points_ego, rois)
    rho = float(plan.get("rho_out", 1.0))
    keep = inside | (rng.random(n) < rho)
    return keep, (float(inside.mean()) if n else 0.0)


def fast_points_in_rois(points: np.ndarray, rois: np.ndarray) -> np.ndarray:
    """points_in_lidar_rois, restricted to the points in the ROIs' bounding boxes first (one vectorised pass)."""
    pts = np.asarray(points)
    if len(rois) == 0 or len(pts) == 0:
        return np.zeros(len(pts), dtype=bool)
    r = 0.5 * np.hypot(rois[:, 2], rois[:, 3])
    lo, hi = (rois[:, :2] - r[:, None]).min(axis=0), (rois[:, :2] + r[:, None]).max(axis=0)
    x, y = pts[:, 0], pts[:, 1]
    cand = np.flatnonzero((x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1]))
    out = np.zeros(len(pts), dtype=bool)
    if cand.size:
        out[cand] = points_in_lidar_rois(pts[cand, :2], rois)
    return out


def select_sweeps(points: np.ndarray, n_sweeps: int, far_sweeps: Optional[int] = None,
                  far_range_m: float = 0.0) -> np.ndarray:
    """The newest n sweeps of a compensated cloud whose column 4 is dt (0 for the newest, -0.05 per sweep); with
    far_sweeps > n and far_range_m > 0, the points beyond far_range_m (x, y from the LiDAR) of the newest far_sweeps
    (the plan's range-split sweeps, planner.far_range_m)."""
    dt = points[:, 4]
    keep = dt > -(n_sweeps - 0.5) * SWEEP_PERIOD_S
    if far_sweeps is not None and far_sweeps > n_sweeps and far_range_m > 0:
        far = ~keep & (dt > -(far_sweeps - 0.5) * SWEEP_PERIOD_S)
        far[far] = beyond_range(points[far], far_range_m)
        keep |= far
    return points if keep.all() else points[keep]


# ----------------------------------------------------------------------------------------------- camera side
@dataclass(frozen=True)
class CameraCrops:
    rig: Rig  # the ROI cameras only (the backbone batch)
    crop_plan: CropPlan
    downsample: int
    pixels_fraction: float  # backbone pixels relative to a dense six-camera pass


def camera_crops(plan: Mapping, rig: Rig, cameras_present: Sequence[str], net_hw: tuple, stride: int) -> \
        Optional[CameraCrops]:
    """The ROI frame's crops: per ROI camera the union of its ROI boxes (full-resolution pixels of the rig's
    calibration) in network-input pixels; one shared shape; half resolution when the plan's scale asks for it and no
    crop of the frame holds a mandatory ROI (mandatory crops stay at full fidelity). None: nothing to encode."""
    h, w = net_hw
    chans, rois = [], []
    any_mandatory = False
    for ch in plan.get("cameras", ()):
        boxes = np.asarray(plan.get("camera_rois", {}).get(ch) or [], dtype=float).reshape(-1, 4)
        if ch not in cameras_present or ch not in rig.sensors or not len(boxes):
            continue
        s = w / float(rig[ch].width)
        u0, v0 = boxes[:, 0].min() * s, boxes[:, 1].min() * s
        u1, v1 = boxes[:, 2].max() * s, boxes[:, 3].max() * s
        if u1 - u0 < 1 or v1 - v0 < 1:
            continue
        chans.append(ch)
        rois.append((u0, v0, u1, v1))
        any_mandatory |= any(plan.get("camera_roi_mandatory", {}).get(ch) or [])
    if not chans:
        return None
    down = 2 if float(plan.get("resolution_scale", 1.0)) <= 0.5 and not any_mandatory else 1
    cp = plan_camera_crops(rois, (h, w), stride, down)
    sub = Rig({ch: rig[ch] for ch in chans}, rig.vehicle)
    frac = len(chans) * cp.shape_hw[0] * cp.shape_hw[1] / (down * down) / (len(rig.cameras) * h * w)
    return CameraCrops(sub, cp, down, float(frac))


# ------------------------------------------------------------------------------------------------ fusion side
def mandatory_mask(boxes_ego: Sequence, plan: Optional[Mapping], criticality_cfg) -> np.ndarray:
    """Which decoded boxes (ego frame, velocity in ego axes) form the mandatory set: centre inside a mandatory LiDAR
    ROI of the plan, inside the braking cone padded by the plan's cone_margin_m (on every frame, full passes and a
    cold start included, when roi.cone_rois is on), or mandatory by criticality now (ego motion from the plan;
    none: standing still)."""
    n = len(boxes_ego)
    if n == 0:
        return np.zeros(0, dtype=bool)
    centers = np.array([b.center[:2] for b in boxes_ego], dtype=float).reshape(n, 2)
    out = np.zeros(n, dtype=bool)
    if plan:
        rois = np.asarray(plan.get("lidar_rois") or [], dtype=float).reshape(-1, 5)
        mand = np.asarray(plan.get("lidar_roi_mandatory") or [], dtype=bool)
        if len(rois) and len(mand) == len(rois) and mand.any():
            out |= points_in_lidar_rois(centers, rois[mand])
    v_ego_global = np.asarray((plan or {}).get("ego_velocity") or [0.0, 0.0], dtype=float)[:2]
    speed = float((plan or {}).get("ego_speed_mps") or 0.0)
    margin = (plan or {}).get("cone_margin_m")
    if margin is not None:  # a box the detector places in the cone, whatever criticality its own velocity gives it
        out |= points_in_lidar_rois(centers, braking_cone_rois(speed, criticality_cfg, float(margin)))
    yaw = quat_to_yaw((plan or {}).get("target_q") or [1, 0, 0, 0])
    c, s = math.cos(yaw), math.sin(yaw)
    v_ego = np.array([c * v_ego_global[0] + s * v_ego_global[1], -s * v_ego_global[0] + c * v_ego_global[1]])
    v_obj = np.array([np.nan_to_num(np.asarray(b.velocity, dtype=float))[:2] for b in boxes_ego]).reshape(n, 2)
    crit = classify(centers, v_obj - v_ego, [b.class_name for b in boxes_ego], speed, criticality_cfg)
    return out | crit.mandatory


def mandatory_first_decode(cfg) -> bool:
    """Whether the fusion head decodes each frame's mandatory windows first and publishes that set before the full
    frame: pipeline.mandatory_first, and only where the mandatory lane (which publishes it at sensor rate from
    its own decode) is off."""
    return bool(cfg.pipeline.mandatory_first) and not lane_active(cfg)


def plan_record(plan: Optional[Mapping]) -> dict:
    """The plan fields a frame record carries (mesh.results.RunCollector, the bench)."""
    if not plan:
        return {"plan_id": None, "plan_keyframe": False, "plan_full_frame": True, "lidar_roi_count": 0,
                "mandatory_roi_count": 0, "camera_roi_count": 0, "roi_cameras": []}
    return {"plan_id": plan.get("plan_id"), "plan_keyframe": bool(plan.get("keyframe")),
            "plan_full_frame": bool(plan.get("full_frame", True)),
            "lidar_roi_count": int(plan.get("lidar_roi_count", len(plan.get("lidar_rois") or []))),
            "mandatory_roi_count": int(plan.get("mandatory_roi_count", 0)),
            "camera_roi_count": int(plan.get("camera_roi_count", 0)),
            "roi_cameras": list(plan.get("cameras") or [])}


def window_span(window, grid_size: int, context_cells: int) -> tuple:
    """The cells a window (ix0, ix1, iy0, iy1) is decoded over: the window plus context_cells on every side,
    clipped to the grid, with even starts and ends (the BEV backbone's stride 2)."""
    x0, x1, y0, y1 = window
    n, m = int(grid_size), int(context_cells)
    ex0, ey0 = max(0, x0 - m) & ~1, max(0, y0 - m) & ~1
    ex1, ey1 = min(n, (x1 + m + 1) & ~1), min(n, (y1 + m + 1) & ~1)
    return ex0, ex1, ey0, ey1


def span_point_mask(points: np.ndarray, spans: list, grid) -> np.ndarray:
    """(N,) bool: the points whose BEV cell lies in one of the cell spans (ex0, ex1, ey0, ey1) of the grid."""
    n = int(grid.size)
    covered = np.zeros((n, n), dtype=bool)  # the spans' cells, then one lookup per point (a 10-sweep cloud of
    for x0, x1, y0, y1 in spans:  # 300k points under 20 spans: 16 ms, where a comparison per span took 46 ms)
        covered[max(0, int(x0)):int(x1), max(0, int(y0)):int(y1)] = True
    cells = grid.to_cell(np.asarray(points)[:, :2])
    ix, iy = cells[:, 0], cells[:, 1]
    inside = (ix >= 0) & (ix < n) & (iy >= 0) & (iy < n)
    keep = np.zeros(len(cells), dtype=bool)
    keep[inside] = covered[ix[inside], iy[inside]]
    return keep


def plan_spans(plan, grid, context_cells: int, mandatory_first: bool) -> Optional[list]:
    """The cell spans an ROI frame's decode reads (window_span of each decode window: the windows the fusion head's
    decode_plan adds, mandatory first or all at once), or None when the frame decodes densely (keyframe, full
    pass, no LiDAR ROIs). The LiDAR encoder computes its features on these spans only."""
    if not windowed_frame(plan):
        return None
    wins = None
    if mandatory_first:
        mand = plan_windows(plan, grid, context_cells, "mandatory")
        if mand:
            wins = mand + (plan_windows(plan, grid, context_cells, "optional") or [])
    if wins is None:
        wins = plan_windows(plan, grid, context_cells, "all")
    if not wins:
        return None
    return [window_span(w, grid.size, context_cells) for w in wins]


def outside_windows(windows: Sequence, grid, t, q):
    """outside(xy) for Tracker.coasting: which global-frame BEV points (N, 2) lie in none of the decoded cell
    windows (ix0, ix1, iy0, iy1) of the grid (BevGrid) of a frame whose ego pose is (t, q)."""
    w = np.asarray(windows, dtype=np.int64).reshape(-1, 4)
    global_to_ego = invert_transform(make_transform(t, q))

    def outside(xy_global) -> np.ndarray:
        xy = np.asarray(xy_global, dtype=float).reshape(-1, 2)
        cells = grid.to_cell(transform_points(global_to_ego, np.column_stack([xy, np.zeros(len(xy))]))[:, :2])
        ix, iy = cells[:, :1], cells[:, 1:]
        inside = ((ix >= w[:, 0]) & (ix < w[:, 1]) & (iy >= w[:, 2]) & (iy < w[:, 3])).any(axis=1)
        return ~inside
    return outside


def plan_windows(plan: Optional[Mapping], grid, context_cells: int, which: str = "all") -> Optional[list]:
    """BEV cell windows (mmbev.coordinator.roi.roi_windows) of the plan's LiDAR ROIs, or None when there is nothing to window.
    which: "all" (ROI frames only: None on a keyframe / full-frame pass), "mandatory" (any frame that has
    mandatory ROIs: they decode first), "optional" (ROI frames: the ROIs the mandatory stage did not decode).
    context_cells: the decode context around each window (SparseDecoder.context_cells); windows merge where one
    span costs no more than two."""
    if which not in ("all", "mandatory", "optional"):
        raise ValueError(f"which must be all, mandatory or optional, got {which!r}")
    if not plan or (which != "mandatory" and not windowed_frame(plan)):
        return None
    rois = np.asarray(plan.get("lidar_rois") or [], dtype=float).reshape(-1, 5)
    if which != "all":
        mand = np.asarray(plan.get("lidar_roi_mandatory") or [], dtype=bool)
        if len(mand) != len(rois):
            mand = np.zeros(len(rois), dtype=bool)
        rois = rois[mand] if which == "mandatory" else rois[~mand]
    return roi_windows(rois, grid, context_cells=int(context_cells)) if len(rois) else None
