"""The latency-aware coordinator's cores (DESIGN section 1, mechanism 3, and the sync-group rules). Pure numpy.

- StageLatencyModel / LatencyModel: an online model per stage of measured time (ms) against the work the plan gave
  it (LiDAR: thousand points processed = sweeps x points per sweep x kept fraction; camera: megapixels processed =
  ROI pixels x scale^2, or whole images on a full-frame pass; fusion: one unit per frame). Exponentially weighted
  least squares t = a + b * work with a forgetting factor, so it follows a change in measured times; residuals are
  clipped at k x the running mean absolute residual so a single stall does not drag the fit. While all the stage's
  recent samples share one work value the slope is unidentifiable and the model scales the mean time in proportion
  to the work.
- BudgetPlanner: per-frame budget. The context picks the preferred knobs (sweeps: sweeps_max when fast, sweeps_min
  when slow or dense; resolution: full, or slow_sparse_resolution when slow and sparse). The motion-smear cap bounds
  the sweeps from above: ego-motion compensation aligns the static world, but a mover at v smears over
  v x (sweeps - 1) x SWEEP_PERIOD_S, so sweeps <= 1 + floor(max_smear_m / (v x SWEEP_PERIOD_S)) for the fastest
  mover the caller knows of (it outranks the budget's floor: a 30 m/s car over ten sweeps is a 13.5 m streak, which
  the detector's ~11 m receptive field reads as a trailer). When the predicted frame
  time, max(LiDAR, camera) + fusion (the two encoders run in parallel), is over budget it sheds in this order:
  1. sweeps, one at a time down to sweeps_min; 2. resolution, down the levels; 3. optional camera ROIs (mandatory
  crops only); 4. LiDAR-only. After a resolution cut freed more time than needed, sweeps grow back into the slack.
  Raising any knob above the previous plan needs grow_headroom spare budget (hysteresis). Mandatory ROIs are never
  dropped: mandatory LiDAR ROIs are in every plan and their points always kept; mandatory camera ROIs stay at full
  resolution whenever the camera runs (LiDAR-only, the last resort, runs no camera at all).
- KeyframeScheduler: the "interval", "roi_change" and "speed_cluster" policies.
- slop_window_s / sync_cameras: the ROI-guided sync group and its slop window.
- Plan: what the coordinator publishes; to_dict / from_dict give plain msgpack-able data.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping, Optional

import numpy as np

from mmbev.config.schema import KeyframeConfig, PlannerConfig, SyncGroupConfig
from mmbev.coordinator.roi import RoiSet, rect_union_area

SWEEP_PERIOD_S = 0.05  # 20 Hz LiDAR: consecutive sweeps of a compensated cloud are this far apart in its dt column

STAGES: tuple[str, ...] = ("lidar", "camera", "fusion")


# ------------------------------------------------------------------------------------------ latency model

class StageLatencyModel:
    """t(work) for one stage from measured (work, ms) pairs; see the module docstring."""

    def __init__(self, params: PlannerConfig):
        self.params = params
        self.samples = 0
        self._w = self._sx = self._sy = self._sxx = self._sxy = 0.0
        self._abs_residual = 0.0

    def observe(self, work: float, ms: float) -> None:
        work, ms = float(work), float(ms)
        if not (math.isfinite(work) and work >= 0 and math.isfinite(ms) and ms >= 0):
            raise ValueError(f"latency sample must be finite and non-negative, got work={work!r}, ms={ms!r}")
        if self.samples >= self.params.min_samples and self._abs_residual > 0:
            predicted = self.predict(work)
            limit = self.params.outlier_factor * self._abs_residual
            residual = ms - predicted
            # the scale follows the raw residual, so a lasting change widens it and is learnt, not clipped forever
            self._abs_residual = 0.8 * self._abs_residual + 0.2 * abs(residual)
            ms = predicted + float(np.clip(residual, -limit, limit))
        elif self.samples >= 1:
            self._abs_residual = 0.8 * self._abs_residual + 0.2 * abs(ms - self._sy / self._w)
        f = self.params.forgetting
        self._w = f * self._w + 1.0
        self._sx = f * self._sx + work
        self._sy = f * self._sy + ms
        self._sxx = f * self._sxx + work * work
        self._sxy = f * self._sxy + work * ms
        self.samples += 1

    def coefficients(self) -> Optional[tuple[float, float]]:
        """(intercept_ms, ms_per_work) of the current fit; None before min_samples."""
        if self.samples < self.params.min_samples:
            return None
        mx, my = self._sx / self._w, self._sy / self._w
        var = max(self._sxx / self._w - mx * mx, 0.0)
        if var <= (self.params.flat_work_rel * max(mx, 1e-12)) ** 2:
            return (0.0, my / mx) if mx > 0 else (my, 0.0)
        slope = max((self._sxy / self._w - mx * my) / var, 0.0)  # more work never predicts less time
        return my - slope * mx, slope

    def predict(self, work: float) -> Optional[float]:
        coef = self.coefficients()
        if coef is None:
            return None
        return max(coef[0] + coef[1] * float(work), 0.0)


class LatencyModel:
    """One StageLatencyModel per stage of STAGES."""

    def __init__(self, params: PlannerConfig):
        self.params = params
        self.stages = {s: StageLatencyModel(params) for s in STAGES}

    def _stage(self, stage: str) -> StageLatencyModel:
        try:
            return self.stages[stage]
        except KeyError:
            raise ValueError(f"unknown stage {stage!r}; stages: {list(STAGES)}") from None

    def observe(self, stage: str, work: float, ms: float) -> None:
        self._stage(stage).observe(work, ms)

    def predict(self, stage: str, work: float) -> Optional[float]:
        return self._stage(stage).predict(work)

    def frame_ms(self, work: Mapping[str, float], lidar_only: bool) -> Optional[float]:
        """Critical path max(LiDAR, camera) + fusion; None while a stage the frame uses has no model."""
        lidar = self.predict("lidar", work["lidar"])
        fusion = self.predict("fusion", work["fusion"])
        camera = 0.0 if lidar_only else self.predict("camera", work["camera"])
        if lidar is None or fusion is None or camera is None:
            return None
        return max(lidar, camera) + fusion


# ------------------------------------------------------------------------------------------------- plan

@dataclass
class Plan:
    """The next frame's plan. Camera boxes are full-resolution pixels (u0, v0, u1, v1); LiDAR boxes ego-frame
    rows (cx, cy, length, width, yaw); camera_roi_scales gives each camera ROI's resolution (1.0 when mandatory)."""
    frame: int
    sweeps: int
    resolution_scale: float
    cameras: tuple
    camera_rois: dict  # camera -> list of [u0, v0, u1, v1]
    camera_roi_mandatory: dict  # camera -> list of bool
    camera_roi_scales: dict  # camera -> list of float
    lidar_rois: list  # [[cx, cy, length, width, yaw], ...]
    lidar_roi_mandatory: list  # [bool, ...]
    rho_out: float  # probability of keeping a point outside the LiDAR ROIs
    keyframe: bool
    full_frame: bool  # keyframe or empty cache: all cameras in full, all points
    lidar_only: bool
    slop_s: float
    budget_ms: float
    predicted_ms: Optional[float]  # None while the latency model is still learning
    work: dict  # stage -> work units (what the measured stage times are attributed to)
    reasons: dict = field(default_factory=dict)  # knob -> why it is where it is
    far_sweeps: Optional[int] = None  # sweeps beyond far_range_m (>= sweeps); None: sweeps everywhere
    far_range_m: float = 0.0  # planner.far_range_m when far_sweeps > sweeps

    _FIELDS = ("frame", "sweeps", "resolution_scale", "cameras", "camera_rois", "camera_roi_mandatory",
               "camera_roi_scales", "lidar_rois", "lidar_roi_mandatory", "rho_out", "keyframe", "full_frame",
               "lidar_only", "slop_s", "budget_ms", "predicted_ms", "work", "reasons")

    def to_dict(self) -> dict:
        """Plain lists / floats / bools / strings only (msgpack, JSON)."""
        return {
            "frame": int(self.frame), "sweeps": int(self.sweeps), "resolution_scale": float(self.resolution_scale),
            "cameras": list(self.cameras),
            "camera_rois": {c: [[float(v) for v in b] for b in boxes] for c, boxes in self.camera_rois.items()},
            "camera_roi_mandatory": {c: [bool(m) for m in ms] for c, ms in self.camera_roi_mandatory.items()},
            "camera_roi_scales": {c: [float(s) for s in ss] for c, ss in self.camera_roi_scales.items()},
            "lidar_rois": [[float(v) for v in b] for b in self.lidar_rois],
            "lidar_roi_mandatory": [bool(m) for m in self.lidar_roi_mandatory],
            "rho_out": float(self.rho_out), "keyframe": bool(self.keyframe), "full_frame": bool(self.full_frame),
            "lidar_only": bool(self.lidar_only), "slop_s": float(self.slop_s), "budget_ms": float(self.budget_ms),
            "predicted_ms": None if self.predicted_ms is None else float(self.predicted_ms),
            "work": {k: float(v) for k, v in self.work.items()},
            "reasons": {k: str(v) for k, v in self.reasons.items()},
            "far_sweeps": int(self.sweeps if self.far_sweeps is None else self.far_sweeps),
            "far_range_m": float(self.far_range_m),
        }

    @classmethod
    def from_dict(cls, data: Mapping) -> "Plan":
        """Inverse of to_dict; ValueError naming what is missing or malformed."""
        if not isinstance(data, Mapping):
            raise ValueError(f"plan must be a mapping, got {type(data).__name__}")
        missing = [k for k in cls._FIELDS if k not in data]
        if missing:
            raise ValueError(f"plan is missing {missing}")
        try:
            cameras = tuple(str(c) for c in data["cameras"])
            camera_rois = {str(c): [[float(v) for v in b] for b in boxes] for c, boxes in data["camera_rois"].items()}
            mand = {str(c): [bool(m) for m in ms] for c, ms in data["camera_roi_mandatory"].items()}
            scales = {str(c): [float(s) for s in ss] for c, ss in data["camera_roi_scales"].items()}
            lidar_rois = [[float(v) for v in b] for b in data["lidar_rois"]]
            plan = cls(frame=int(data["frame"]), sweeps=int(data["sweeps"]),
                       resolution_scale=float(data["resolution_scale"]), cameras=cameras, camera_rois=camera_rois,
                       camera_roi_mandatory=mand, camera_roi_scales=scales, lidar_rois=lidar_rois,
                       lidar_roi_mandatory=[bool(m) for m in data["lidar_roi_mandatory"]],
                       rho_out=float(data["rho_out"]), keyframe=bool(data["keyframe"]),
                       full_frame=bool(data["full_frame"]), lidar_only=bool(data["lidar_only"]),
                       slop_s=float(data["slop_s"]), budget_ms=float(data["budget_ms"]),
                       predicted_ms=None if data["predicted_ms"] is None else float(data["predicted_ms"]),
                       work={str(k): float(v) for k, v in data["work"].items()},
                       reasons={str(k): str(v) for k, v in data["reasons"].items()},
                       far_sweeps=int(data.get("far_sweeps", data["sweeps"])),  # both absent in older recordings
                       far_range_m=float(data.get("far_range_m", 0.0)))
        except (TypeError, ValueError, AttributeError) as e:
            raise ValueError(f"malformed plan: {e}") from e
        if any(len(b) != 4 for boxes in camera_rois.values() for b in boxes):
            raise ValueError("malformed plan: camera ROI boxes need 4 values (u0, v0, u1, v1)")
        if any(len(b) != 5 for b in lidar_rois):
            raise ValueError("malformed plan: LiDAR ROI boxes need 5 values (cx, cy, length, width, yaw)")
        for c, boxes in camera_rois.items():
            if len(mand.get(c, ())) != len(boxes) or len(scales.get(c, ())) != len(boxes):
                raise ValueError(f"malformed plan: camera {c} has {len(boxes)} ROIs but mismatched flag/scale lists")
        if len(plan.lidar_roi_mandatory) != len(lidar_rois):
            raise ValueError("malformed plan: lidar_roi_mandatory length differs from lidar_rois")
        if plan.sweeps < 1 or not 0 <= plan.rho_out <= 1 or plan.resolution_scale <= 0:
            raise ValueError(f"malformed plan: sweeps={plan.sweeps}, rho_out={plan.rho_out}, "
                             f"resolution_scale={plan.resolution_scale}")
        if plan.far_sweeps < plan.sweeps or not (math.isfinite(plan.far_range_m) and plan.far_range_m >= 0):
            raise ValueError(f"malformed plan: far_sweeps={plan.far_sweeps} (sweeps={plan.sweeps}), "
                             f"far_range_m={plan.far_range_m}")
        return plan


# ----------------------------------------------------------------------------------------- sync group

def slop_window_s(ego_speed_mps: float, min_ttc_s: float, params: SyncGroupConfig) -> float:
    """clip(min(slop_max, max_displacement / v, ttc_fraction * TTC_min), slop_min, slop_max): a camera frame
    offset by the window moves the scene by at most max_displacement at speed v, and stays a small share of the
    time left before the closest collision. v = 0 or TTC = inf leave that term out."""
    v, ttc = float(ego_speed_mps), float(min_ttc_s)
    if not math.isfinite(v) or v < 0:
        raise ValueError(f"ego speed must be finite and non-negative, got {ego_speed_mps!r}")
    if math.isnan(ttc) or ttc < 0:
        raise ValueError(f"min TTC must be non-negative (inf for none), got {min_ttc_s!r}")
    slop = params.slop_max_s
    if v > 0:
        slop = min(slop, params.max_displacement_m / v)
    if math.isfinite(ttc):
        slop = min(slop, params.ttc_fraction * ttc)
    return float(min(max(slop, params.slop_min_s), params.slop_max_s))


def sync_cameras(rois: RoiSet, keyframe: bool) -> tuple:
    """The sync group: every camera on a keyframe or a full-frame pass, else only cameras that hold a ROI."""
    if keyframe or rois.full_frame:
        return tuple(rois.image_sizes)
    return rois.roi_cameras


# --------------------------------------------------------------------------------------------- keyframes

KEYFRAME_POLICIES = ("interval", "roi_change", "speed_cluster")


@dataclass(frozen=True)
class KeyframeDecision:
    keyframe: bool
    interval: int  # the K in force this frame
    reason: str
    cold: bool = False  # a cold start (the first frame, an empty cache): a full pass under any policy


def speed_cluster_interval(ego_speed_mps: float, cluster_shift: float, params: KeyframeConfig) -> int:
    """K = round(k_max - (k_max - k_min) * clip(max(v / v_ref, shift / shift_ref), 0, 1)), in [k_min, k_max]."""
    v, shift = float(ego_speed_mps), float(cluster_shift)
    if not math.isfinite(v) or v < 0 or not math.isfinite(shift) or not 0 <= shift <= 1:
        raise ValueError(f"need speed >= 0 and cluster shift in [0, 1], got {ego_speed_mps!r}, {cluster_shift!r}")
    urgency = min(max(v / params.speed_for_k_min_mps, shift / params.shift_for_k_min), 1.0)
    return int(round(params.k_max - (params.k_max - params.k_min) * urgency))


class KeyframeScheduler:
    """Decides, frame by frame, whether the frame is a keyframe (a full-scene pass). The first frame is one."""

    def __init__(self, params: KeyframeConfig):
        self.params = params
        self.frames_since_keyframe: Optional[int] = None  # None: no frame yet

    def decide(self, *, cache_empty: bool = False, delta_roi_lidar: float = 0.0, delta_roi_camera: float = 0.0,
               ego_speed_mps: float = 0.0, cluster_shift: float = 0.0,
               coast_age_s: Optional[float] = None) -> KeyframeDecision:
        """coast_age_s: the age of the oldest track the newest full frame coasted (None: none)."""
        p = self.params
        k = p.interval
        if p.policy == "speed_cluster":
            k = speed_cluster_interval(ego_speed_mps, cluster_shift, p)
        if self.frames_since_keyframe is None:
            return self._key(k, "first frame", cold=True)
        if cache_empty:
            return self._key(k, "empty detection cache", cold=True)
        since = self.frames_since_keyframe + 1
        if p.max_coast_age_s > 0 and coast_age_s is not None and coast_age_s > p.max_coast_age_s:
            return self._key(k, f"a coasted track is {coast_age_s:.2f} s old (> keyframe.max_coast_age_s "
                                f"{p.max_coast_age_s:g} s)")
        if since >= k:
            label = "speed/cluster-shift interval" if p.policy == "speed_cluster" else "interval"
            return self._key(k, f"{since} frames since the last keyframe ({label} K={k})")
        if p.policy == "roi_change":
            for name, delta in (("Delta ROI_L", delta_roi_lidar), ("Delta ROI_C", delta_roi_camera)):
                if not math.isfinite(delta) or not 0 <= delta <= 1:
                    raise ValueError(f"{name} must be in [0, 1], got {delta!r}")
                if delta > p.roi_change_threshold:
                    return self._key(k, f"{name} = {delta:.2f} > {p.roi_change_threshold}")
        self.frames_since_keyframe = since
        return KeyframeDecision(False, k, f"{since} of {k} frames since the last keyframe")

    def _key(self, k: int, reason: str, cold: bool = False) -> KeyframeDecision:
        self.frames_since_keyframe = 0
        return KeyframeDecision(True, k, reason, cold)


# ----------------------------------------------------------------------------------------- budget planner

@dataclass(frozen=True)
class _Knobs:
    sweeps: int
    level: int  # index into resolution_levels
    optional_cameras: bool  # optional camera ROIs kept
    lidar_only: bool

    def exceeds(self, other: "_Knobs") -> bool:
        """Any knob gives more service than in `other` (so raising it needs headroom)."""
        return (self.sweeps > other.sweeps or self.level < other.level
                or (self.optional_cameras and not other.optional_cameras)
                or (not self.lidar_only and other.lidar_only))


class BudgetPlanner:
    """Turns the frame's ROIs, keyframe decision and context into a Plan that the latency model predicts fits."""

    def __init__(self, params: PlannerConfig, sync: SyncGroupConfig, latency: Optional[LatencyModel] = None):
        self.params = params
        self.sync = sync
        self.latency = latency if latency is not None else LatencyModel(params)
        self._previous: Optional[_Knobs] = None

    # ---- context preferences
    def preferred_sweeps(self, ego_speed_mps: float, n_objects: int) -> tuple[int, str]:
        p = self.params
        fast = np.clip((ego_speed_mps - p.slow_speed_mps) / (p.fast_speed_mps - p.slow_speed_mps), 0.0, 1.0)
        sparse = np.clip((p.dense_objects - n_objects) / (p.dense_objects - p.sparse_objects), 0.0, 1.0)
        sweeps = p.sweeps_min + int(round((p.sweeps_max - p.sweeps_min) * min(fast, sparse)))
        return sweeps, (f"context: {ego_speed_mps:.1f} m/s, {n_objects} objects -> {sweeps} sweeps "
                        f"({p.sweeps_max} fast, {p.sweeps_min} slow/dense)")

    def smear_cap(self, mover_speed_mps: Optional[float]) -> tuple[Optional[int], str]:
        """The most sweeps that keep a mover at this speed (m/s) within max_smear_m; None when uncapped."""
        p = self.params
        if p.max_smear_m <= 0 or mover_speed_mps is None or not mover_speed_mps > 0:
            return None, ""
        cap = 1 + int(math.floor(p.max_smear_m / (float(mover_speed_mps) * SWEEP_PERIOD_S) + 1e-9))
        if cap >= p.sweeps_max:
            return None, ""
        return cap, (f"motion smear: the fastest mover ({mover_speed_mps:.1f} m/s) streaks <= {p.max_smear_m:g} m "
                     f"over {cap} sweep{'s' if cap > 1 else ''}")

    def preferred_level(self, ego_speed_mps: float, n_objects: int) -> tuple[int, str]:
        p = self.params
        if ego_speed_mps <= p.slow_speed_mps and n_objects <= p.sparse_objects:
            level = p.resolution_levels.index(p.slow_sparse_resolution)
            return level, f"context: slow ({ego_speed_mps:.1f} m/s) and sparse ({n_objects} objects) -> reduced"
        return 0, "context: full resolution"

    # ---- work of a configuration
    def work(self, rois: RoiSet, knobs: _Knobs, full_frame: bool, points_per_sweep: float,
             roi_point_fraction: Optional[float]) -> dict:
        scale = self.params.resolution_levels[knobs.level]
        kept = 1.0
        if not full_frame and roi_point_fraction is not None:
            kept = roi_point_fraction + (1.0 - roi_point_fraction) * self.params.rho_out
        camera_px = 0.0
        if not knobs.lidar_only:
            if full_frame:
                camera_px = sum(w * h for w, h in rois.image_sizes.values()) * scale * scale
            else:
                for cam in rois.roi_cameras:
                    mand = [r.box for r in rois.cameras[cam] if r.mandatory]
                    opt = [r.box for r in rois.cameras[cam] if not r.mandatory] if knobs.optional_cameras else []
                    camera_px += rect_union_area(mand) + rect_union_area(opt) * scale * scale
        return {"lidar": knobs.sweeps * points_per_sweep * kept / 1e3, "camera": camera_px / 1e6, "fusion": 1.0}

    # ---- the plan
    def plan(self, frame: int, rois: RoiSet, *, keyframe: bool, ego_speed_mps: float,
             n_objects: Optional[int] = None, points_per_sweep: Optional[float] = None,
             roi_point_fraction: Optional[float] = None, mover_speed_mps: Optional[float] = None,
             commit: bool = True) -> Plan:
        """mover_speed_mps: the fastest mover's speed (m/s, global frame) for the motion-smear cap; None: no cap.
        commit: False plans without moving the knob hysteresis on (a second plan for the same instant, e.g. the ROI
        plan that follows a keyframe)."""
        p = self.params
        speed = float(ego_speed_mps)
        if not math.isfinite(speed) or speed < 0:
            raise ValueError(f"ego speed must be finite and non-negative, got {ego_speed_mps!r}")
        if roi_point_fraction is not None and not 0 <= roi_point_fraction <= 1:
            raise ValueError(f"roi_point_fraction must be in [0, 1], got {roi_point_fraction!r}")
        pps = p.points_per_sweep if points_per_sweep is None else float(points_per_sweep)
        if not math.isfinite(pps) or pps <= 0:
            raise ValueError(f"points_per_sweep must be positive, got {points_per_sweep!r}")
        n = len(rois.criticality) if n_objects is None and rois.criticality is not None else int(n_objects or 0)
        full_frame = bool(keyframe or rois.full_frame)
        if mover_speed_mps is not None and not (math.isfinite(mover_speed_mps) and mover_speed_mps >= 0):
            raise ValueError(f"mover speed must be finite and non-negative, got {mover_speed_mps!r}")
        pref_sweeps, why_sweeps = self.preferred_sweeps(speed, n)
        floor = p.sweeps_min
        cap, why_cap = self.smear_cap(mover_speed_mps)
        if cap is not None and cap < pref_sweeps:
            pref_sweeps, floor = cap, min(floor, cap)
            why_sweeps = f"{why_sweeps}; {why_cap}"
        pref_level, why_res = self.preferred_level(speed, n)
        levels = range(pref_level, len(p.resolution_levels))

        # Every configuration in shedding order, least shed first.
        ladder = [_Knobs(s, pref_level, True, False) for s in range(pref_sweeps, floor - 1, -1)]
        ladder += [_Knobs(floor, lv, True, False) for lv in levels if lv != pref_level]
        if not full_frame and any(not r.mandatory for rs in rois.cameras.values() for r in rs):
            ladder.append(_Knobs(floor, levels[-1], False, False))
        ladder.append(_Knobs(floor, levels[-1], ladder[-1].optional_cameras, True))

        def predicted(k: _Knobs) -> Optional[float]:
            return self.latency.frame_ms(self.work(rois, k, full_frame, pps, roi_point_fraction), k.lidar_only)

        def fits(k: _Knobs) -> bool:
            t = predicted(k)
            if t is None:
                return True
            limit = p.budget_ms
            if self._previous is not None and k.exceeds(self._previous):
                limit *= 1.0 - p.grow_headroom
            return t <= limit

        untrained = [s for s in STAGES if self.latency.stages[s].coefficients() is None]
        reasons = {}
        chosen = next((k for k in ladder if fits(k)), None)
        over_budget = chosen is None
        if over_budget:
            chosen = ladder[-1]
        if chosen.level != pref_level or not chosen.optional_cameras or chosen.lidar_only:
            # a coarser knob freed time in one jump; give the slack back to sweeps, the first knob shed
            for s in range(pref_sweeps, chosen.sweeps, -1):
                candidate = _Knobs(s, chosen.level, chosen.optional_cameras, chosen.lidar_only)
                if fits(candidate):
                    chosen = candidate
                    break
        t_pred = predicted(chosen)

        if untrained:
            reasons["budget"] = f"no latency model yet for {', '.join(untrained)}: preferred configuration"
        elif over_budget:
            reasons["budget"] = (f"over budget even at the minimum configuration: predicted {t_pred:.1f} ms > "
                                 f"{p.budget_ms:.1f} ms")
        else:
            reasons["budget"] = f"predicted {t_pred:.1f} ms within {p.budget_ms:.1f} ms"
        reasons["sweeps"] = why_sweeps if chosen.sweeps == pref_sweeps else (
            f"{why_sweeps}; shed to {chosen.sweeps} to hold the budget")
        scale = p.resolution_levels[chosen.level]
        reasons["resolution"] = f"{why_res}: {scale:g}" if chosen.level == pref_level else (
            f"{why_res}; shed to {scale:g} after sweeps reached {floor}")
        if full_frame:
            reasons["cameras"] = "keyframe: all cameras, full frame" if keyframe else f"full frame: {rois.reason}"
        elif not chosen.optional_cameras and not chosen.lidar_only:
            reasons["cameras"] = "optional camera ROIs shed after resolution reached its minimum; mandatory kept"
        else:
            reasons["cameras"] = f"ROI cameras only: {rois.reason}"
        reasons["lidar_only"] = ("camera pass dropped: even the minimum camera configuration runs long; "
                                 "mandatory objects covered by LiDAR ROIs" if chosen.lidar_only else "camera runs")
        # range-split sweeps: beyond far_range_m the most the context allows (the near field holds most points)
        far = chosen.sweeps if p.far_range_m <= 0 else max(chosen.sweeps, p.sweeps_max if cap is None else cap)
        if far > chosen.sweeps:
            reasons["far_sweeps"] = f"beyond {p.far_range_m:g} m: {far} sweeps" + (f" ({why_cap})" if cap else "")
        rho = 1.0 if full_frame else p.rho_out
        reasons["rho_out"] = "full pass: all points" if full_frame else f"ROI frame: outside points kept with {rho:g}"
        if commit:
            self._previous = chosen
        return self._build(frame, rois, chosen, keyframe, full_frame, rho, t_pred,
                           self.work(rois, chosen, full_frame, pps, roi_point_fraction), speed, reasons, far)

    def _build(self, frame, rois: RoiSet, knobs: _Knobs, keyframe: bool, full_frame: bool, rho: float,
               t_pred, work, speed, reasons, far_sweeps: int) -> Plan:
        scale = self.params.resolution_levels[knobs.level]
        cam_rois, cam_mand, cam_scale = {}, {}, {}
        if knobs.lidar_only:
            cameras = ()
        elif full_frame:
            cameras = tuple(rois.image_sizes)
            for cam, (w, h) in rois.image_sizes.items():
                cam_rois[cam], cam_mand[cam], cam_scale[cam] = [[0.0, 0.0, float(w), float(h)]], [False], [scale]
        else:
            cameras = sync_cameras(rois, keyframe)
            for cam in cameras:
                kept = [r for r in rois.cameras[cam] if r.mandatory or knobs.optional_cameras]
                cam_rois[cam] = [list(r.box) for r in kept]
                cam_mand[cam] = [r.mandatory for r in kept]
                cam_scale[cam] = [1.0 if r.mandatory else scale for r in kept]
            cameras = tuple(c for c in cameras if cam_rois[c])
            cam_rois = {c: cam_rois[c] for c in cameras}
            cam_mand = {c: cam_mand[c] for c in cameras}
            cam_scale = {c: cam_scale[c] for c in cameras}
        slop = slop_window_s(speed, rois.min_ttc_s, self.sync)
        reasons["slop"] = f"{slop * 1e3:.0f} ms from {speed:.1f} m/s and min TTC {rois.min_ttc_s:.2f} s"
        return Plan(frame=int(frame), sweeps=knobs.sweeps, resolution_scale=scale, cameras=cameras,
                    camera_rois=cam_rois, camera_roi_mandatory=cam_mand, camera_roi_scales=cam_scale,
                    lidar_rois=[list(r.box) for r in rois.lidar], lidar_roi_mandatory=[r.mandatory for r in rois.lidar],
                    rho_out=rho, keyframe=bool(keyframe), full_frame=full_frame, lidar_only=knobs.lidar_only,
                    slop_s=slop, budget_ms=self.params.budget_ms, predicted_ms=t_pred, work=work, reasons=reasons,
                    far_sweeps=int(far_sweeps), far_range_m=float(self.params.far_range_m))

    def observe(self, plan: Plan, measured_ms: Mapping[str, float]) -> None:
        """Feed the stage times measured for a frame run under `plan` (stages absent from measured_ms, e.g. the
        camera on a LiDAR-only frame, are skipped)."""
        unknown = set(measured_ms) - set(STAGES)
        if unknown:
            raise ValueError(f"unknown stages {sorted(unknown)}; stages: {list(STAGES)}")
        for stage, ms in measured_ms.items():
            if stage == "camera" and plan.lidar_only:
                continue
            self.latency.observe(stage, plan.work[stage], ms)
