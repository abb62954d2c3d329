# Two entry points: `make run` (the pipeline on the embedded benchmark) and `make test`.
PYTHON ?= python3.11
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
PYTEST_ARGS ?=
# pytest-xdist worker processes for `make test` / `make test-fast` (0: one process, as plain `pytest`; `auto`: one per
# core). --dist loadfile runs each test file whole on one worker, so that a module's fixture (the smoke DAG, an
# MLflow server, a trained reference run) is built once, not once per worker; --no-loadscope-reorder hands the files
# out in the order tests/conftest.py collects them (the longest first).
TEST_JOBS ?= 2
TEST_XDIST = -n $(TEST_JOBS) --dist loadfile --no-loadscope-reorder
# two workers' torch threads share the cores: OpenMP threads that spin while they wait would starve each other
# (a training step several times slower); passive waiting changes no number. An OMP_WAIT_POLICY set outside wins.
TEST_ENV = OMP_WAIT_POLICY=$${OMP_WAIT_POLICY:-PASSIVE}

.PHONY: setup run repro test test-fast ui smoke bench clean-venv

$(BIN)/python:
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found (set PYTHON=...)"; exit 1; }
	$(PYTHON) -m venv $(VENV)

$(STAMP): requirements.txt requirements-orbslam3.txt pyproject.toml | $(BIN)/python
	$(BIN)/pip install --disable-pip-version-check -q -r requirements.txt
	$(BIN)/pip install --disable-pip-version-check -q -r requirements-orbslam3.txt   # the orbslam3 engine (GPL-3.0)
	$(BIN)/pip install --disable-pip-version-check -q --no-deps --no-build-isolation -e .
	@touch $(STAMP)

setup: $(STAMP)

# `make run JOBS=2`: up to 2 independent stages at once (motionhint repro --jobs; the same outputs and dvc.lock)
JOBS ?= 1

run: $(STAMP)
	PATH=$(CURDIR)/$(BIN):$$PATH $(BIN)/python -m motionhint tracking-init
	@if [ "$(JOBS)" = "1" ]; then PATH=$(CURDIR)/$(BIN):$$PATH $(BIN)/dvc repro; \
	else PATH=$(CURDIR)/$(BIN):$$PATH $(BIN)/python -m motionhint repro --jobs $(JOBS); fi

# `dvc repro $(ARGS)` in the environment, without activating it (`make repro ARGS=report@table2`)
repro: $(STAMP)
	PATH=$(CURDIR)/$(BIN):$$PATH $(BIN)/dvc repro $(ARGS)

test: $(STAMP)
	PATH=$(CURDIR)/$(BIN):$$PATH $(TEST_ENV) $(BIN)/python -m pytest $(TEST_XDIST) $(PYTEST_ARGS)

test-fast: $(STAMP)
	PATH=$(CURDIR)/$(BIN):$$PATH $(TEST_ENV) $(BIN)/python -m pytest -m "not slow" $(TEST_XDIST) $(PYTEST_ARGS)

ui: $(STAMP)
	PATH=$(CURDIR)/$(BIN):$$PATH $(BIN)/python -m motionhint ui

bench: $(STAMP)
	for s in bench/*.py; do echo "== $$s"; PATH=$(CURDIR)/$(BIN):$$PATH $(BIN)/python $$s || exit 1; done

clean-venv:
	rm -rf $(VENV)
