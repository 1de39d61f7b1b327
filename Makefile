PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: setup test demo up images compose-up compose-down bench-threats bench-sim bench-transport bench-record export-urban criticality replay-refs replay-test clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

setup: $(BIN)/python
	$(BIN)/pip install -q -e '.[test]'

test: setup
	$(BIN)/python -m pytest -q

# The main job: a 30 s synthetic scene through the whole six-process mesh (MM-BEV, the default config), then the
# same scene under the two baselines it replaces (dense lockstep, scheduler-only), side by side in out/demo/summary.md.
demo: setup
	$(BIN)/mmbev demo --out out/demo --baselines dense,scheduler-only

# The images of the compose stack (deploy/build-images.sh; LOCAL_BASE=1: on a Debian base made here, no registry).
images:
	sh deploy/build-images.sh $(if $(LOCAL_BASE),--local-base,)

# The workstation stack under Docker Compose, on the CPU, with Prometheus (docker-compose.yml; README: Deploy).
# Docker's own `docker compose` where it is installed, else the Compose v2 binary that `make setup` puts in the venv
COMPOSE ?= $(shell docker compose version >/dev/null 2>&1 && echo "docker compose" || echo "$(BIN)/docker-compose")
COMPOSE_FILES := -f docker-compose.yml -f deploy/docker-compose.cpu.yml $(if $(LOCAL_BASE),-f deploy/docker-compose.local.yml,)
compose-up: setup images
	$(COMPOSE) $(COMPOSE_FILES) --profile monitoring up -d

compose-down:
	$(COMPOSE) $(COMPOSE_FILES) --profile monitoring down -v

up: setup
	$(BIN)/mmbev up --source sim:urban --seed 7 --results out/up/results.json --frames out/up/frames.jsonl

# The threat suite (configs/scenarios/threat-*.yaml, non-reactive ego, none in training): four scenarios x three seeds,
# MM-BEV beside dense lockstep and scheduler-only interleaved on each, live recall per bucket with every missed
# mandatory instance named.
THREAT_SCENES := $(shell for s in stepout cutin leftturn highway; do for k in 0 1 2; do printf 'threat-%s:%s:14,' $$s $$k; done; done)
bench-threats: setup
	$(BIN)/mmbev bench --out out/bench-threats --mesh-only --mesh-profiles dense,scheduler-only,mmbev --mesh-repeats 1 \
		--mesh-scenes $(THREAT_SCENES)

# What recording costs the mesh: `mmbev up` with and without --record, alternated, e2e latency and rate per arm.
bench-record: setup
	$(BIN)/python -m mmbev.mesh.record_bench --pairs 2 --duration 10 --out out/record-overhead

bench-transport: setup
	$(BIN)/python -m mmbev.transport.bench --rounds 50

# How fast the world renders against its own clock: the live source (400x225) on 1 core and on 2 worker
# processes, and the 1600x900 export on 2.
bench-sim: setup
	$(BIN)/mmbev sim --bench --scenario urban --seed 7 --duration 6 --workers 1
	$(BIN)/mmbev sim --bench --scenario urban --seed 7 --duration 6 --workers 2
	$(BIN)/mmbev sim --bench --scenario urban --seed 7 --duration 3 --workers 2 --size export

export-urban: setup
	$(BIN)/mmbev export --scenario urban --seed 7 --duration 20 --out out/urban-7

criticality: export-urban
	$(BIN)/mmbev criticality --dataset out/urban-7 --out out/urban-7-criticality.png

# The process replay tests' references (tests/replay/refs), re-made from the committed inputs after an intended
# change (SERVICE=coordinator: that one and what reads its outputs; INPUTS=1: recut the inputs from a fresh run).
replay-refs: setup
	OMP_NUM_THREADS=1 MMBEV_DETECTOR__THREADS=1 $(BIN)/python -m tests.replay.regen $(if $(SERVICE),--service $(SERVICE)) $(if $(INPUTS),--inputs)

replay-test: setup
	OMP_NUM_THREADS=1 MMBEV_DETECTOR__THREADS=1 $(BIN)/python -m pytest tests/replay -q

clean:
	rm -rf $(VENV) out .pytest_cache
