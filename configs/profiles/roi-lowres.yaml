# ROI + LowRes: as roi, and the optional camera crops always at the reduced resolution (planner.resolution_levels'
# last level; a frame whose crops hold a mandatory ROI stays at full resolution).
# Toggles: scheduler sync; ROI on; 10 sweeps under the motion-smear cap; low-res optional crops always; no budget
# planner; interval keyframes; fusion model.
pipeline:
  mode: sync
  sweeps: 10
  camera_deadline_s: 5.0
  roi: true
  adaptive: false
  lowres: always
keyframe:
  policy: interval
lane:
  enabled: false  # a baseline / ablation: no mandatory lane (the fusion head publishes mandatory-first)
