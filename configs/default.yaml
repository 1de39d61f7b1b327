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
  carry_max_age_s: 0.5
  live_max_age_s: 2.0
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
  sweeps: 10
  slop_s: 0.09
  camera_deadline_s: 0.25
  camera_reuse_s: 0.1
  image_encoding: jpeg
  image_reduce: 4
  bev_range_m: 50.0
  bev_cell_m: 0.5
  pace: true
  pace_timeout_s: 1.0
  sync_backlog: 20000
  roi: true          # MM-BEV is the default: temporal ROIs, the budget planner, adaptive resolution
  adaptive: true
  lowres: adaptive
  mandatory_first: true
  sparse_decode: true
  decode_context_cells: 8
roi:
  lidar_margin_m: 1.0
  camera_margin_px: 16.0
  max_extrapolation_s: 2.0
  near_plane_m: 0.1
  max_optional_rois: 32
  max_lidar_area_m2: 2000.0
  camera_area_fraction: 0.5
  cone_rois: true
  cone_margin_m: 2.0
planner:
  budget_ms: 600.0
  sweeps_max: 10
  sweeps_min: 5
  slow_speed_mps: 3.0
  fast_speed_mps: 10.0
  sparse_objects: 10
  dense_objects: 30
  resolution_levels:
  - 1.0
  - 0.5
  slow_sparse_resolution: 0.5
  grow_headroom: 0.1
  rho_out: 0.25
  points_per_sweep: 34000.0
  max_smear_m: 1.0
  forgetting: 0.9
  min_samples: 3
  outlier_factor: 4.0
  flat_work_rel: 0.02
keyframe:
  policy: interval
  interval: 5
  roi_change_threshold: 0.5
  k_min: 1
  k_max: 10
  speed_for_k_min_mps: 20.0
  shift_for_k_min: 0.5
sync_group:
  slop_max_s: 0.09
  slop_min_s: 0.025
  max_displacement_m: 0.5
  ttc_fraction: 0.05
lane:
  enabled: true
  rate_hz: 10.0
  model: lidar
  context_cells: 4
  optional_nice: 10
  realtime_priority: 10
  optional_policy: nice
detector:
  kind: learned
  model: fusion
  weights_dir: ''
  threads: 1
  score_threshold: 0.2
  mandatory_score_threshold: 0.1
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
    mandatory_lane: null
    control: 0
control:
  host: 127.0.0.1
  port: 8470
  token_file: ''
  require_if_match: true
  history_limit: 1000
  query_timeout_s: 0.5
  announce_period_s: 5.0
