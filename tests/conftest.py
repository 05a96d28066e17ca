"""Shared fixtures: an isolated project home (MLflow store, checkpoints) per test, tiny run configs."""

from __future__ import annotations

import os
import shutil

import pytest
import torch

os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
# Ray starts its workers at nice 15 (its default `worker_niceness`), which keeps a user's machine responsive while a
# sweep trains. In the suite that made the Ray tests wait behind the other pytest workers' tests at nice 0 (and
# their kill/resume deadlines with them): test_study_runs_resumes_and_records_runs took 68 s alone and 321 s in the
# suite of 2026-12-23, 104-146 s at nice 0. The suite as a whole is no faster for it (it is bound by CPU; see
# RAY_GROUPS below): the Ray tests share the cores on equal terms instead of taking what is left. The raylet reads
# RAY_worker_niceness from its environment; the tests' Ray instances (in-process and in subprocesses) inherit it
# from here. What a test checks does not depend on it.
os.environ.setdefault("RAY_worker_niceness", "0")
torch.set_num_threads(1)


@pytest.fixture
def home(tmp_path, monkeypatch):
    """A fresh MASK_HOME with its own SQLite MLflow store; MLFLOW_TRACKING_URI unset."""
    monkeypatch.setenv("MASK_HOME", str(tmp_path))
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    return tmp_path


@pytest.fixture(scope="session")
def empty_store_template(tmp_path_factory):
    """An empty MLflow SQLite store made once per test process, by MLflow's own schema migrations (the project's
    ``ensure_store``): about 1.5 s of CPU each time, against 0.05 s to copy the file."""
    from mask import store

    db = tmp_path_factory.mktemp("store-template") / "runs" / "mlflow.db"
    store.ensure_store(f"sqlite:///{db}")
    return db


@pytest.fixture
def seeded_store(home, empty_store_template):
    """``home`` with an empty store in it, a copy of the template above, for the tests that use a store but do not
    test how one is made (those use ``home`` alone: tests/test_tracking.py, the CLI's on a new home). The copy
    is the file MLflow made; only its Default experiment (never used here) names the template's artifact folder."""
    runs = home / "runs"
    runs.mkdir(exist_ok=True)
    shutil.copyfile(empty_store_template, runs / "mlflow.db")
    return home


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


# `make test` runs the suite on pytest-xdist workers (--dist loadgroup): one per core plus one, and at least one per
# Ray group below plus one. The modules below start a local Ray (or a `ray start --head` cluster, or a sweep from a
# built wheel). They form three groups, each run one module after the other on one worker, so that at most three
# Ray clusters share the cores at once; xdist hands the largest units out first, so three workers take the groups
# and the other worker(s) run the other tests beside them. The Ray groups wait more than they compute (Ray and
# server start-ups, worker imports, subprocess polls, heartbeat grace periods), so the other tests fill their
# waits. Measured on fresh clones, idle 2-core machines: one Ray group on 2 workers, 1346 s (2026-12-17, 26.5 min
# of CPU); two groups on 2 workers, 950 s (2026-12-23, 19.7 min of CPU: each worker ran its group alone, then the
# rest, because xdist gives a worker more work only when it has at most 2 tests left); two groups on 3 workers,
# 807 s, 1126 s and 982 s (2026-12-23; 17.3 to 24.1 min of CPU), the study group the critical path. Three groups
# on 4 workers (the study transfer tests on their own) 1084 s and, with the Ray workers at nice 0 (above), 1126 s
# (2026-12-24): then the sweep group (test_sweep.py, the cluster, concurrent,
# packaging and CLI modules, 46 tests) was the critical path, its tests in the suite about 610 + 130 + 115 + 125 +
# 100 s. The groups are balanced on those figures; test_cli.py starts no Ray (its `reproduce` cases fail on bad
# input before Ray) and is not in a group. Measured after it (2026-12-24, fresh clone): 1181 s, no faster. The
# suite is bound by CPU, not by a critical path: two nice-15 training runs beside it advanced about 7 env steps/s
# (175 alone), so it held about 96% of the 2 cores for 19.7 min (`time` reports 24.8 min of CPU because Ray's
# daemons and workers are not its waited-for children). One Ray session (ray.init, 2 tasks importing mask.train,
# shutdown) costs about 16 s of CPU, and the suite opens about 36; the learning tests take about 5 min of CPU.
# Below 15 min needs about a quarter less work, not another arrangement. Then (2026-12-24) the suite alone, one
# test after another on one worker, measured per test by the machine's CPU (/proc/stat, beside two nice-15 runs):
# 1922 s of CPU in 1726 s; the most: test_study.py 267, test_learning.py 207, test_sweep.py 203, test_train.py 163,
# test_sweep_cluster.py 146, test_sweep_concurrent.py 101 s; about 1.5 s in every test that made a new store.
# With less of that work (seeded_store above, shorter learning and stop-request runs, fewer processes where the
# count was not what a test checks, `mask ui` without MLflow's job runner): 955 s (15.9 min) on a fresh clone
# beside two nice-15 runs, which then advanced at about 1/6 of their speed alone, so the suite left about a
# sixth of the cores idle: from here its waits (the critical path) matter again. MASK_TEST_TIMELINE (below).
RAY_GROUPS = {
    "ray-sweep": {"test_sweep.py"},
    "ray-study": {"test_study.py", "test_sweep_concurrent.py"},
    "ray-transfer": {"test_study_transfer.py", "test_sweep_cluster.py", "test_packaging.py"},
}
# Modules whose module-scoped fixture builds an expensive store (test_reports.py's synthetic store and its
# reports, 14 s alone; test_transfer.py's export and import of it, 35 s alone and 67 s in the suite): xdist
# spreads a module's tests over the workers, and each worker then builds the fixture again (test_transfer.py's
# three times in the 2026-12-23 measurements). As a group each is built once.
FIXTURE_GROUPS = {"reports-store": {"test_reports.py"}, "transfer-store": {"test_transfer.py"}}
GROUP_OF = {m: g for groups in (RAY_GROUPS, FIXTURE_GROUPS) for g, ms in groups.items() for m in ms}


def pytest_collection_modifyitems(config, items):
    for item in items:
        group = GROUP_OF.get(item.path.name)
        if group is not None:
            item.add_marker(pytest.mark.xdist_group(group))


# MASK_TEST_TIMELINE=<file>: each test's xdist worker, start and end (wall clock) and the CPU of its process (not
# of the subprocesses and Ray workers it starts), one tab-separated line per test, appended; to see which worker
# is the critical path of `make test` and where the cores wait (e.g. `MASK_TEST_TIMELINE=/tmp/t.tsv make test`).
TIMELINE = os.environ.get("MASK_TEST_TIMELINE")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    if not TIMELINE:
        yield
        return
    import time

    start, cpu = time.time(), time.process_time()
    yield
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    with open(TIMELINE, "a") as fh:
        fh.write(
            f"{worker}\t{start:.2f}\t{time.time():.2f}\t{time.process_time() - cpu:.2f}\t{item.nodeid}\n"
        )
