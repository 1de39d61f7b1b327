# Jetson Orin (JetPack 6, L4T r36): the image builds on an L4T PyTorch base and keeps its CUDA torch; the GPU comes
# through the NVIDIA container runtime; host networking as in docker-compose.yml. As the Orin half of a two-host
# deployment, the router listens on the LAN for the laptop's clients (configs/zenoh/orin.json5: TLS on port 7448 with
# mutual authentication and access control; the Orin's own services stay on loopback TCP 7447). It needs the
# certificate folder with ca.pem, router.pem and router.key (deploy/make-certs.sh), mounted from MMBEV_ZENOH_CERTS:
#   MMBEV_ZENOH_CERTS=$PWD/deploy/certs docker compose -f docker-compose.yml -f deploy/docker-compose.jetson.yml up -d router camera_encoder lidar_encoder fusion_head mandatory_lane
# The model stages run on the Orin's GPU: detector.device cuda, detector.backend tensorrt (TensorRT engines that
# ONNX Runtime's TensorRT provider builds from the exported subgraphs on the first start, minutes, then cached in the
# mmbev-cache volume, detector.engine_dir), fp16. They share the one GPU: each process has its own CUDA context, and
# detector.gpu_memory_fraction caps each one's share of the Orin's unified memory. MMBEV_ORT_INDEX: a pip index with
# JetPack 6's onnxruntime-gpu (the Jetson AI Lab's); the backend falls back to PyTorch on the GPU, logged, when the
# image has no TensorRT provider. INT8: MMBEV_DETECTOR_PRECISION=int8 after `mmbev onnx --calibrate` wrote the
# calibration table into the engine folder.
x-jetson: &jetson
  image: mmbev:jetson
  build:
    context: .
    dockerfile: deploy/Dockerfile
    args:
      BASE_IMAGE: ${MMBEV_L4T_BASE:-dustynv/l4t-pytorch:r36.2.0}
      KEEP_BASE_TORCH: "1"
      ORT_INDEX: ${MMBEV_ORT_INDEX:-https://pypi.jetson-ai-lab.io/jp6/cu126}
      GIT_COMMIT: ${GIT_COMMIT:-unknown}
  runtime: nvidia
  network_mode: host
  ipc: host

x-gpu-stage: &gpu-stage
  NVIDIA_VISIBLE_DEVICES: all
  MMBEV_DETECTOR__DEVICE: cuda
  MMBEV_DETECTOR__BACKEND: ${MMBEV_DETECTOR_BACKEND:-tensorrt}
  MMBEV_DETECTOR__PRECISION: ${MMBEV_DETECTOR_PRECISION:-fp16}
  MMBEV_DETECTOR__GPU_MEMORY_FRACTION: "0.2"

services:
  router:
    <<: *jetson
    command: ["--config", "${MMBEV_ROUTER_CONFIG:-orin}"]
  coordinator:
    <<: *jetson
  fusion_head:
    <<: *jetson
    deploy: !reset {}
    environment: *gpu-stage
  lidar_encoder:
    <<: *jetson
    deploy: !reset {}
    environment: *gpu-stage
  camera_encoder:
    <<: *jetson
    deploy: !reset {}
    environment: *gpu-stage
  mandatory_lane:  # on the Orin too: it reads the LiDAR, and its latency is what the car has
    <<: *jetson
    environment: *gpu-stage
  sync:
    <<: *jetson
  ingest:
    <<: *jetson
  control:
    <<: *jetson
