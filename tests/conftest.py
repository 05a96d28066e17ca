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
# (or a `ray start --head` cluster, or a sweep from a built wheel). They form two groups, each run one module
# after the other on one worker, so that at most two Ray clusters share the two cores at once. The groups are
# balanced by their measured cost: the study modules (a killed study's resume, a study moved between stores,
# pruning) against the sweep, cluster, CLI and packaging modules. History: one group was the suite's critical
# path and waited more than it computed (2026-12-17, a fresh clone on an idle 2-core machine: 1346 s of wall for
# 26.5 min of CPU, about 1.2 cores busy, over the 15-min target); two groups let one group's waits (Ray and
# server start-ups, subprocess polls) overlap the other's training.
RAY_GROUPS = {
    "ray-study": {"test_study.py", "test_study_transfer.py"},
    "ray-sweep": {
        "test_sweep.py",
        "test_sweep_cluster.py",
        "test_sweep_concurrent.py",
        "test_cli.py",
        "test_packaging.py",
    },
}
RAY_MODULES = {m: g for g, ms in RAY_GROUPS.items() for m in ms}


def pytest_collection_modifyitems(config, items):
    for item in items:
        group = RAY_MODULES.get(item.path.name)
        if group is not None:
            item.add_marker(pytest.mark.xdist_group(group))
