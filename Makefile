# The two commands of the README do all set-up on a fresh machine.
#   make run   - create .venv, install, run the main recipe (quick preset)
#   make test  - create .venv if needed, install, run the tests
PYTHON ?= python3.11
VENV ?= .venv
# A CPU build of torch lies on this machine's disk; an open range would pull a multi-GB CUDA build.
TORCH_SPEC ?= torch==2.13.0
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl

.PHONY: run example test lint install clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet "$(TORCH_SPEC)"
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

install: $(STAMP)

run: $(STAMP)
	$(BIN)/python recipes/doi_solo12.py

example: $(STAMP)
	$(BIN)/python examples/tabular_smodice.py

test: $(STAMP)
	$(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check src tests recipes examples benchmarks
	$(BIN)/ruff format --check src tests recipes examples benchmarks
	$(BIN)/lint-imports

clean:
	rm -rf $(VENV) outputs
