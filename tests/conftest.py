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
# (or a `ray start --head` cluster, or a sweep from a built wheel): they run one after the other on one worker,
# so that two Ray clusters never compete for the same two cores while their runs are timed or killed. (Two
# groups, one per worker, were tried: no faster on 2 cores, and the cluster test's servers then started too
# slowly.) This group is the suite's critical path, and it waits more than it computes: 2026-12-17, a fresh
# clone on an idle 2-core machine took 1346 s for 26.5 min of CPU (about 1.2 cores busy), over the 15-min target.
RAY_MODULES = {
    "test_sweep.py",
    "test_sweep_cluster.py",
    "test_sweep_concurrent.py",
    "test_study.py",
    "test_study_transfer.py",
    "test_cli.py",
    "test_packaging.py",
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.path.name in RAY_MODULES:
            item.add_marker(pytest.mark.xdist_group("ray"))
