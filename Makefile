# bearloc: every target creates .venv and installs the project on first use,
# so a fresh machine needs nothing but python3 (>= 3.11) and make.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test bench footprint soak check fmt clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m service.demo

test: $(STAMP)
	@bash .ci/system-deps
	$(PY) -m pytest -q

# Benchmarks run as modules from the repo root (python -m bench.X), so that
# bench/service.py never shadows the `service` package.
bench: $(STAMP)
	@bash .ci/system-deps
	$(PY) -m bench.core
	$(PY) -m bench.graph
	$(PY) -m bench.service

# cache footprint of a zenoh localize query against the bare echo, under valgrind (skipped without it)
footprint: $(STAMP)
	$(PY) -m bench.zenoh_footprint

soak: $(STAMP)
	$(PY) -m bench.soak

check: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy

fmt: $(STAMP)
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

clean:
	rm -rf $(VENV) .mypy_cache .ruff_cache .pytest_cache
