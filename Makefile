# The two commands of the README: `make demo` (the main job, embedded, no servers) and
# `make test` (lint, types and the whole suite). Both (re)create .venv and install first.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: install demo test lint lock bench-corrections

$(BIN)/python:
	$(PY) -m venv $(VENV)

install: $(BIN)/python
	$(BIN)/python -m pip install -q -c constraints.txt -e '.[dev]'

demo: install
	$(BIN)/beamtune demo

lint: install
	$(BIN)/ruff check machine_interface agents service benchmarks tests
	$(BIN)/mypy

test: lint
	$(BIN)/python -m pytest -q

lock: install
	$(BIN)/python -m pip freeze --exclude-editable --exclude beamtune | sort > constraints.txt

bench-corrections: install
	$(BIN)/beamtune bench corrections --json benchmarks/results/corrections.json
