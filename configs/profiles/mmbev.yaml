# MM-BEV: every mechanism. Freshest-wins scheduler, temporal ROIs, the budget planner choosing sweeps and (on slow,
# sparse scenes, or when the budget needs it) reduced optional-crop resolution, LiDAR-only as the last resort,
# keyframes at the interval, mandatory detections first.
# Toggles: scheduler async; ROI on; adaptive budget; low-res adaptive; interval keyframes; fusion model.
pipeline:
  mode: async
  sweeps: 10
  roi: true
  adaptive: true
  lowres: adaptive
  mandatory_first: true
keyframe:
  policy: interval  # roi_change is selectable; with few objects at a low frame rate it fires on most frames
lane:
  enabled: true  # the mandatory lane: braking cone + mandatory objects at sensor rate, beside the full frame
