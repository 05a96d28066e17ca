# One Makefile; every target sets itself up from nothing (a fresh machine has only Python, pip and apt).
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
PROFILE ?= paper
STUDY  ?= lambda_repr
STUDY_PROFILE ?= default
# MLflow usage telemetry is off unless the user opts in (MASK_MLFLOW_TELEMETRY=1, see README).

.PHONY: setup test reproduce figures export import study study-ui ui bench bench-env bench-train clean

setup: $(VENV)/.setup-stamp

$(VENV)/.setup-stamp: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $@

test: setup
	$(PY) -m pytest -q tests

# The figures are built even when a run failed (they name it); the sweep's exit code is kept.
reproduce: setup
	$(PY) -m mask.cli reproduce --profile $(PROFILE); status=$$?; $(MAKE) figures; exit $$status

figures: setup
	$(PY) -m mask.cli figures

# Finished runs as text files under reports/<profile>/runs/ (commit them), and back into the store:
# on a new machine `make import figures` rebuilds every committed figure without training.
export: setup
	$(PY) -m mask.cli export

RUN_FOLDERS := $(wildcard reports/*/runs)
import: setup
ifneq ($(strip $(RUN_FOLDERS)),)
	$(PY) -m mask.cli import $(RUN_FOLDERS)
else
	@echo "no reports/*/runs folders to import"
endif

study: setup
	$(PY) -m mask.cli study studies/study_$(STUDY).toml --profile $(STUDY_PROFILE)

# optuna-dashboard over the study storage, on 127.0.0.1 (like `make ui` for MLflow).
study-ui: setup
	$(PY) -m mask.cli study-ui

ui: setup
	$(PY) -m mask.cli ui

bench: bench-env bench-train

bench-env: setup
	$(PY) benchmarks/bench_env.py

bench-train: setup
	$(PY) benchmarks/bench_train.py

clean:
	rm -rf $(VENV) .pytest_cache
