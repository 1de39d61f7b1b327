# Prometheus scrape config for docker compose (`docker compose --profile monitoring up`). The compose services use
# host networking (zenoh peers and shared memory, as plain processes), so every target is on 127.0.0.1.
# One job per mm-bev process, named after it; each process serves /metrics on metrics.base_port + its offset
# (configs/default.yaml `metrics`: ingest 9460 ... coordinator 9465, mandatory_lane 9466). The control plane serves /metrics on its
# own HTTP port (control.port, 8470). tests/deploy/test_prometheus.py runs this file against a real Prometheus
# with the targets rewritten to the test's loopback ports; the dashboards select on project="mmbev".
global:
  scrape_interval: 5s
  scrape_timeout: 4s
  evaluation_interval: 5s

scrape_configs:
  - job_name: ingest
    static_configs:
      - targets: ["127.0.0.1:9460"]
        labels: {project: mmbev}
  - job_name: sync
    static_configs:
      - targets: ["127.0.0.1:9461"]
        labels: {project: mmbev}
  - job_name: camera_encoder
    static_configs:
      - targets: ["127.0.0.1:9462"]
        labels: {project: mmbev}
  - job_name: lidar_encoder
    static_configs:
      - targets: ["127.0.0.1:9463"]
        labels: {project: mmbev}
  - job_name: fusion_head
    static_configs:
      - targets: ["127.0.0.1:9464"]
        labels: {project: mmbev}
  - job_name: coordinator
    static_configs:
      - targets: ["127.0.0.1:9465"]
        labels: {project: mmbev}
  - job_name: mandatory_lane
    static_configs:
      - targets: ["127.0.0.1:9466"]
        labels: {project: mmbev}
  - job_name: control
    static_configs:
      - targets: ["127.0.0.1:8470"]
        labels: {project: mmbev}
