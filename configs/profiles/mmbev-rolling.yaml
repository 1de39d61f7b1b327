# MM-BEV with the rolling scan in place of interval keyframes (keyframe.rolling_parts): every ROI frame also decodes
# one fifth of the BEV grid on LiDAR features, so no frame after the first pays a full pass (p95), at some optional
# recall (the stripes see no camera crop). Otherwise the mmbev profile:
# MM-BEV: every mechanism. Freshest-wins admission by the bottleneck (lockstep: the next frame starts from the newest
# sweep when the pipeline is free; async overlapped the stages, which on a 2-core CPU only slowed each other), temporal
# ROIs under the decode budget, the budget planner choosing sweeps and (on slow,
# sparse scenes, or when the budget needs it) reduced optional-crop resolution, LiDAR-only as the last resort,
# keyframes at the interval, mandatory detections first.
# Toggles: scheduler lockstep; ROI on; adaptive budget; low-res adaptive; interval keyframes; fusion model.
pipeline:
  mode: lockstep
  sweeps: 10
  roi: true
  adaptive: true
  lowres: adaptive
  mandatory_first: true
keyframe:
  policy: interval  # roi_change is selectable; with few objects at a low frame rate it fires on most frames
  rolling_parts: 5
lane:
  enabled: true  # the mandatory lane: braking cone + mandatory objects at sensor rate, beside the full frame
