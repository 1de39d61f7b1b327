# MM-BEV + LowRes: mmbev with the optional camera crops always at the reduced resolution.
# Toggles: scheduler async; ROI on; adaptive budget; low-res always; interval keyframes; fusion model.
pipeline:
  mode: async
  sweeps: 10
  roi: true
  adaptive: true
  lowres: always
  mandatory_first: true
keyframe:
  policy: interval  # roi_change is selectable; with few objects at a low frame rate it fires on most frames
lane:
  enabled: true  # the mandatory lane: braking cone + mandatory objects at sensor rate, beside the full frame
