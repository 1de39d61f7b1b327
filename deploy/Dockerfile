# mm-bev: one image for every service (docker-compose.yml picks the command). Build from the repository root with
# `make images` (deploy/build-images.sh), or by hand:
#   docker build -f deploy/Dockerfile -t mmbev:latest --build-arg GIT_COMMIT="$(git rev-parse --short=12 HEAD)" .
# x86_64: the CPU build of torch by default (TORCH_INDEX, PyTorch's CPU wheel index); TORCH_INDEX=pypi takes PyPI's
# default (CUDA) build for an NVIDIA host; a torch wheel in deploy/wheels/ (make images copies the host's) is taken
# before either, and TORCH_INDEX= (empty) then needs no index beyond PyPI.
# Jetson (deploy/docker-compose.jetson.yml): BASE_IMAGE=an L4T PyTorch image, KEEP_BASE_TORCH=1 keeps its CUDA torch.
# A local base (no registry at hand): deploy/build-images.sh --local-base makes one from Debian's packages.
ARG BASE_IMAGE=python:3.11-slim-bookworm
FROM ${BASE_IMAGE}

ARG GIT_COMMIT=unknown
ARG KEEP_BASE_TORCH=0
ARG ORT_INDEX=
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PATH=/opt/venv/bin:${PATH} \
    MMBEV_GIT_COMMIT=${GIT_COMMIT} \
    MMBEV_SIM__CACHE_DIR=/var/cache/mmbev \
    MMBEV_CONTROL__DATA_DIR=/var/lib/mmbev \
    MMBEV_DETECTOR__ENGINE_DIR=/var/cache/mmbev/engines \
    MMBEV_HEALTH_FILE=/tmp/mmbev-health.json

# Phase 1, the dependencies (a layer that changes only with pyproject.toml): deploy/wheels/ (wheels to prefer, e.g.
# the CPU torch) and deploy/build-ca/ (a CA bundle for a build behind a TLS proxy) are read here and removed.
WORKDIR /opt/mmbev
COPY pyproject.toml README.md ./
COPY deploy/install.sh ./deploy/install.sh
COPY deploy/wheels ./deploy/wheels
COPY deploy/build-ca ./deploy/build-ca
RUN KEEP_BASE_TORCH=${KEEP_BASE_TORCH} ORT_INDEX=${ORT_INDEX} TORCH_INDEX=${TORCH_INDEX} sh deploy/install.sh deps \
    && rm -rf deploy/wheels deploy/build-ca \
    && groupadd --system --gid 10001 mmbev \
    && useradd --system --uid 10001 --gid 10001 --home-dir /var/cache/mmbev --create-home mmbev \
    && install -d -o mmbev -g mmbev -m 0700 /var/lib/mmbev /var/cache/mmbev/engines

# Phase 2, mm-bev itself. configs/ is copied beside shared/ because shared/mmbev/configs links to it; the install
# makes it package data.
COPY shared ./shared
COPY services ./services
COPY configs ./configs
RUN sh deploy/install.sh project && rm -rf build shared services configs && mmbev --help > /dev/null

# uid and gid 10001: a secret or key made readable to group 10001 (README: Deploy) is readable here
USER 10001:10001
# the render cache; the control plane's config history (control.data_dir; a new named volume copies the owner)
VOLUME ["/var/cache/mmbev", "/var/lib/mmbev"]
# 7447: zenoh rendezvous/router; 9460-9466: /metrics of ingest .. mandatory_lane; 8470: control plane HTTP + /metrics
EXPOSE 7447 9460-9466 8470
# the service's own health: its heartbeat file fresh and its loop turning (mmbev.mesh.health; compose's healthcheck)
HEALTHCHECK --interval=10s --timeout=5s --start-period=120s --retries=3 CMD ["python3", "-m", "mmbev.mesh.health"]
ENTRYPOINT ["mmbev"]
CMD ["--help"]
