# Dense synchronous baseline (BEVFusion-style): every bundle through every stage in order, all six cameras,
# nothing skipped. When processing is slower than the sensors, its backlog and latency grow.
pipeline:
  mode: sync
  sweeps: 10
  camera_deadline_s: 5.0
