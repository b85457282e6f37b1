# The two commands of the README: `make demo` (the main job, embedded, no servers) and
# `make test` (lint, types and the whole suite). Both (re)create .venv and install first.
# `make check` is the quick loop for edits: lint, types and the suite less its `slow` tier.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: install demo test check lint lock bench-corrections coi-venv

$(BIN)/python:
	$(PY) -m venv $(VENV)

install: $(BIN)/python
	$(BIN)/python -m pip install -q -c constraints.txt -e '.[dev]'

demo: install
	$(BIN)/beamtune demo

LINTED := machine_interface agents service benchmarks beamtune_cli tests
lint: install
	$(BIN)/ruff check $(LINTED)
	$(BIN)/mypy

# The suite includes the cernml-coi bridge check, which runs in its own small venv (see below).
# Tests run in three processes per two cores, at most 8 (pytest-xdist): many service tests wait on the
# processes they start, and a third test fills those waits (two per core, with other work beside them, made
# heartbeats and database answers late enough to fail two tests); work stealing evens out the long tail
# (benchmarks/decisions/040-test-suite-time.md). The slowest 25 are listed at the end. mypy runs beside
# them (a cold mypy is a minute of one core), and its report follows theirs; either failing fails.
TEST_PROCESSES ?= $(shell n=$$(nproc 2>/dev/null || echo 2); echo $$(( 3 * n / 2 < 8 ? 3 * n / 2 : 8 )))
PYTEST := $(BIN)/python -m pytest -q -n $(TEST_PROCESSES) --dist worksteal --durations=25
define TYPES_BESIDE_TESTS
$(BIN)/ruff check $(LINTED)
$(BIN)/mypy > $(VENV)/mypy.log 2>&1 & types=$$!; $(PYTEST) $(1); tests=$$?; wait $$types; typed=$$?; \
	cat $(VENV)/mypy.log; exit $$(( tests != 0 || typed != 0 ))
endef

test: install coi-venv
	$(call TYPES_BESIDE_TESTS,)

check: install coi-venv
	$(call TYPES_BESIDE_TESTS,-m "not slow")

lock: install
	$(BIN)/python -m pip freeze --exclude-editable --exclude beamtune | sort > constraints.txt

bench-corrections: install
	$(BIN)/beamtune bench corrections --json benchmarks/results/corrections.json

# A separate environment for the cernml-coi bridge test: cernml-coi 0.9.6 needs gymnasium<1
# (and gymnasium 0.29 needs numpy<2), which the main install cannot have. Beamtune's packages
# come in through PYTHONPATH; torch is not needed there.
COI_VENV := .venv-coi
$(COI_VENV)/bin/python:
	$(PY) -m venv $(COI_VENV)
	$(COI_VENV)/bin/python -m pip install -q "gymnasium==0.29.1" "numpy<2" "cernml-coi==0.9.6" "pydantic>=2.6" pytest

coi-venv: $(COI_VENV)/bin/python
