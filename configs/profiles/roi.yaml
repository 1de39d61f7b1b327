# Temporal ROIs only: between keyframes (every keyframe.interval frames) a frame runs where the previous
# detections, extrapolated by v*dt, say objects are: LiDAR points in the ROIs (outside ones with planner.rho_out),
# camera crops of the ROI cameras only, at full resolution.
# Toggles: scheduler sync (lockstep, like the dense baseline it is measured against); ROI on; 10 sweeps, fewer where
# the cache's fastest mover would streak more than planner.max_smear_m; full resolution; no budget planner; interval keyframes; fusion model.
pipeline:
  mode: sync
  sweeps: 10
  camera_deadline_s: 5.0
  roi: true
  adaptive: false
  lowres: "off"
keyframe:
  policy: interval
lane:
  enabled: false  # a baseline / ablation: no mandatory lane (the fusion head publishes mandatory-first)
