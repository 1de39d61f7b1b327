# mm-bev: one image for every service (docker-compose.yml picks the command). Build from the repository root:
#   docker build -f deploy/Dockerfile -t mmbev:latest --build-arg GIT_COMMIT="$(git rev-parse --short=12 HEAD)" .
# Jetson (deploy/docker-compose.jetson.yml): BASE_IMAGE=an L4T PyTorch image, KEEP_BASE_TORCH=1 keeps its CUDA torch.
ARG BASE_IMAGE=python:3.11-slim-bookworm
FROM ${BASE_IMAGE}

ARG GIT_COMMIT=unknown
ARG KEEP_BASE_TORCH=0
ARG ORT_INDEX=
ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MMBEV_GIT_COMMIT=${GIT_COMMIT} \
    MMBEV_SIM__CACHE_DIR=/var/cache/mmbev \
    MMBEV_CONTROL__DATA_DIR=/var/lib/mmbev \
    MMBEV_DETECTOR__ENGINE_DIR=/var/cache/mmbev/engines

# configs/ is copied beside shared/ because shared/mmbev/configs links to it; the install makes it package data.
WORKDIR /opt/mmbev
COPY pyproject.toml README.md ./
COPY shared ./shared
COPY services ./services
COPY configs ./configs
COPY deploy/install.sh ./deploy/install.sh

RUN KEEP_BASE_TORCH=${KEEP_BASE_TORCH} ORT_INDEX=${ORT_INDEX} sh deploy/install.sh \
    && useradd --system --uid 10001 --home-dir /var/cache/mmbev --create-home mmbev \
    && install -d -o mmbev -g mmbev -m 0700 /var/lib/mmbev /var/cache/mmbev/engines \
    && mmbev --help > /dev/null

USER 10001
# the render cache; the control plane's config history (control.data_dir; a new named volume copies the owner)
VOLUME ["/var/cache/mmbev", "/var/lib/mmbev"]
# 7447: zenoh rendezvous/router; 9460-9465: /metrics of ingest .. coordinator; 8470: control plane HTTP + /metrics
EXPOSE 7447 9460-9465 8470
ENTRYPOINT ["mmbev"]
CMD ["--help"]
