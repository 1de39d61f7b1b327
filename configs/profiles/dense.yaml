# Dense synchronous baseline (BEVFusion-style): every bundle through every stage in order, all six cameras,
# nothing skipped. When processing is slower than the sensors, its backlog and latency grow.
# Toggles: scheduler sync (lockstep FIFO); ROI off (every frame a full pass); fixed 10 sweeps, full resolution;
# no budget planner; fusion model.
pipeline:
  mode: sync
  sweeps: 10
  camera_deadline_s: 5.0
  roi: false
  adaptive: false
  lowres: "off"
