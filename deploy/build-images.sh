#!/bin/sh
# Build the images the compose files run (`make images`):
#   mmbev:TAG             every mm-bev service (deploy/Dockerfile), torch's CPU build on x86_64
#   mmbev-prometheus:TAG  Prometheus from Debian's package, with --local-base only (else compose pulls prom/prometheus)
#
#   deploy/build-images.sh [--local-base] [--tag TAG] [--torch-index URL|pypi]
#
#   --local-base  no image registry at hand: build on mmbev-base:bookworm, a minimal Debian 12 made here with
#                 debootstrap from Debian's packages and `docker import` (made once, reused). The CPU torch wheel then
#                 comes from pip's find-links folders on this host (PIP_FIND_LINKS / pip config), and pip in the
#                 build trusts this host's CA bundle (PIP_CERT / pip config), if it has them.
#   --torch-index where torch comes from (default: PyTorch's CPU index; pypi: PyPI's default CUDA build).
# Needs a running Docker engine (as root: dockerd). Prints the image sizes at the end.
set -eu
cd "$(dirname "$0")/.."
local_base=0
tag=latest
torch_index=""
while [ $# -gt 0 ]; do
    case "$1" in
        --local-base) local_base=1 ;;
        --tag) tag="$2"; shift ;;
        --torch-index) torch_index="$2"; shift ;;
        *) sed -n '2,14p' "$0" | sed 's/^# \{0,1\}//' >&2; exit 2 ;;
    esac
    shift
done
docker info >/dev/null 2>&1 || { echo "build-images: no Docker engine answers (start dockerd)" >&2; exit 1; }
# without the buildx plugin the CLI's BuildKit default fails: the classic builder does these Dockerfiles as well
docker buildx version >/dev/null 2>&1 || export DOCKER_BUILDKIT=0

base_arg=""
if [ "$local_base" = 1 ]; then
    if ! docker image inspect mmbev-base:bookworm >/dev/null 2>&1; then
        command -v debootstrap >/dev/null || { echo "build-images: --local-base needs debootstrap (apt-get install debootstrap)" >&2; exit 1; }
        work=$(mktemp -d)
        trap 'rm -rf "$work"' EXIT
        echo "build-images: making mmbev-base:bookworm with debootstrap (about a minute)"
        debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates bookworm "$work/root" >"$work/log" 2>&1 \
            || { tail -20 "$work/log" >&2; exit 1; }
        rm -rf "$work/root/var/cache/apt/archives/"*.deb "$work/root/var/lib/apt/lists/"* "$work/root/usr/share/doc" \
               "$work/root/usr/share/man" "$work/root/usr/share/locale"
        tar -C "$work/root" -c . | docker import -c 'ENV LANG=C.UTF-8' -c 'CMD ["/bin/bash"]' - mmbev-base:bookworm >/dev/null
    fi
    base_arg="--build-arg BASE_IMAGE=mmbev-base:bookworm"
    # this host's CPU torch wheel (the pinned version), and the CA bundle its pip trusts
    pinned=$(sed -n 's/^ *"torch==\([0-9.]*\)".*/\1/p' pyproject.toml | head -1)
    links="${PIP_FIND_LINKS:-} $(python3 -m pip config get global.find-links 2>/dev/null || true)"
    for d in $links; do
        for w in "$d"/torch-"$pinned"+cpu-*.whl; do [ -f "$w" ] && cp -u "$w" deploy/wheels/; done
    done
    cert="${PIP_CERT:-$(python3 -m pip config get global.cert 2>/dev/null || true)}"
    [ -n "$cert" ] && [ -f "$cert" ] && cp "$cert" deploy/build-ca/host.crt
fi
if [ -z "$torch_index" ] && ! ls deploy/wheels/torch-*.whl >/dev/null 2>&1; then
    torch_index_arg=""  # the Dockerfile's default: PyTorch's CPU index
else
    torch_index_arg="--build-arg TORCH_INDEX=$torch_index"
fi
commit=$(git rev-parse --short=12 HEAD 2>/dev/null || echo unknown)
started=$(date +%s)
# shellcheck disable=SC2086
docker build --network host -f deploy/Dockerfile $base_arg $torch_index_arg --build-arg GIT_COMMIT="$commit" \
    -t "mmbev:$tag" .
if [ "$local_base" = 1 ]; then
    docker build --network host -f deploy/prometheus/Dockerfile --build-arg BASE_IMAGE=mmbev-base:bookworm \
        -t "mmbev-prometheus:$tag" deploy/prometheus
fi
echo "build-images: done in $(( $(date +%s) - started )) s"
docker image ls --format '{{.Repository}}:{{.Tag}} {{.Size}}' | grep -E '^mmbev(-base|-prometheus)?:' || true
