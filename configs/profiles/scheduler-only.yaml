# The dense model under the freshest-wins asynchronous scheduler: stale bundles are skipped, stages overlap.
# Toggles: scheduler async; ROI off; fixed 10 sweeps, full resolution; no budget planner; fusion model.
pipeline:
  mode: async
  sweeps: 10
  roi: false
  adaptive: false
  lowres: "off"
lane:
  enabled: false  # a baseline / ablation: no mandatory lane (the fusion head publishes mandatory-first)
