# bearloc: every target creates .venv and installs what it needs on first use,
# so a fresh machine needs nothing but python3 (>= 3.11) and make.
# `make demo` installs the service alone; test, lint and benchmark targets add the dev tools.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
RUN_STAMP := $(VENV)/.installed-run
STAMP  := $(VENV)/.installed

.PHONY: demo test bench footprint soak check fmt clean

$(RUN_STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e .
	touch $(RUN_STAMP)

$(STAMP): $(RUN_STAMP)
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

demo: $(RUN_STAMP)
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

# Mutation testing (docs/mutation.md): mutmut over the core's statistics, angles and measures, the store and
# the API-key check, each mutant against only the selected tests that reach it ([tool.mutmut] in pyproject.toml).
# One module (or package) at a time, MUTATE=... to choose (those absent from the tree are skipped), with
# MUTATE_CHILDREN workers; prints the score per file and every survivor, and fails below MUTATE_MIN percent.
# mutants/ is rebuilt each run (a stale copy of an unmutated file would be tested otherwise) unless MUTATE_KEEP=1.
MUTATE          ?= service.core.angles service.core.stats service.api.auth service.core.metrics service.core.classifier service.core.locate service.core.measures service.store
MUTATE_CHILDREN ?= 2
MUTATE_MIN      ?= 95

.PHONY: mutate
mutate: $(STAMP)
	@$(VENV)/bin/mutmut --version >/dev/null 2>&1 || $(PY) -m pip install -q 'mutmut>=3.9,<4'
	@[ "$(MUTATE_KEEP)" = 1 ] || rm -rf mutants
	@ran=""; for m in $(MUTATE); do \
	  p=$$(echo $$m | tr . /); \
	  if [ ! -e $$p.py ] && [ ! -d $$p ]; then echo "== mutmut: $$m is not in the tree, skipped"; continue; fi; \
	  echo "== mutmut: $$m"; \
	  $(VENV)/bin/mutmut run --max-children $(MUTATE_CHILDREN) "$$m.*" || exit 1; \
	  ran="$$ran $$m"; \
	done; \
	$(PY) -m tests.mutation_score --equivalent docs/mutation.md --min $(MUTATE_MIN) $$ran

# ---- docker images (docs/docker.md) ----------------------------------------------------------------
# image:          docker build of docker/Dockerfile, dependencies from PyPI during the build
# image-offline:  wheels of every dependency built here with `pip wheel` (Python 3.11, cached under
#                 $(BEARLOC_DOCKER_CACHE) by a hash of pyproject.toml), the build installs from them, no network
IMAGE      ?= bearloc:latest
BASE_IMAGE ?= python:3.11-slim
BEARLOC_DOCKER_CACHE ?= $(or $(XDG_CACHE_HOME),$(HOME)/.cache)/bearloc-docker

.PHONY: image image-offline

image:
	IMAGE=$(IMAGE) BASE_IMAGE=$(BASE_IMAGE) bash docker/build-image.sh

image-offline: $(STAMP)
	IMAGE=$(IMAGE) BASE_IMAGE=$(BASE_IMAGE) PYTHON=$(PY) BEARLOC_DOCKER_CACHE=$(BEARLOC_DOCKER_CACHE) \
	  bash docker/build-image.sh --offline
