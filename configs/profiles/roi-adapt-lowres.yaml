# ROI + Adapt + LowRes: as roi-lowres, and the latency-aware budget planner: sweeps from ego speed and density
# (10 -> 5) under the motion-smear cap (planner.max_smear_m), LiDAR-only as the last resort, from the stage latencies the coordinator measures.
# Toggles: scheduler sync; ROI on; adaptive sweeps/budget; low-res optional crops always; interval keyframes;
# fusion model.
pipeline:
  mode: sync
  sweeps: 10
  camera_deadline_s: 5.0
  roi: true
  adaptive: true
  lowres: always
keyframe:
  policy: interval
lane:
  enabled: false  # a baseline / ablation: no mandatory lane (the fusion head publishes mandatory-first)
