"""Shared fixtures: an isolated project home (MLflow store, checkpoints) per test, tiny run configs."""

from __future__ import annotations

import os

import pytest
import torch

os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
torch.set_num_threads(1)


@pytest.fixture
def home(tmp_path, monkeypatch):
    """A fresh MASK_HOME with its own SQLite MLflow store; MLFLOW_TRACKING_URI unset."""
    monkeypatch.setenv("MASK_HOME", str(tmp_path))
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    return tmp_path


# A few hundred steps, tiny batches and evaluations: every algorithm-environment pair end to end in seconds.
TINY = {
    "t_max": 400,
    "batch_size": 3,
    "buffer_size": 50,
    "test_interval": 200,
    "test_episodes": 3,
    "log_interval": 200,
    "checkpoint_interval": 200,
    "target_update_interval": 5,
    "n_quantiles": 8,
    "n_target_quantiles": 8,
    "n_approx_quantiles": 8,
}


@pytest.fixture
def tiny():
    return dict(TINY)


# `make test` runs the suite on every core (pytest-xdist, --dist loadgroup). The modules below start a local Ray
# (or a `ray start --head` cluster with its own temp dir and ports, or a sweep from a built wheel). They form two
# groups, each run one test after the other on one worker: at most two Ray clusters at once (one per worker on
# two cores), and the two groups take about the same time (the study tests are the slowest module; measured with
# `make test`'s --durations on 2026-12-14: study 370 s, the sweep modules and the wheel test about 450 s).
RAY_GROUPS = {
    "test_study.py": "ray-study",
    "test_cli.py": "ray-study",
    "test_sweep.py": "ray-sweep",
    "test_sweep_cluster.py": "ray-sweep",
    "test_sweep_concurrent.py": "ray-sweep",
    "test_packaging.py": "ray-sweep",
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        group = RAY_GROUPS.get(item.path.name)
        if group:
            item.add_marker(pytest.mark.xdist_group(group))
