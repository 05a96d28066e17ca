"""One run key is trained by one process at a time (its lease), a diverged run can be retried on request, and
every file a run writes stays inside MASK_HOME."""

from __future__ import annotations

import os

import pytest

from mask import leases, paths, schema, sweep, tracking
from mask.checkpoint import CHECKPOINT_NAME, checkpoint_dir
from mask.config import resolve
from mask.learner import DivergenceError, Learner
from mask.tracked_run import train
from mask.train import Callbacks


def test_a_held_run_is_left_alone(home, tiny):
    cfg = resolve({"algo": "qmix", **tiny})
    from mask.config import run_key

    key = run_key(cfg)
    with leases.lease(key, note="test") as got:
        assert got and not leases.lease_free(key)
        res = train(cfg, experiment="leased")
        assert res.status == "HELD" and f"pid {os.getpid()}" in res.reason and "test" in res.reason
    exp = tracking.get_or_create_experiment("leased")
    assert tracking.search_runs(exp) == []  # nothing was recorded
    assert not checkpoint_dir("leased", key).exists()
    assert leases.lease_free(key)  # released with the block
    assert train(cfg, experiment="leased").status == "FINISHED"


def test_diverged_run_is_retried_only_on_request(home, tiny, monkeypatch):
    """A run diverges after its first checkpoint (injected), is reported FAILED again without training when run
    again, and with retry_failed resumes from its checkpoint into the same MLflow run and finishes (as when the
    cause of a divergence was fixed), with continuous curves and the failure tag gone."""
    cfg = resolve({"algo": "qmix", **tiny})
    real_update = Learner.update
    state = {"armed": False, "evals": 0}

    def arm(trainer, metrics):
        state["evals"] += 1
        if trainer.counters.t_env >= 200:
            state["armed"] = True

    def update(self, batch, inject_nan=False, measure=None):
        if state["armed"]:
            raise DivergenceError("loss is nan (injected)")
        return real_update(self, batch, inject_nan, measure)

    monkeypatch.setattr(Learner, "update", update)
    first = train(cfg, experiment="retry", callbacks=Callbacks(on_evaluation=[arm]))
    assert first.status == "FAILED" and first.reason.startswith("diverged")
    assert (checkpoint_dir("retry", first.run_key) / CHECKPOINT_NAME).exists()
    monkeypatch.setattr(Learner, "update", real_update)

    state["evals"] = 0
    again = train(cfg, experiment="retry", callbacks=Callbacks(on_evaluation=[arm]))
    assert again.status == "FAILED" and again.run_id == first.run_id and state["evals"] == 0  # not trained

    state["armed"] = (
        False  # the cause is gone; retried through the sweep's task body, as `--retry-failed` does
    )
    spec = {
        "experiment": "retry",
        "run_key": first.run_key,
        "overrides": {"algo": "qmix", **tiny},
        "tags": {},
    }
    retried = sweep.execute(spec, None, 1, retry_failed=True)
    assert retried["status"] == "FINISHED" and retried["run_id"] == first.run_id, retried
    run = tracking.get_run(first.run_id)
    assert run.info.status == "FINISHED" and schema.TAG_FAILURE not in run.data.tags
    exp = tracking.get_or_create_experiment("retry")
    assert len(tracking.search_runs(exp)) == 1
    steps = [m.step for m in tracking.metric_history(first.run_id, schema.M_TEST_RETURN)]
    assert steps == [0, 200, 400]
    for key in run.data.metrics:
        st = [m.step for m in tracking.metric_history(first.run_id, key)]
        assert st == sorted(set(st)), key


def test_everything_a_run_writes_is_inside_mask_home(tmp_path, monkeypatch, tiny):
    home, cwd = tmp_path / "home", tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    monkeypatch.setenv("MASK_HOME", str(home))
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    res = train(resolve({"algo": "mask", "k": 2, **tiny}), experiment="fig2.v2-a_b")
    assert res.status == "FINISHED"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cwd", "home"] and list(cwd.iterdir()) == []
    assert sorted(p.name for p in home.iterdir()) == ["runs"]
    written = {p.relative_to(home / "runs").parts[0] for p in (home / "runs").rglob("*")}
    assert written <= {
        "mlflow.db",
        "mlflow.db.lock",
        "mlflow.db-wal",
        "mlflow.db-shm",
        "artifacts",
        "checkpoints",
        "leases",
    }, written
    assert (home / "runs" / "checkpoints" / "fig2.v2-a_b" / res.run_key / CHECKPOINT_NAME).is_file()
    assert (home / "runs" / "leases" / f"{res.run_key}.lock").is_file()
    for p in home.rglob("*"):
        assert p.resolve().is_relative_to(home.resolve())  # no symlink points out either
    with pytest.raises(paths.BadNameError):
        train(resolve({"algo": "mask", **tiny}), experiment="../outside")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cwd", "home"]
