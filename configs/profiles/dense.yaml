# Dense synchronous baseline (BEVFusion-style, the paper's synchronous pipeline): one frame through every stage at
# a time, all six cameras, every frame a full pass; whenever the pipeline is free it takes the newest sweep
# (lockstep). `--mode sync` instead runs every bundle in order, nothing skipped: how a replay's offline accuracy is
# checked (its backlog, and so its latency, grows when processing is slower than the sensors).
# Toggles: scheduler lockstep; ROI off (every frame a full pass); fixed 10 sweeps, full resolution;
# no budget planner; no mandatory lane; fusion model.
pipeline:
  mode: lockstep
  sweeps: 10
  camera_deadline_s: 5.0
  roi: false
  adaptive: false
  lowres: "off"
lane:
  enabled: false  # a baseline / ablation: no mandatory lane (the fusion head publishes mandatory-first)
