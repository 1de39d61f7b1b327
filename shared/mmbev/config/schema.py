"""The one configuration schema (pydantic). YAML file first, then environment overrides.

Every section and key can be overridden as MMBEV_<SECTION>__<KEY>=value (e.g. MMBEV_CRITICALITY__D_MIN_M=12).
Every numeric value carries its bounds, so an out-of-range value is refused with the field and the reason.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Literal, Mapping, Optional, Union

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from mmbev.core.geometry import BevGrid
from mmbev.core.sensors import CONFIG_DIR

DEFAULT_CONFIG = CONFIG_DIR / "default.yaml"
ENV_PREFIX = "MMBEV_"


# Schema flags (JSON Schema extensions, visible in GET /v1/config/schema):
# - LIVE ("x-live"): the running services read this value every loop, so a change over the control plane takes
#   effect at the next frame; every other value is read once at process start (a change is stored and announced
#   but needs a restart of the processes that use it).
# - READ_ONLY ("readOnly"): identity, transport and control-plane settings; fixed for a run (YAML / env only),
#   refused by PATCH /v1/config.
LIVE = {"x-live": True}
READ_ONLY = {"readOnly": True}


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class CriticalityConfig(_Section):
    """Geometry-critical braking cone and safety-critical TTC thresholds (DESIGN section 1)."""
    d_min_m: float = Field(10.0, gt=0, le=200, description="Minimum braking-cone range (m)")
    a_brake_mps2: float = Field(6.0, gt=0, le=15, description="Assumed braking deceleration for d_max = v^2/2a (m/s^2)")
    theta_max_deg: float = Field(60.0, gt=0, le=90, description="Cone half-angle at or below speed_low (deg)")
    theta_min_deg: float = Field(15.0, gt=0, le=90, description="Cone half-angle at or above speed_high (deg)")
    speed_low_mps: float = Field(2.0, ge=0, le=60, description="Speed at which the cone is widest (m/s)")
    speed_high_mps: float = Field(20.0, gt=0, le=80, description="Speed at which the cone is narrowest (m/s)")
    tau_vulnerable_s: float = Field(1.5, ge=0, le=20, description="TTC threshold, pedestrians and cycles (s)")
    tau_motorized_s: float = Field(2.5, ge=0, le=20, description="TTC threshold, motorized classes (s)")
    collision_radius_m: float = Field(2.5, gt=0, le=20, description="R_coll: closest approach that counts as a collision (m)")
    corridor_enabled: bool = Field(
        True, description="The mandatory lane also decodes the threat corridor: wherever a road user at its group's "
                          "plausible speeds could come within R_coll of the ego within its tau (ego state and these "
                          "thresholds alone: no detections), so a threat enters the lane before any full frame saw it")
    corridor_vulnerable_lateral_mps: float = Field(3.0, ge=0, le=15, description="Corridor: plausible speed across "
                                                   "the ego's path, pedestrians and cycles (a child running out, a "
                                                   "cyclist swerving) (m/s)")
    corridor_vulnerable_longitudinal_mps: float = Field(8.0, ge=0, le=20, description="Corridor: plausible speed "
                                                        "along the ego's path, pedestrians and cycles (m/s)")
    corridor_motorized_lateral_mps: float = Field(2.0, ge=0, le=20, description="Corridor: plausible speed across "
                                                  "the ego's path, motorized classes (a cut-in: 1-2 m/s; 3 m/s "
                                                  "cost the lane 88 ms a step against 68 ms at city speed) (m/s)")
    corridor_motorized_longitudinal_mps: float = Field(40.0, ge=0, le=80, description="Corridor: plausible speed "
                                                       "along the ego's path, motorized classes (oncoming, "
                                                       "overtaking) (m/s)")

    @model_validator(mode="after")
    def _ordered(self):
        if self.theta_min_deg > self.theta_max_deg:
            raise ValueError("theta_min_deg must not exceed theta_max_deg")
        if self.speed_low_mps >= self.speed_high_mps:
            raise ValueError("speed_low_mps must be below speed_high_mps")
        return self


class EvalConfig(_Section):
    match_distance_m: float = Field(2.0, gt=0, le=10, description="Centre distance for a recall match (m)")
    max_range_m: float = Field(50.0, gt=0, le=200, description="Boxes beyond this BEV range are not scored by bucketed recall (m)")
    carry_max_age_s: float = Field(0.5, ge=0, le=5, description="A keyframe whose own frame was skipped is scored from "
                                   "the latest processed frame at most this much older, moved by v*dt (s); 0: only "
                                   "frames processed themselves")
    live_max_age_s: float = Field(2.0, gt=0, le=10, description="Live scoring: at a keyframe instant, the newest full "
                                  "frame and mandatory set published by then are used when at most this much older "
                                  "than the keyframe (a planner drops older ones too) (s)")


class SimConfig(_Section):
    """Sensor timing of the synthetic world; the scene content lives in configs/scenarios/*.yaml."""
    lidar_hz: float = Field(20.0, gt=0, le=50, description="LiDAR sweep rate (Hz)")
    camera_hz: float = Field(12.0, gt=0, le=60, description="Camera frame rate, each of the six (Hz)")
    ego_hz: float = Field(50.0, ge=50, le=500, description="Ego / CAN rate (Hz)")
    keyframe_hz: float = Field(2.0, gt=0, le=20, description="nuScenes sample (keyframe) rate (Hz)")
    clock_jitter_ms: float = Field(0.5, ge=0, le=20, description="Std of sensor-stamp jitter (ms)")
    camera_dropout: float = Field(0.0, ge=0, lt=1, description="Probability a camera frame is lost")
    lidar_dropout: float = Field(0.0, ge=0, lt=1, description="Probability a LiDAR sweep is lost")
    image_width: int = Field(1600, ge=64, le=4096, description="Camera image width of exports (`mmbev export`) (px)")
    image_height: int = Field(900, ge=64, le=4096, description="Camera image height of exports (px)")
    live_image_width: int = Field(400, ge=64, le=4096, description="Camera image width of the live source "
                                  "(`--source sim:...`), intrinsics scaled to it; 400 = what the camera encoder "
                                  "reads of a 1600x900 image at pipeline.image_reduce 4 (px)")
    live_image_height: int = Field(225, ge=64, le=4096, description="Camera image height of the live source (px)")
    render_workers: int = Field(2, ge=0, le=64, description="Processes rendering the live source ahead of its "
                                "clock; 0 = render in the ingest process itself")
    render_ahead_s: float = Field(3.0, gt=0, le=60, description="How far ahead of the replay clock the live source "
                                  "renders (s of sensor time)")
    render_nice: int = Field(10, ge=0, le=19, description="Nice level of the render workers: as low as the optional "
                             "stages (lane.optional_nice), so a world rendering flat out shares the CPU with the "
                             "pipeline it feeds instead of starving it (its clock slips instead)")
    cache_dir: str = Field(".cache/mmbev", description="Where the live source keeps what it rendered (a nuScenes "
                           "export per scenario, seed, duration and size) for repeat runs")
    seed: int = Field(7, ge=0, le=2**31 - 1, description="The world's seed of every command that plays a world and is given no "
                      "--seed (mmbev up, demo, sim, faults, soak)")

    def live(self) -> "SimConfig":
        """This config with the export size replaced by the live source's."""
        return self.model_copy(update={"image_width": self.live_image_width, "image_height": self.live_image_height})


class PipelineConfig(_Section):
    """How frames flow through the mesh (DESIGN sections 1.4 and 2)."""
    mode: Literal["sync", "lockstep", "async"] = Field(
        "lockstep", description="sync: every bundle through every stage in order, nothing skipped (offline accuracy "
                                "of a replay); lockstep: one frame in the pipeline at a time, the next built from "
                                "the newest sweep once it is out (admission by the bottleneck: MM-BEV's default, "
                                "and with ROIs off the live synchronous baseline); async: freshest-wins single "
                                "slots, stages overlapping (on a 2-core CPU the overlapped stages only slow each "
                                "other: e2e p95 1.4-1.8x lockstep's)")
    sweeps: int = Field(10, ge=1, le=20, description="LiDAR sweeps per frame (current + compensated past ones): the "
                                                      "count without the budget planner, the most it may choose "
                                                      "with it (pipeline.adaptive); sync bounds every bundle by it",
                        json_schema_extra=LIVE)
    slop_s: float = Field(0.09, gt=0, le=1.0, description="Camera-to-LiDAR stamp window for a bundle (s); with "
                                                          "pipeline.roi the ROI-guided window (sync_group) narrows it",
                          json_schema_extra=LIVE)
    camera_deadline_s: float = Field(
        0.25, gt=0, le=30, description="How long fusion waits for a frame's camera features before LiDAR-only (s)",
        json_schema_extra=LIVE)
    camera_reuse_s: float = Field(
        0.1, ge=0, le=1.0, description="async: fuse the newest camera features up to this much older than the frame "
                                       "when the frame's own were skipped (0: exact frame only)",
        json_schema_extra=LIVE)
    image_encoding: Literal["jpeg", "raw"] = Field("jpeg", description="How camera images travel over Zenoh")
    image_reduce: Literal[1, 2, 4, 8] = Field(4, description="Camera encoder input scale: 1/N of 1600x900")
    bev_range_m: float = Field(50.0, gt=5, le=150, description="Half-width of the square BEV window (m)")
    bev_cell_m: float = Field(0.5, ge=0.1, le=2.0, description="BEV feature cell size (m)")
    pace: bool = Field(
        True, description="async: sync sends the next bundle, built from the freshest sweep, only once both encoders "
                          "have answered the previous one and the fusion head the one before (or pace_timeout_s "
                          "passed), so the stages overlap on consecutive frames and no stage works on a frame another "
                          "skips; off: every sweep's bundle goes out and each stage takes the newest it sees")
    pace_timeout_s: float = Field(1.0, gt=0, le=30, description="async pacing: stop waiting for a stage after (s)")
    pace_jit: bool = Field(
        False, description="async pacing just in time: the next bundle also waits until the fusion head's current "
                           "frame is predicted to end within the encoders' time (measured medians), so its features "
                           "do not age in the fusion head's queue; off: it leaves as soon as the encoders are free "
                           "(2-core CPU, 3 interleaved pairs: fusion queue 72 -> 51 ms, e2e mean 394 -> 387 ms, but "
                           "11% fewer frames, so off by default)")
    pace_overlap: float = Field(
        1.0, ge=0, le=1, description="pace_jit: the share of the encoders' time the next frame may overlap the fusion "
                                     "head's current one (1: its features arrive as that frame ends; 0: it starts "
                                     "when that frame is predicted to end, lockstep's admission without the round "
                                     "trip)")
    sync_backlog: int = Field(20000, ge=10, le=100000, description="Sync mode: FIFO depth of queued sensor messages")
    # --- MM-BEV switches (DESIGN section 1): which mechanisms a configuration runs. Every profile in
    # configs/profiles/ is a combination of these, the scheduler mode above and detector.model.
    roi: bool = Field(
        True, description="Temporal ROIs: between keyframes a frame runs only where the coordinator's ROIs are "
                           "(LiDAR points outside kept with planner.rho_out, camera crops of the ROI cameras); "
                           "off: every frame is a full-frame pass")
    adaptive: bool = Field(
        True, description="Latency-aware budget: the coordinator picks sweeps / resolution / LiDAR-only from the "
                           "stage latencies it measures against planner.budget_ms (off: pipeline.sweeps, fixed "
                           "resolution, never LiDAR-only)")
    lowres: Literal["off", "adaptive", "always"] = Field(
        "adaptive", description="Optional camera crops at planner.resolution_levels[-1]: off never; adaptive when the "
                           "context (slow and sparse) or the budget asks; always on every ROI frame. Mandatory "
                           "crops stay at full resolution; keyframes are always dense")
    mandatory_first: bool = Field(
        True, description="fusion_head publishes the mandatory detections on detections/mandatory (top priority) "
                          "before the full-frame output; with the learned detector it first decodes only the "
                          "mandatory ROIs' BEV windows, so the mandatory set does not wait for the full decode")
    sparse_decode: bool = Field(
        True, description="With roi on, an ROI frame runs the fuser, BEV backbone and heads only on the BEV "
                          "windows of its LiDAR ROIs (plus the heads' receptive field); off: a dense decode")
    decode_context_cells: int = Field(
        8, ge=0, le=32, description="BEV cells of context decoded around each window. 14 (the receptive field, "
                                    "rounded up) reproduces the dense decode inside the windows exactly; fewer is "
                                    "cheaper and approximate near the window edges (bench: 8 halves the ROI-frame "
                                    "decode for about 1% of all-object recall and no geometry-critical object)")


class RoiConfig(_Section):
    """Temporal-ROI selector (mmbev.coordinator.roi.select_rois): margins, extrapolation limit, optional-ROI budgets."""
    lidar_margin_m: float = Field(1.0, ge=0, le=10, description="r: BEV padding of each LiDAR ROI on every side (m)")
    camera_margin_px: float = Field(16.0, ge=0, le=200, description="eps: padding of each projected camera ROI (px)")
    max_extrapolation_s: float = Field(
        2.0, gt=0, le=10, description="A detection cache older than this is stale: full-frame pass (s); above the "
                                      "e2e latency of the slowest machine the mesh runs on")
    near_plane_m: float = Field(0.1, gt=0, le=5, description="Camera near plane for clipping projected hulls (m)")
    max_optional_rois: int = Field(32, ge=0, le=1000, description="Optional objects kept at most (mandatory ones not counted)")
    max_lidar_area_m2: float = Field(2000.0, ge=0, le=1e5, description="Summed LiDAR ROI area optional ROIs may fill (m^2)")
    camera_area_fraction: float = Field(0.5, ge=0, le=1, description="Per camera, the image share optional ROIs may fill")
    miss_coast_s: float = Field(
        0.35, ge=0, le=2, description="An ROI frame also coasts a track its windows looked at but did not detect, when "
                                      "it was last seen at most this long before (one missed detection of a sparse "
                                      "or far object does not drop it from the output; s, 0: off)")
    decode_budget_fraction: float = Field(
        0.3, gt=0, le=1, description="With pipeline.sparse_decode, the share of the BEV grid an ROI frame's decode "
                                      "windows (with their context) may cover: mandatory ROIs first, then optional "
                                      "ones in rank order while they fit; the rest are not decoded, cropped or "
                                      "voxelised that frame and stay in the output as coasted tracks "
                                      "(roi.coast_max_s). 1: no budget. Bench at a live frame rate (every 6th "
                                      "sweep, 3.3 Hz): at 0.2 the ROI frames missed 75 optional objects, 70 of them "
                                      "outside their windows; at 0.3, 48 (40 outside)")
    cone_rois: bool = Field(True, description="Cover the braking cone itself with mandatory LiDAR ROIs, so an object "
                                              "entering it is decoded before any cache or keyframe knows of it "
                                              "(with the mandatory lane on, the lane decodes the cone and the full "
                                              "frame's ROIs leave it out)")
    cone_margin_m: float = Field(2.0, ge=0, le=10, description="Padding of the braking-cone ROIs (m)")
    coast_max_s: float = Field(
        2.0, ge=0, le=10, description="An ROI frame keeps, moved by v*dt, the tracked objects it did not look at "
                                      "(shed optional ROIs) for up to this long after they were last seen, so they "
                                      "stay in its output and in the ROI cache until a keyframe or an ROI sees them "
                                      "again (s; 0: off, an ROI frame outputs what its windows hold)")


class PlannerConfig(_Section):
    """The coordinator's budget planner (mmbev.coordinator.planner.BudgetPlanner) and its latency model."""
    budget_ms: float = Field(600.0, gt=0, le=10000, description="Per-frame latency budget, critical path max(LiDAR, camera) + fusion (ms)")
    sweeps_max: int = Field(10, ge=1, le=20, description="Sweeps on a fast, sparse scene")
    sweeps_min: int = Field(3, ge=1, le=20, description="Sweeps on a slow or dense scene; the floor budget shedding goes down to. With far_range_m, the near field's: the far field keeps sweeps_max (bench, 3.3 Hz offline, with decode_budget_fraction 0.3: 3 near / 10 far found 96.7% of all objects against 5 near / 10 far's 95.8%; dense 97.2%)")
    slow_speed_mps: float = Field(3.0, ge=0, lt=80, description="At or below: slow ego (m/s)")
    fast_speed_mps: float = Field(10.0, gt=0, le=80, description="At or above: fast ego (m/s)")
    sparse_objects: int = Field(10, ge=0, lt=10000, description="At or below this many cached objects: sparse scene")
    dense_objects: int = Field(30, ge=1, le=10000, description="At or above this many cached objects: dense scene")
    resolution_levels: list[float] = Field([1.0, 0.5], min_length=1, max_length=4,
                                           description="Image scales, full first, the order the budget steps down")
    slow_sparse_resolution: float = Field(0.5, gt=0, le=1, description="Preferred scale on slow, sparse scenes (one of resolution_levels)")
    grow_headroom: float = Field(0.1, ge=0, le=0.9, description="Raising a knob needs predicted <= (1 - this) x budget")
    rho_out: float = Field(0.25, ge=0, le=1, description="Keep-probability of LiDAR points outside the ROIs on ROI frames")
    points_per_sweep: float = Field(34000.0, gt=0, le=1e7, description="LiDAR work per sweep until measured (points)")
    far_range_m: float = Field(20.0, ge=0, le=200, description="Range-split sweeps: beyond this range from the LiDAR (m) a frame keeps the most sweeps the context and the motion-smear cap allow (far_sweeps in the plan), within it the planner's choice; the near field holds most points, so far objects get a dense cloud for a few percent more points. 0: one sweep count for the whole cloud")
    max_smear_m: float = Field(6.0, ge=0, le=50, description="ROI configurations: cap the sweeps so the fastest mover (cache, at least the ego's speed) streaks at most this far over them (m); 0: no cap. The model reads the streak (its dt channel): at 1 m the highway's full frames ran on 1 sweep and found 52-55% of all objects live against dense's 67% on 10; at 6 m (5 sweeps at 30 m/s, 10 in town) 66%")
    forgetting: float = Field(0.9, ge=0.5, le=0.999, description="Latency model: weight old samples keep per new one")
    min_samples: int = Field(3, ge=1, le=100, description="Latency model: samples before a stage predicts")
    outlier_factor: float = Field(4.0, ge=1, le=100, description="Latency model: residuals clipped at this many mean absolute residuals")
    flat_work_rel: float = Field(0.02, gt=0, le=1, description="Latency model: work spread under which time scales in proportion")

    @model_validator(mode="after")
    def _ordered(self):
        if self.sweeps_min > self.sweeps_max:
            raise ValueError("sweeps_min must not exceed sweeps_max")
        if self.slow_speed_mps >= self.fast_speed_mps:
            raise ValueError("slow_speed_mps must be below fast_speed_mps")
        if self.sparse_objects >= self.dense_objects:
            raise ValueError("sparse_objects must be below dense_objects")
        lv = self.resolution_levels
        if any(not 0 < s <= 1 for s in lv) or any(a <= b for a, b in zip(lv, lv[1:])):
            raise ValueError("resolution_levels must be in (0, 1] and strictly decreasing")
        if self.slow_sparse_resolution not in lv:
            raise ValueError("slow_sparse_resolution must be one of resolution_levels")
        return self


class KeyframeConfig(_Section):
    """Keyframes (full-scene passes): mmbev.coordinator.planner.KeyframeScheduler."""
    policy: Literal["interval", "roi_change", "speed_cluster"] = Field(
        "interval", description="interval: every K frames; roi_change: also when Delta ROI_L / Delta ROI_C exceeds "
                                "the threshold; speed_cluster: K in [k_min, k_max] from ego speed and BEV cluster shift")
    interval: int = Field(5, ge=1, le=100, description="Frames between keyframes (the backstop of roi_change)")
    roi_change_threshold: float = Field(0.5, gt=0, le=1, description="Delta ROI (1 - IoU) above this: keyframe")
    k_min: int = Field(1, ge=1, le=100, description="speed_cluster: shortest interval")
    k_max: int = Field(10, ge=1, le=100, description="speed_cluster: longest interval")
    speed_for_k_min_mps: float = Field(20.0, gt=0, le=80, description="speed_cluster: speed at which K = k_min (m/s)")
    shift_for_k_min: float = Field(0.5, gt=0, le=1, description="speed_cluster: cluster change at which K = k_min")
    rolling_parts: int = Field(
        0, ge=0, le=16, description="Rolling scan: each ROI frame also decodes one of this many stripes of the BEV "
                                    "grid (along the ego's x axis, in turn), LiDAR features and decode only, so "
                                    "the whole grid is looked at every rolling_parts frames without a full pass; "
                                    "then only the first frame and an empty cache are keyframes (the interval, ROI-"
                                    "change and coast-age keyframes become rolling ROI frames). 0 or 1: off")
    max_coast_age_s: float = Field(
        1.8, ge=0, le=10, description="Any policy: a keyframe as soon as the newest full frame coasts a track not "
                                      "observed for longer than this (objects shed by the decode budget are seen "
                                      "again before their extrapolation goes stale; s, 0: off)")

    @model_validator(mode="after")
    def _ordered(self):
        if self.k_min > self.k_max:
            raise ValueError("k_min must not exceed k_max")
        return self


class SyncGroupConfig(_Section):
    """ROI-guided sync groups: the camera-to-LiDAR slop window from ego speed and minimum TTC
    (mmbev.coordinator.planner.slop_window_s). Used when pipeline.roi is on; otherwise pipeline.slop_s."""
    slop_max_s: float = Field(0.09, gt=0, le=1, description="Widest window: slow ego, no close TTC (s)")
    slop_min_s: float = Field(0.025, gt=0, le=1, description="Narrowest window: fast ego / imminent TTC (s)")
    max_displacement_m: float = Field(0.5, gt=0, le=10, description="Ego travel allowed inside the window (m)")
    ttc_fraction: float = Field(0.05, gt=0, le=1, description="Window at most this share of the smallest TTC")

    @model_validator(mode="after")
    def _ordered(self):
        if self.slop_min_s > self.slop_max_s:
            raise ValueError("slop_min_s must not exceed slop_max_s")
        return self


class LaneConfig(_Section):
    """The mandatory lane (services/mandatory_lane, mmbev.stages.lane.mandatory): the braking cone and the objects
    mandatory now, decoded from the newest LiDAR sweep alone at sensor rate, beside the full frame."""
    enabled: bool = Field(
        True, description="Run the lane: detections/mandatory comes from it at rate_hz (the fusion head then "
                          "publishes full frames only); off: the fusion head publishes each frame's mandatory set "
                          "first (pipeline.mandatory_first), at the full-frame rate")
    rate_hz: float = Field(10.0, gt=0, le=50, description="Sweeps decoded per second at most (freshest wins; the "
                                                          "LiDAR gives 20)")
    model: Literal["lidar"] = Field("lidar", description="Weights the lane runs (the LiDAR-only model: no camera to wait for)")
    context_cells: int = Field(4, ge=0, le=32, description="BEV cells of context decoded around the lane's windows "
                                                          "(its windows are already padded by roi.cone_margin_m)")
    corridor_revisit_steps: int = Field(
        3, ge=1, le=4, description="The threat corridor's motorized part (criticality.corridor_*) is cut into this "
                                   "many bands along x, one decoded per lane step, front first: each place is "
                                   "revisited at least every this many steps (0.3 s at 10 Hz with 3, a tenth of "
                                   "tau); the pedestrians' and cycles' part is decoded every step. 1: all of it every "
                                   "step. One core, offline: 3 bands 59/84 ms a step (city/highway), 2 bands 68/99",
        json_schema_extra=LIVE)
    optional_nice: int = Field(
        10, ge=0, le=19, description="With the lane on, the full frame's stages (sync, camera_encoder, "
                                     "lidar_encoder, fusion_head, coordinator) run at this nice level, so the lane (nice 0) preempts them on a "
                                     "busy CPU; 0: same priority")
    realtime_priority: int = Field(
        10, ge=0, le=98, description="The lane's own scheduling: SCHED_FIFO at this priority (1-98) when the OS "
                                     "allows it (root or CAP_SYS_NICE, e.g. compose's cap_add), so a busy CPU "
                                     "never delays a mandatory decode; else nice -10 when allowed; else normal "
                                     "(logged once). Ingest (the sensor drivers' stand-in) takes one above it. At "
                                     "rate_hz x its ~50 ms step the lane takes about half a core; 0: normal "
                                     "priority for both")
    optional_policy: Literal["idle", "nice"] = Field(
        "nice", description="nice: optional_nice only; idle: the full frame's stages also take the SCHED_IDLE policy "
                            "(Linux), so they only get the CPU time the lane and ingest leave (lane p95 lower, but a "
                            "starved stage can lose its Zenoh links on a busy machine: 2 of 3 demos stalled)")


class ProposerConfig(_Section):
    """The classical LiDAR proposer (detector.kind classical, mmbev.stages.lidar.proposer): ground cut, BEV occupancy,
    connected components, one box per cluster. Its window is pipeline.bev_range_m."""
    cell_m: float = Field(0.3, ge=0.05, le=2.0, description="BEV occupancy grid resolution (m)")
    ground_z_m: float = Field(0.25, ge=-3, le=3, description="Points below this height (ego frame) are ground (m)")
    max_z_m: float = Field(4.5, gt=0, le=20, description="Points above this are overhangs (trees, signs), ignored (m)")
    min_points: int = Field(4, ge=1, le=1000, description="Fewest points of a cluster that becomes a box")
    max_footprint_m: float = Field(14.0, gt=0, le=100, description="Longer clusters are walls or buildings (m)")
    dilate_cells: int = Field(1, ge=0, le=5, description="Cells of dilation that close gaps before labelling")

    @model_validator(mode="after")
    def _ordered(self):
        if self.ground_z_m >= self.max_z_m:
            raise ValueError("ground_z_m must be below max_z_m")
        return self


class DetectorConfig(_Section):
    """Which detector the encoders and the fusion head run (DESIGN section 4)."""
    kind: Literal["learned", "classical"] = Field(
        "learned", description="learned: the shipped BEVFusion-style weights; classical: voxel proposer + camera IPM")
    model: Literal["fusion", "lidar"] = Field(
        "fusion", description="learned weights: fusion (LiDAR + camera) or the LiDAR-only model (no camera encoder)")
    weights_dir: str = Field("", description="Folder holding <model>.pt ('' : the weights shipped in the package)")
    threads: int = Field(1, ge=1, le=64, description="torch CPU threads per model process")
    score_threshold: float = Field(
        0.2, ge=0.0, le=1.0, description="Detections below this score are not published (held-out synthetic worlds: "
                                          "the shipped fusion weights give recall 98.1% at precision 46.5% at 0.1; "
                                          "the weights before their last fine-tune gave 96.6% at 69.8% at 0.2)")
    mandatory_score_threshold: float = Field(
        0.1, ge=0.0, le=1.0, description="Inside the mandatory ROIs and for boxes mandatory by criticality, this lower "
                                         "threshold applies (a miss in the braking cone costs more than a false "
                                         "alarm); at or above score_threshold: no difference")
    top_k: int = Field(100, ge=1, le=1000, description="At most this many boxes per frame before NMS")
    device: str = Field("auto", pattern=r"^(auto|cpu|cuda(:[0-9]{1,2})?)$",
                        description="Where every model stage computes: auto (the first CUDA device when torch sees "
                                    "one, else the CPU), cpu, cuda or cuda:N")
    precision: Literal["auto", "fp32", "fp16", "int8"] = Field(
        "auto", description="auto: fp16 on CUDA (autocast; the pools stay fp32), fp32 on the CPU; int8 needs "
                            "backend tensorrt and `mmbev onnx --calibrate`")
    backend: Literal["torch", "onnxruntime", "tensorrt"] = Field(
        "torch", description="What runs the model's dense subgraphs: eager PyTorch, ONNX Runtime (exported once "
                             "into engine_dir), or TensorRT engines built by ONNX Runtime's TensorRT provider and "
                             "cached there (a Jetson); one that cannot run here falls back to torch, logged")
    engine_dir: str = Field("", max_length=4096, description="Where the ONNX exports and TensorRT engines are kept "
                                                             "('': $MMBEV_ENGINE_DIR or .cache/mmbev/engines)")
    gpu_memory_fraction: float = Field(0.0, ge=0, le=1, description="On CUDA, each model process's cap on the GPU's "
                                                                    "memory (several share one GPU); 0: no cap")
    memory_trim_s: float = Field(5.0, ge=0, le=3600, description="A model stage hands its heap's free pages back to "
                                                                "the OS at most this often, between frames (glibc "
                                                                "malloc_trim; 0: never): varying tensor shapes "
                                                                "otherwise fragment the heap and RSS creeps up (s)")
    proposer: ProposerConfig = ProposerConfig()

    @model_validator(mode="after")
    def _int8_needs_tensorrt(self):
        if self.precision == "int8" and self.backend != "tensorrt":
            raise ValueError("precision int8 needs backend tensorrt (engines built from a calibration table)")
        return self


class TransportConfig(_Section):
    zenoh_profile: str = Field("workstation", description="configs/zenoh/<name>.json5 or a path")
    router_port: int = Field(7447, ge=1, le=65535, description="Local rendezvous router port (one-host layout)")


def _metrics_port(service: str):
    return Field(None, ge=0, le=65535, description=f"{service}'s /metrics port (null: base_port + its offset; 0: off)")


class MetricsPortsConfig(_Section):
    """Explicit /metrics ports per service; null = metrics.base_port + the service's offset, 0 = off."""
    ingest: Optional[int] = _metrics_port("ingest")
    sync: Optional[int] = _metrics_port("sync")
    camera_encoder: Optional[int] = _metrics_port("camera_encoder")
    lidar_encoder: Optional[int] = _metrics_port("lidar_encoder")
    fusion_head: Optional[int] = _metrics_port("fusion_head")
    coordinator: Optional[int] = _metrics_port("coordinator")
    mandatory_lane: Optional[int] = _metrics_port("mandatory_lane")
    # The control plane serves its /metrics on its own HTTP port (mount counters.metrics().registry there).
    control: Optional[int] = Field(0, ge=0, le=65535, description="A /metrics server of the control plane's own (0: "
                                                                   "none, its HTTP port serves /metrics)")


class MetricsConfig(_Section):
    """Prometheus /metrics on every process: base_port + the service's offset in the topic table's SERVICES
    order (ingest 0, sync 1, camera_encoder 2, lidar_encoder 3, fusion_head 4, coordinator 5, mandatory_lane 6); the
    control plane
    serves them on its own HTTP port instead (ports.control 0)."""
    base_port: int = Field(9460, ge=0, le=65535, description="First /metrics port; 0 turns metrics off")
    bind: str = Field("127.0.0.1", description="Address the /metrics servers bind (0.0.0.0 in containers)")
    ports: MetricsPortsConfig = MetricsPortsConfig()


class ControlConfig(_Section):
    """The control plane (services/control): HTTP on localhost unless configured, bearer token for writes."""
    host: str = Field("127.0.0.1", min_length=1, max_length=255,
                      description="HTTP bind address; 127.0.0.1 keeps it on this machine")
    port: int = Field(8470, ge=1, le=65535, description="HTTP port of the control plane")
    token_file: str = Field("", max_length=4096,
                            description="File holding the bearer token for writes (first line, 16+ characters, "
                                        "not the shipped placeholder); empty: the MMBEV_CONTROL_TOKEN secret "
                                        "variable; neither: read-only, writes are refused with 403")
    require_if_match: bool = Field(True, description="PATCH / rollback need If-Match: <version> (or *); 428 without")
    history_limit: int = Field(1000, ge=10, le=100000, description="Config versions kept for history and rollback")
    data_dir: str = Field(".mmbev", max_length=4096,
                          description="Folder of the config history (SQLite file control-<robot>.sqlite3: versions, "
                                      "audit, rollbacks and the store id survive a restart); empty: in memory only, "
                                      "lost when the control plane stops")
    busy_timeout_s: float = Field(5.0, gt=0, le=60, description="A write waits this long for another writer's lock "
                                  "on the config history, then 423 Locked (s)")
    query_timeout_s: float = Field(0.5, gt=0, le=10, description="Timeout of the Zenoh gets behind GET /v1/* (s)")
    announce_period_s: float = Field(5.0, gt=0, le=60, description="Re-publish the current config this often (s)")


class WatchdogConfig(_Section):
    """The stall watch of `mmbev up` (DESIGN: no silent stall). Every service's heartbeat thread publishes its status
    (counters, inputs, how long since its loop last turned) every heartbeat_s; the watch restarts a stage silent for
    silent_s (hung or stopped as a whole), one whose loop has not turned for stuck_s, or one whose inputs keep
    arriving while none of its counters move for stuck_s."""
    heartbeat_s: float = Field(0.5, gt=0, le=10, description="Status period of every service (s)")
    silent_s: float = Field(2.5, gt=0, le=120, description="No status for this long: the process is hung or stopped, "
                                                             "restarted (s)")
    stuck_s: float = Field(10.0, gt=0, le=300, description="The loop has not turned, or inputs arrive and no counter "
                                                           "moves, for this long: stuck, restarted (s); above the "
                                                           "longest frame a stage computes on a loaded machine")
    grace_s: float = Field(10.0, ge=0, le=600, description="After a process's first status, its loop and outputs are "
                                                            "not judged for (s): its first frames warm the model up")
    standby: list[Literal["sync", "camera_encoder", "lidar_encoder", "fusion_head", "coordinator", "mandatory_lane"]] = Field(
        ["sync", "camera_encoder", "lidar_encoder", "fusion_head", "coordinator", "mandatory_lane"],
        description="Stages `mmbev up` keeps a hot spare of (loaded, warmed up, off the network): a crashed or stalled "
                    "one is replaced at once instead of after a cold start; [] saves their memory")
    standby_delay_s: float = Field(20.0, ge=0, le=3600, description="A replacement spare (after a takeover) starts "
                                                                     "this long after the process it stands in "
                                                                     "for (s), so the two do not share the CPU "
                                                                     "while it warms up; the first spares load "
                                                                     "before the source plays")

    @model_validator(mode="after")
    def _silent_above_heartbeat(self):
        if self.silent_s < 2 * self.heartbeat_s:
            raise ValueError(f"silent_s ({self.silent_s}) must be at least twice heartbeat_s ({self.heartbeat_s})")
        return self


class NetworkConfig(BaseModel):
    """The learned network's shape (model.bevfusion.BEVFusion): what a weights file records beside its tensors
    (model.weights) and training sets (`mmbev train`). Not a section of Config: a running detector takes it from its
    weights file, since tensors trained for one shape do not load into another. Defaults: the shipped weights."""
    model_config = ConfigDict(extra="forbid", frozen=True)

    grid: BevGrid = Field(BevGrid(cell_m=0.8, range_m=51.2), description="The BEV grid both branches pool into")
    z_min_m: float = Field(-2.0, allow_inf_nan=False, description="Lowest ego-frame height kept by both branches (m)")
    z_max_m: float = Field(6.0, allow_inf_nan=False, description="Highest ego-frame height kept (m)")
    image_height: int = Field(144, ge=16, le=4096, description="Network input height (px)")
    image_width: int = Field(256, ge=16, le=4096, description="Network input width (px)")
    feature_stride: Literal[8, 16] = Field(8, description="Image-feature stride of the camera backbone")
    depth_min_m: float = Field(1.0, gt=0, le=100, description="Nearest depth bin's start (m)")
    depth_step_m: float = Field(1.6, gt=0, le=100, description="Depth bin width (m)")
    depth_bins: int = Field(32, ge=2, le=512, description="Depth bins of the lift")
    camera_channels: int = Field(64, ge=1, le=4096, description="Camera neck output channels")
    camera_bev_channels: int = Field(32, ge=1, le=4096, description="Camera BEV map channels")
    lidar_channels: int = Field(32, ge=1, le=4096, description="LiDAR BEV map channels")
    bev_channels: int = Field(64, ge=1, le=4096, description="Fused BEV channels")
    pillar_pool: Literal["max", "mean"] = Field("max", description="How a pillar pools its points")
    use_camera: bool = Field(True, description="False: the LiDAR-only detector (same LiDAR branch, the fuser sees "
                                               "LiDAR only)")

    @model_validator(mode="after")
    def _shape(self):
        unit = 2 * self.feature_stride  # the half-resolution crop path needs twice the stride
        if self.image_height % unit or self.image_width % unit:
            raise ValueError(f"image size {self.image_width}x{self.image_height} must be a multiple of {unit}")
        if self.z_max_m <= self.z_min_m:
            raise ValueError("z_max_m must exceed z_min_m")
        return self

    @property
    def feature_hw(self) -> tuple:
        return self.image_height // self.feature_stride, self.image_width // self.feature_stride

    def depth_bin_centers(self):
        import numpy as np
        return self.depth_min_m + (np.arange(self.depth_bins) + 0.5) * self.depth_step_m

    def replace(self, **changes) -> "NetworkConfig":
        """A copy with `changes`, checked as a new one is."""
        return NetworkConfig(**{**self.model_dump(), "grid": self.grid, **changes})


class Config(_Section):
    robot: str = Field("ego", pattern=r"^[A-Za-z0-9_\-]+$", description="Robot id in key expressions mmbev/<robot>/...",
                       json_schema_extra=READ_ONLY)
    criticality: CriticalityConfig = Field(CriticalityConfig(), json_schema_extra=LIVE)
    eval: EvalConfig = EvalConfig()
    sim: SimConfig = SimConfig()
    pipeline: PipelineConfig = PipelineConfig()
    roi: RoiConfig = RoiConfig()
    planner: PlannerConfig = PlannerConfig()
    keyframe: KeyframeConfig = KeyframeConfig()
    sync_group: SyncGroupConfig = SyncGroupConfig()
    lane: LaneConfig = LaneConfig()
    detector: DetectorConfig = DetectorConfig()
    watchdog: WatchdogConfig = WatchdogConfig()
    transport: TransportConfig = Field(TransportConfig(), json_schema_extra=READ_ONLY)
    metrics: MetricsConfig = Field(MetricsConfig(), json_schema_extra=READ_ONLY)
    control: ControlConfig = Field(ControlConfig(), json_schema_extra=READ_ONLY)


def schema_default(path: str):
    """The schema's default of a dotted field ("pipeline.sweeps"): what a command's option defaults to, so no command
    re-declares a value the schema owns."""
    model, *names = Config, *path.split(".")
    for name in names[:-1]:
        model = model.model_fields[name].annotation
    return model.model_fields[names[-1]].default


def flagged_paths(flag: str, model: type = None, prefix: str = "") -> frozenset:
    """Dotted paths of the fields (or whole sections) whose schema carries `flag` ("x-live", "readOnly")."""
    model = model or Config
    out = set()
    for name, info in model.model_fields.items():
        path = f"{prefix}{name}"
        extra = info.json_schema_extra if isinstance(info.json_schema_extra, dict) else {}
        if extra.get(flag):
            out.add(path)
        elif isinstance(info.annotation, type) and issubclass(info.annotation, BaseModel):
            out |= flagged_paths(flag, info.annotation, path + ".")
    return frozenset(out)


def path_flagged(path: str, paths: frozenset) -> bool:
    """True when `path` or a section above it is in `paths`."""
    parts = path.split(".")
    return any(".".join(parts[:i]) in paths for i in range(1, len(parts) + 1))


class ConfigError(ValueError):
    """An invalid configuration value, with the offending field and why."""


def _coerce(text: str) -> Any:
    return yaml.safe_load(text) if text.strip() else text


# Top-level scalar keys settable as MMBEV_<KEY>; any other MMBEV_ name without "__" belongs to a tool
# (MMBEV_ZENOH_CONNECT, MMBEV_PROFILE, MMBEV_LOG_LEVEL) and is not config.
_TOP_LEVEL_ENV = {"robot"}


def env_overrides(environ: Mapping[str, str]) -> dict:
    """MMBEV_<SECTION>__<KEY>=value (and MMBEV_ROBOT) -> nested dict (values parsed as YAML scalars)."""
    out: dict = {}
    for name, value in environ.items():
        if not name.startswith(ENV_PREFIX):
            continue
        path = [p.lower() for p in name[len(ENV_PREFIX):].split("__") if p]
        if not path or (len(path) == 1 and path[0] not in _TOP_LEVEL_ENV):
            continue
        node = out
        for p in path[:-1]:
            node = node.setdefault(p, {})
        node[path[-1]] = _coerce(value)
    return out


def deep_merge(base: dict, patch: Mapping) -> dict:
    merged = dict(base)
    for k, v in patch.items():
        if isinstance(v, Mapping) and isinstance(merged.get(k), Mapping):
            merged[k] = deep_merge(merged[k], v)
        else:
            merged[k] = v
    return merged


PROFILE_DIR = CONFIG_DIR / "profiles"


def _read_yaml(p: Path) -> dict:
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except (OSError, yaml.YAMLError) as e:
        raise ConfigError(f"cannot read config {p}: {e}") from e
    if not isinstance(data, dict):
        raise ConfigError(f"config {p} must be a mapping, got {type(data).__name__}")
    return data


def list_profiles() -> list:
    return sorted(p.stem for p in PROFILE_DIR.glob("*.yaml"))


def load_config(path: Union[str, Path, None] = None, environ: Optional[Mapping[str, str]] = None,
                overrides: Optional[Mapping] = None, profile: Optional[str] = None) -> Config:
    """Load YAML (default configs/default.yaml), then the named profile (configs/profiles/NAME.yaml, a partial
    config merged on top), then env overrides, then `overrides`; validate. Raises ConfigError."""
    data = _read_yaml(Path(path) if path else DEFAULT_CONFIG)
    if profile:
        pf = PROFILE_DIR / f"{profile}.yaml"
        if not pf.is_file():
            raise ConfigError(f"unknown profile {profile!r}; profiles: {', '.join(list_profiles()) or 'none'}")
        data = deep_merge(data, _read_yaml(pf))
    data = deep_merge(data, env_overrides(os.environ if environ is None else environ))
    if overrides:
        data = deep_merge(data, overrides)
    try:
        return Config.model_validate(data)
    except ValidationError as e:
        raise ConfigError(format_validation_error(e)) from e


def format_validation_error(e: ValidationError) -> str:
    parts = []
    for err in e.errors():
        loc = ".".join(str(x) for x in err["loc"]) or "<root>"
        parts.append(f"{loc}: {err['msg']} (got {err.get('input')!r})")
    return "invalid config: " + "; ".join(parts)
