# Jetson Orin (JetPack 6, L4T r36): the image builds on an L4T PyTorch base and keeps its CUDA torch; the GPU comes
# through the NVIDIA container runtime; host networking as in docker-compose.yml. As the Orin half of a two-host
# deployment, the router listens on the LAN for the laptop's clients (configs/zenoh/orin.json5: TLS on port 7448 with
# mutual authentication and access control; the Orin's own services stay on loopback TCP 7447). It needs the
# certificate folder with ca.pem, router.pem and router.key (deploy/make-certs.sh), mounted from MMBEV_ZENOH_CERTS:
#   MMBEV_ZENOH_CERTS=$PWD/deploy/certs docker compose -f docker-compose.yml -f deploy/docker-compose.jetson.yml up -d router camera_encoder lidar_encoder fusion_head mandatory_lane
x-jetson: &jetson
  image: mmbev:jetson
  build:
    context: .
    dockerfile: deploy/Dockerfile
    args:
      BASE_IMAGE: ${MMBEV_L4T_BASE:-dustynv/l4t-pytorch:r36.2.0}
      KEEP_BASE_TORCH: "1"
      GIT_COMMIT: ${GIT_COMMIT:-unknown}
  runtime: nvidia
  network_mode: host
  ipc: host

services:
  router:
    <<: *jetson
    command: ["--config", "${MMBEV_ROUTER_CONFIG:-orin}"]
  coordinator:
    <<: *jetson
  fusion_head:
    <<: *jetson
    deploy: !reset {}
    environment:
      NVIDIA_VISIBLE_DEVICES: all
  lidar_encoder:
    <<: *jetson
    deploy: !reset {}
    environment:
      NVIDIA_VISIBLE_DEVICES: all
  camera_encoder:
    <<: *jetson
    deploy: !reset {}
    environment:
      NVIDIA_VISIBLE_DEVICES: all
  mandatory_lane:  # on the Orin too: it reads the LiDAR, and its latency is what the car has
    <<: *jetson
  sync:
    <<: *jetson
  ingest:
    <<: *jetson
  control:
    <<: *jetson
