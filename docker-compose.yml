# mm-bev on one workstation: a zenoh rendezvous router and the seven services from one image (deploy/Dockerfile),
# Prometheus and Grafana under the `monitoring` profile.
#
#   docker compose build
#   docker compose up -d                                   # router + mesh + control
#   docker compose --profile monitoring up -d              # ... plus Prometheus (:9090) and Grafana (:3000)
#   docker compose -f docker-compose.yml -f deploy/docker-compose.cpu.yml up -d     # no NVIDIA GPU on this host
#   docker compose -f docker-compose.yml -f deploy/docker-compose.jetson.yml up -d  # Jetson Orin
#
# Host networking and the host IPC namespace on purpose: the services are zenoh peers that listen on loopback and
# find each other through the rendezvous at tcp/127.0.0.1:7447 (configs/zenoh/workstation.json5), and same-host
# shared memory between them needs one /dev/shm (DESIGN section 7) -- exactly as plain `mmbev up` processes.
# Every config value can be set here as MMBEV_<SECTION>__<KEY> (configs/default.yaml); the /metrics ports are
# metrics.base_port (9460) + the service's offset, which deploy/prometheus/prometheus.yml scrapes.
name: mmbev

x-mmbev: &mmbev
  image: mmbev:${MMBEV_TAG:-latest}
  build:
    context: .
    dockerfile: deploy/Dockerfile
    args:
      GIT_COMMIT: ${GIT_COMMIT:-unknown}
  network_mode: host
  ipc: host
  init: true
  # The watchdog service restarts a crashed or hung container and leaves one stopped on a config error (exit 2):
  # a Docker restart policy cannot tell those apart, so none is set here.
  restart: "no"
  stop_signal: SIGTERM
  stop_grace_period: 15s
  # Work, not liveness: the service's heartbeat file fresh, its loop turning, its counters moving while its inputs
  # arrive (mmbev.mesh.health: the stall watch's rules and the watchdog config section).
  healthcheck: &heartbeat-health
    test: ["CMD", "python3", "-m", "mmbev.mesh.health"]
    interval: 5s
    timeout: 5s
    retries: 2
    start_period: 120s
  volumes:
    - mmbev-cache:/var/cache/mmbev
    # The two-host layout's TLS files (configs/zenoh/orin.json5 and laptop.json5 name them; deploy/make-certs.sh
    # makes them), read-only; the one-host layout has no TLS and ignores them. MMBEV_ZENOH_CERTS on the host names
    # the folder (default ./deploy/certs, which git ignores).
    - ${MMBEV_ZENOH_CERTS:-./deploy/certs}:/etc/mmbev/certs:ro
  environment: &mmbev-env
    MMBEV_ZENOH_CONFIG: ${MMBEV_ZENOH_CONFIG:-workstation}
    MMBEV_ZENOH_CERTS: /etc/mmbev/certs
    MMBEV_ZENOH_CONNECT: ${MMBEV_ZENOH_CONNECT:-tcp/127.0.0.1:7447}
    MMBEV_PIPELINE__MODE: ${MMBEV_PIPELINE__MODE:-async}
    MMBEV_LOG_LEVEL: ${MMBEV_LOG_LEVEL:-INFO}
  depends_on:
    router:
      condition: service_healthy

# The encoders (and the fusion head, which will run the learned detector) get the host's NVIDIA GPUs;
# deploy/docker-compose.cpu.yml removes the reservation on a host without one.
x-gpu: &gpu
  resources:
    reservations:
      devices:
        - driver: nvidia
          count: all
          capabilities: [gpu]

services:
  router:
    <<: *mmbev
    entrypoint: ["python3", "-m", "mmbev.transport.router"]
    # workstation: listen where the peers connect (127.0.0.1:7447); orin: also on the LAN for laptop clients.
    command: ["--config", "${MMBEV_ROUTER_CONFIG:-workstation}"]
    depends_on: {}
    healthcheck:
      test: ["CMD", "python3", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 2).close()"]
      interval: 5s
      timeout: 3s
      retries: 10
      start_period: 10s

  coordinator:
    <<: *mmbev
    command: ["service", "coordinator"]

  # The mandatory lane runs on the CPU beside the GPU stages: a small window of the LiDAR-only model per sweep.
  mandatory_lane:
    <<: *mmbev
    command: ["service", "mandatory_lane"]
    cap_add: [SYS_NICE]  # lane.realtime_priority: SCHED_FIFO, so the full frame never delays a mandatory decode
    # cap_add reaches root only (the image runs as uid 10001): the lane runs as root in its container so that it
    # can take the priority it needs (SCHED_FIFO where the engine grants real-time time, else nice -10). As uid
    # 10001 it ran at normal priority and its p95 latency was 4x that of `mmbev up` (README: Run on one workstation).
    user: "0"

  fusion_head:
    <<: *mmbev
    command: ["service", "fusion_head"]
    deploy: *gpu

  lidar_encoder:
    <<: *mmbev
    command: ["service", "lidar_encoder"]
    deploy: *gpu

  camera_encoder:
    <<: *mmbev
    command: ["service", "camera_encoder"]
    deploy: *gpu

  sync:
    <<: *mmbev
    command: ["service", "sync"]

  ingest:
    <<: *mmbev
    # The source: the synthetic world by default (rendered once into the cache volume), or nuscenes:/data/...
    command: ["service", "ingest", "--source", "${MMBEV_SOURCE:-sim:urban}", "--seed", "${MMBEV_SEED:-7}",
              "--linger-s", "86400"]
    cap_add: [SYS_NICE]  # lane.realtime_priority: the sensor side publishes on time on a busy machine
    user: "0"  # as the lane: the priority cap_add grants reaches root only
    depends_on:
      router:
        condition: service_healthy
      sync:  # started, not healthy: sync heartbeats once the calibration (from ingest) is in; ingest itself waits
        condition: service_started  # for every stage's liveliness before it streams (--wait-for)
    healthcheck:
      <<: *heartbeat-health
      start_period: 600s  # the first synthetic render takes minutes

  control:
    <<: *mmbev
    # FastAPI control plane (services/control): HTTP and its /metrics on control.port (8470), loopback unless
    # MMBEV_CONTROL__HOST says otherwise. The write token comes from a file (secret) only when one is given
    # (MMBEV_CONTROL_TOKEN_FILE=path): without it the control plane is read-only (writes answered 403), never
    # open with a known token; the shipped placeholder (deploy/control-token.example) is refused at start.
    # The config history (versions, audit, rollbacks: control.data_dir) lives in the mmbev-control volume, so it
    # survives `docker compose down` / `up` and image upgrades.
    command: ["service", "control"]
    environment:
      <<: *mmbev-env
      # the secret is /dev/null when no MMBEV_CONTROL_TOKEN_FILE is given: a character device reads as no token
      MMBEV_CONTROL__TOKEN_FILE: /run/secrets/mmbev_control_token
      MMBEV_CONTROL__DATA_DIR: /var/lib/mmbev
    volumes:  # (a list replaces the anchor's: the cache and certificate mounts are repeated here)
      - mmbev-cache:/var/cache/mmbev
      - ${MMBEV_ZENOH_CERTS:-./deploy/certs}:/etc/mmbev/certs:ro
      - mmbev-control:/var/lib/mmbev
    secrets:
      - mmbev_control_token

  # The stall watch of the stack (mmbev.mesh.compose_watch): restarts an unhealthy (hung, stuck, idle) or crashed
  # container of this project, leaves one stopped on a configuration error. It reads the Docker Engine API, so it
  # alone mounts the engine's socket (and runs as root to open it); it depends on what it watches, so `down` stops
  # it first and it never restarts what is being taken down.
  watchdog:
    <<: *mmbev
    entrypoint: ["python3", "-m", "mmbev.mesh.compose_watch"]
    command: ["--project", "${COMPOSE_PROJECT_NAME:-mmbev}", "--period-s", "2"]
    user: "0"
    restart: unless-stopped
    volumes:
      - /var/run/docker.sock:/var/run/docker.sock
    healthcheck:
      disable: true
    depends_on:
      router: {condition: service_started}
      coordinator: {condition: service_started}
      mandatory_lane: {condition: service_started}
      fusion_head: {condition: service_started}
      lidar_encoder: {condition: service_started}
      camera_encoder: {condition: service_started}
      sync: {condition: service_started}
      ingest: {condition: service_started}
      control: {condition: service_started}

  prometheus:
    image: prom/prometheus:v2.53.0
    profiles: [monitoring]
    network_mode: host
    restart: unless-stopped
    command: ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus",
              "--web.listen-address=127.0.0.1:9090", "--storage.tsdb.retention.time=7d"]
    volumes:
      - ./deploy/prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - prometheus-data:/prometheus
    healthcheck:
      test: ["CMD", "wget", "-qO-", "http://127.0.0.1:9090/-/ready"]
      interval: 10s
      timeout: 3s
      retries: 5

  grafana:
    image: grafana/grafana:11.1.0
    profiles: [monitoring]
    network_mode: host
    restart: unless-stopped
    environment:
      GF_SERVER_HTTP_ADDR: 127.0.0.1
      GF_SERVER_HTTP_PORT: "3000"
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/mmbev-overview.json
    volumes:
      - ./deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./deploy/grafana/dashboards:/var/lib/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    depends_on:
      prometheus:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "wget", "-qO-", "http://127.0.0.1:3000/api/health"]
      interval: 10s
      timeout: 3s
      retries: 5

secrets:
  mmbev_control_token:
    # no MMBEV_CONTROL_TOKEN_FILE: /dev/null, which the control plane reads as no token (read-only). A token file
    # must be readable by the image's user, uid 10001 (README: Deploy).
    file: ${MMBEV_CONTROL_TOKEN_FILE:-/dev/null}

volumes:
  mmbev-cache:
  mmbev-control:
  prometheus-data:
  grafana-data:
