# mm-bev default configuration: every threshold and budget. Schema: shared/mmbev/config.py
# Override any key from the environment as MMBEV_<SECTION>__<KEY>, e.g. MMBEV_CRITICALITY__D_MIN_M=12.
robot: ego
criticality:
  d_min_m: 10.0
  a_brake_mps2: 6.0
  theta_max_deg: 60.0
  theta_min_deg: 15.0
  speed_low_mps: 2.0
  speed_high_mps: 20.0
  tau_vulnerable_s: 1.5
  tau_motorized_s: 2.5
  collision_radius_m: 2.5
eval:
  match_distance_m: 2.0
  max_range_m: 50.0
sim:
  lidar_hz: 20.0
  camera_hz: 12.0
  ego_hz: 50.0
  keyframe_hz: 2.0
  clock_jitter_ms: 0.5
  camera_dropout: 0.0
  lidar_dropout: 0.0
  image_width: 1600
  image_height: 900
  cache_dir: .cache/mmbev
pipeline:
  mode: async
  sweeps: 5
  slop_s: 0.09
  camera_deadline_s: 0.25
  camera_reuse_s: 0.1
  image_encoding: jpeg
  image_reduce: 4
  bev_range_m: 50.0
  bev_cell_m: 0.5
  sync_backlog: 20000
detector:
  kind: learned
  model: fusion
  weights_dir: ''
  threads: 1
  score_threshold: 0.3
  top_k: 100
transport:
  zenoh_profile: workstation
  router_port: 7447
metrics:
  base_port: 9460
  bind: 127.0.0.1
  ports:
    ingest: null
    sync: null
    camera_encoder: null
    lidar_encoder: null
    fusion_head: null
    coordinator: null
    control: 0
control:
  host: 127.0.0.1
  port: 8470
  token_file: ''
  require_if_match: true
  history_limit: 1000
  query_timeout_s: 0.5
  announce_period_s: 5.0
