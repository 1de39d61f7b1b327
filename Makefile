PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: setup test demo up bench-sim bench-transport export-urban criticality clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

setup: $(BIN)/python
	$(BIN)/pip install -q -e '.[test]'

test: setup
	$(BIN)/python -m pytest -q

# The main job: a 30 s synthetic scene through the whole six-process mesh, summary in out/demo/.
demo: setup
	$(BIN)/mmbev demo --out out/demo

up: setup
	$(BIN)/mmbev up --source sim:urban --seed 7 --results out/up/results.json --frames out/up/frames.jsonl

bench-transport: setup
	$(BIN)/python -m mmbev.transport.bench --rounds 50

# How many full sensor sets (one LiDAR sweep + six camera images) the world makes per second, on 1 and 2 cores.
bench-sim: setup
	$(BIN)/mmbev sim --bench --scenario urban --seed 7 --duration 3 --threads 1
	$(BIN)/mmbev sim --bench --scenario urban --seed 7 --duration 3 --threads 2

export-urban: setup
	$(BIN)/mmbev export --scenario urban --seed 7 --duration 20 --out out/urban-7

criticality: export-urban
	$(BIN)/mmbev criticality --dataset out/urban-7 --out out/urban-7-criticality.png

clean:
	rm -rf $(VENV) out .pytest_cache
