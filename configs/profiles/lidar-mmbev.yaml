# LiDAR MM-BEV: the LiDAR-only model with the MM-BEV mechanisms that apply to it: freshest-wins scheduler,
# LiDAR ROIs (rho_out outside), adaptive sweeps, interval keyframes, mandatory first.
# Toggles: scheduler async; ROI on (LiDAR ROIs only); adaptive budget; lowres n/a; interval keyframes; lidar model.
pipeline:
  mode: async
  sweeps: 10
  roi: true
  adaptive: true
  lowres: "off"
  mandatory_first: true
keyframe:
  policy: interval  # roi_change is selectable; with few objects at a low frame rate it fires on most frames
detector:
  model: lidar
lane:
  enabled: true  # the mandatory lane: braking cone + mandatory objects at sensor rate, beside the full frame
