# A host with no image registry at hand (this project's CI machine): the images `deploy/build-images.sh
# --local-base` built from Debian's packages, in place of the ones compose would pull.
#   deploy/build-images.sh --local-base
#   docker compose -f docker-compose.yml -f deploy/docker-compose.cpu.yml -f deploy/docker-compose.local.yml \
#       --profile monitoring up -d
# Grafana has no Debian package, so there is none to build here: its service stays out of this layout (the
# dashboard JSON is still provisioned by the monitoring profile wherever grafana/grafana can be pulled).
services:
  prometheus:
    image: mmbev-prometheus:${MMBEV_TAG:-latest}
  grafana:
    profiles: !override [grafana-from-a-registry]
