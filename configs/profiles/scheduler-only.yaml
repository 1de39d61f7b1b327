# The dense model under the freshest-wins asynchronous scheduler: stale bundles are skipped, stages overlap.
pipeline:
  mode: async
  sweeps: 10
