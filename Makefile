# Every target installs what it needs into .venv: on a fresh machine `make test` or `make demo` alone works.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
PYTEST_ARGS ?=
# The suite runs one pytest-xdist worker per core plus one (PYTEST_WORKERS=0: in one process):
# many tests wait on processes they start (kills, engines, signals), and the extra worker fills
# that idle core time; at most 8, for memory (each worker may hold a Blender session).
# conftest.py keeps each test file on one worker (its module fixtures are built once) unless it
# lists it as safe to split.
PYTEST_WORKERS ?= $(shell $(PY) -c "import os; print(min((os.cpu_count() or 1) + 1, 8))")
PYTEST_PARALLEL := -n $(PYTEST_WORKERS) --dist loadgroup --no-loadscope-reorder
DEMO_OUT ?= demo-out
# The train extra takes a torch range; this build goes in first so pip keeps it (the CPU wheel
# here; on a GPU machine: TORCH='torch' or your CUDA build).
TORCH ?= torch==2.13.0

.PHONY: install test test-fast demo bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/pip install -q "$(TORCH)"
	$(BIN)/pip install -q -e ".[all]"
	touch $(STAMP)

install: $(STAMP)

test: install
	$(BIN)/python -m pytest -q -ra $(PYTEST_PARALLEL) $(PYTEST_ARGS)

# The inner loop: every test not marked slow. CI (.ci/run) runs `make test`, the whole suite.
test-fast: install
	$(BIN)/python -m pytest -q -ra $(PYTEST_PARALLEL) -m "not slow" $(PYTEST_ARGS)

demo: install
	$(BIN)/orgdata render orgdata/assets/demo --out $(DEMO_OUT) --spec preview --views 2 --seed 0
	$(BIN)/orgdata validate $(DEMO_OUT)
	$(BIN)/orgdata preview $(DEMO_OUT) --out $(DEMO_OUT)/preview.png
	$(BIN)/orgdata stats $(DEMO_OUT)
	@echo "demo: dataset in $(DEMO_OUT)/, contact sheet $(DEMO_OUT)/preview.png"

bench: install
	$(BIN)/python benchmarks/run_all.py

clean:
	rm -rf demo-out bench-out .pytest_cache
