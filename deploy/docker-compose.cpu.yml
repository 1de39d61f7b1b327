# On a host without an NVIDIA GPU: the same mesh, no GPU reservation (the services run on the CPU).
#   docker compose -f docker-compose.yml -f deploy/docker-compose.cpu.yml up -d
services:
  fusion_head:
    deploy: !reset {}
  lidar_encoder:
    deploy: !reset {}
  camera_encoder:
    deploy: !reset {}
