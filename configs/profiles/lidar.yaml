# LiDAR baseline: the LiDAR-only model, dense, synchronous (no camera encoder work).
# Toggles: scheduler sync; ROI off; fixed 10 sweeps; no budget planner; lidar model.
pipeline:
  mode: sync
  sweeps: 10
  roi: false
  adaptive: false
  lowres: "off"
detector:
  model: lidar
lane:
  enabled: false  # a baseline / ablation: no mandatory lane (the fusion head publishes mandatory-first)
