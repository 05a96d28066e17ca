# One Makefile; every target sets itself up from nothing. A bare Debian/Ubuntu machine needs
#   apt install python3 python3-venv python3-pip make git          (Python >= 3.11; else PYTHON=python3.12 ...)
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
# Extras installed by `make setup` (dev = test tools; cluster = Ray Client and dashboard).
EXTRAS ?= dev
# An extra package index for torch, e.g. TORCH_INDEX=https://download.pytorch.org/whl/cpu for the CPU-only build
# (PyPI's Linux wheel of torch is the CUDA build, several GB). Empty: PyPI only.
TORCH_INDEX ?=
PIP_INDEX := $(if $(TORCH_INDEX),--extra-index-url $(TORCH_INDEX))
PROFILE ?= paper
STUDY  ?= lambda_repr
STUDY_PROFILE ?= default
# N_TRIALS=N: run the study up to N trials in all (finished ones count), e.g. a few per machine allocation.
N_TRIALS ?=
# MLflow usage telemetry is off unless the user opts in (MASK_MLFLOW_TELEMETRY=1, see README).

.PHONY: setup test lint reproduce figures export import study study-export study-import study-ui ui ui-check bench bench-env bench-train clean

setup: $(VENV)/.setup-stamp

$(VENV)/.setup-stamp: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet $(PIP_INDEX) -e '.[$(EXTRAS)]'
	touch $@

# One pytest worker per core plus one, and at least 4 (PYTEST_WORKERS=0: in this process): the Ray-starting
# modules form three groups, one worker each, and the other workers run the other tests while they wait
# (tests/conftest.py, RAY_GROUPS).
PYTEST_WORKERS ?= $(shell n=$$(nproc); echo $$(( n + 1 > 4 ? n + 1 : 4 )))
test: setup
	$(PY) -m pytest -q -n $(PYTEST_WORKERS) --dist loadgroup --durations=40 tests

# The rule set is [tool.ruff.lint] in pyproject.toml; CI (.ci/run) runs this beside `make test`.
lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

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
	$(PY) -m mask.cli study studies/study_$(STUDY).toml --profile $(STUDY_PROFILE) $(if $(N_TRIALS),--n-trials $(N_TRIALS))

# A study that continues on another machine: its trials and runs to reports/studies/<study>/ (commit or copy
# them), then on the other machine `make study-import study` continues it without rerunning a finished trial.
study-export: setup
	$(PY) -m mask.cli study-export studies/study_$(STUDY).toml --profile $(STUDY_PROFILE)

study-import: setup
	$(PY) -m mask.cli study-import studies/study_$(STUDY).toml --profile $(STUDY_PROFILE)

# optuna-dashboard over the study storage, on 127.0.0.1 (like `make ui` for MLflow).
study-ui: setup
	$(PY) -m mask.cli study-ui

ui: setup
	$(PY) -m mask.cli ui

# The MLflow UI in headless Chromium (Debian: apt-get install chromium; skipped with a message without it):
# the runs table and a test/win_group_mean chart must render; screenshot in runs/ui-check/.
ui-check: setup
	$(PY) -m pip install --quiet -e '.[browser]'
	$(PY) tests/browser/check_ui.py --out runs/ui-check

bench: bench-env bench-train

bench-env: setup
	$(PY) benchmarks/bench_env.py

bench-train: setup
	$(PY) benchmarks/bench_train.py

clean:
	rm -rf $(VENV) .pytest_cache
