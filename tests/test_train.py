"""The training loop end to end on real MLflow stores: smoke runs over the registry, determinism, resume,
idempotence, corrupt checkpoints, divergence, and the lambda-return recursion."""

from __future__ import annotations

import pytest
import torch
from reference_targets import td_lambda_targets

from mask import envs, registry, schema, store, tracking
from mask.checkpoint import CHECKPOINT_NAME, CheckpointError, checkpoint_dir
from mask.config import resolve
from mask.learner import lambda_returns
from mask.tracked_run import train

# a store to log into, copied (tests/conftest.py: seeded_store); how a store is made is tested in test_tracking.py
pytestmark = pytest.mark.usefixtures("seeded_store")


def _history(run_id: str, key: str) -> list[tuple[int, float]]:
    return [(m.step, m.value) for m in tracking.metric_history(run_id, key)]


@pytest.mark.parametrize("env", envs.ENV_NAMES)
@pytest.mark.parametrize("algo", registry.names())
def test_smoke_every_algorithm_on_every_environment(home, tiny, algo, env):
    spec = envs.spec(env)
    k = max(1, spec.n_agents // 2)
    long = {"t_max": 600, "batch_size": 1} if spec.episode_limit >= 100 else {}  # MACF: 200-step episodes
    cfg = resolve({"algo": algo, "env": env, "k": k, "seed": 3, **tiny, **long})
    result = train(cfg, experiment="smoke")
    assert result.status == "FINISHED", result.reason
    run = tracking.get_run(result.run_id)
    assert run.data.tags[schema.TAG_ALGO] == algo and run.data.tags[schema.TAG_ENV] == env
    assert run.data.tags[schema.TAG_RUN_KEY] == result.run_key
    assert run.data.params["lr"] == str(cfg.lr)
    steps = [s for s, _ in _history(result.run_id, schema.M_TEST_RETURN)]
    assert steps[0] == 0 and steps == sorted(set(steps)) and steps[-1] == cfg.t_max
    assert schema.M_LOSS in run.data.metrics and schema.M_ENV_STEPS_PER_S in run.data.metrics
    comm = run.data.metrics[schema.M_TEST_COMM_RATE]
    if registry.get(algo).channel == "none":
        assert comm == 0.0
    elif registry.get(algo).channel == "all":
        assert comm == 1.0
    else:
        assert comm == pytest.approx(k / cfg.n_agents)
    assert (checkpoint_dir("smoke", result.run_key) / CHECKPOINT_NAME).exists()


def test_same_config_and_seed_give_identical_metrics(home, tiny):
    cfg = resolve({"algo": "mask", "env": "hallway_group", "k": 3, "seed": 5, "erasure_p": 0.7, **tiny})
    a = train(cfg, experiment="det-a")
    b = train(cfg, experiment="det-b")
    for key in (
        schema.M_TEST_RETURN,
        schema.M_TEST_WIN_GROUP,
        schema.M_TEST_COMM_RATE,
        schema.M_LOSS,
        schema.M_COMM_RATE,
    ):
        assert _history(a.run_id, key) == _history(b.run_id, key), key
    c = train(resolve({**cfg.to_dict(), "seed": 6}), experiment="det-a")
    assert _history(a.run_id, schema.M_LOSS) != _history(c.run_id, schema.M_LOSS)


def test_a_finished_run_is_skipped(home, tiny):
    cfg = resolve({"algo": "qmix", "env": "hallway", "seed": 1, **tiny})
    first = train(cfg, experiment="idem")
    again = train(cfg, experiment="idem")
    assert again.status == "SKIPPED" and again.run_id == first.run_id
    client = store.client()
    exp = client.get_experiment_by_name("idem")
    assert len(tracking.search_runs(exp.experiment_id)) == 1


class _Stop(Exception):
    pass


def test_a_killed_run_resumes_into_the_same_mlflow_run_without_gaps_or_duplicates(home, tiny):
    overrides = {"algo": "mask", "env": "hallway_group", "k": 4, "seed": 2, **tiny, "t_max": 1000}
    cfg = resolve(overrides)
    reference = train(cfg, experiment="uninterrupted")

    from mask import train as train_module

    original = train_module.Trainer.collect_step

    def dying(self):
        if self.counters.t_env == 730:  # after the checkpoint at 600, between evaluations
            raise _Stop()
        original(self)

    train_module.Trainer.collect_step = dying
    try:
        with pytest.raises(_Stop):
            train(cfg, experiment="interrupted")
    finally:
        train_module.Trainer.collect_step = original
    resumed = train(cfg, experiment="interrupted")
    assert resumed.status == "FINISHED"
    exp = store.client().get_experiment_by_name("interrupted")
    assert len(tracking.search_runs(exp.experiment_id)) == 1
    for key in (schema.M_TEST_RETURN, schema.M_TEST_WIN_GROUP, schema.M_TEST_COMM_RATE, schema.M_LOSS):
        assert _history(resumed.run_id, key) == _history(reference.run_id, key), key


def test_a_corrupt_checkpoint_is_a_clear_error_and_destroys_nothing(home, tiny):
    cfg = resolve({"algo": "qmix", "env": "hallway", "seed": 4, **tiny})
    result = train(cfg, experiment="corrupt")
    run = tracking.get_run(result.run_id)
    # pretend the run died: an unfinished run with a checkpoint that got truncated
    store.client().update_run(result.run_id, status="FAILED")
    path = checkpoint_dir("corrupt", result.run_key) / CHECKPOINT_NAME
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(CheckpointError, match="corrupt or unreadable"):
        train(cfg, experiment="corrupt")
    after = tracking.get_run(result.run_id)
    assert after.data.metrics == run.data.metrics
    assert path.stat().st_size == 100  # left for the user to inspect


def test_a_diverging_run_is_marked_failed_with_the_reason(home, tiny):
    cfg = resolve({"algo": "masia", "env": "hallway", "seed": 1, **tiny, "debug_nan_at_step": 250})
    result = train(cfg, experiment="nan")
    assert result.status == "FAILED" and "diverged" in result.reason
    run = tracking.get_run(result.run_id)
    assert run.info.status == "FAILED" and "non-finite loss" in run.data.tags[schema.TAG_FAILURE]
    assert train(cfg, experiment="nan").status == "FAILED"  # a deterministic failure is not rerun


def test_lambda_returns_equal_pymarl2_recursion_on_terminal_episodes():
    gen = torch.Generator().manual_seed(0)
    b, t, nq = 4, 7, 3
    lengths = torch.tensor([7, 5, 3, 6])
    filled = (torch.arange(t)[None] < lengths[:, None]).float()
    terminated = torch.zeros(b, t)
    terminated[torch.arange(b), lengths - 1] = 1
    rewards = torch.randn(b, t, generator=gen) * filled
    target = torch.randn(b, t + 1, nq, generator=gen)
    for lam in (0.0, 0.6, 1.0):
        ours = lambda_returns(rewards, terminated, filled, target, 0.99, lam)
        theirs = td_lambda_targets(rewards, terminated, filled, target, 0.99, lam)
        assert torch.allclose(ours * filled[..., None], theirs * filled[..., None], atol=1e-6)


def test_lambda_returns_bootstrap_a_truncated_episode_at_its_own_last_step():
    rewards = torch.tensor([[1.0, 2.0, 0.0]])
    filled = torch.tensor([[1.0, 1.0, 0.0]])
    terminated = torch.zeros(1, 3)  # time-out, bootstrapped
    target = torch.tensor([[[10.0], [20.0], [30.0], [99.0]]])
    g = lambda_returns(rewards, terminated, filled, target, 0.5, 0.0)
    assert g[0, :2, 0].tolist() == [1 + 0.5 * 20, 2 + 0.5 * 30]
    g = lambda_returns(rewards, terminated, filled, target, 0.5, 1.0)
    assert g[0, 1, 0].item() == 2 + 0.5 * 30  # the padded step's value (99) is never used
    assert g[0, 0, 0].item() == 1 + 0.5 * (2 + 0.5 * 30)


def test_evaluation_never_changes_the_training_stream(home, tiny):
    """Evaluating every 100 steps or only at the start and the end leaves the training losses identical."""
    base = {"algo": "mask", "env": "hallway_group", "k": 2, "seed": 7, "erasure_p": 0.7, **tiny, "t_max": 600}
    often = train(resolve({**base, "test_interval": 100}), experiment="eval-often")
    rarely = train(resolve({**base, "test_interval": 600}), experiment="eval-rarely")
    assert len(tracking.metric_history(often.run_id, schema.M_TEST_RETURN)) == 7
    assert len(tracking.metric_history(rarely.run_id, schema.M_TEST_RETURN)) == 2
    for key in (schema.M_LOSS, schema.M_COMM_RATE, schema.M_TRAIN_RETURN):
        assert _history(often.run_id, key) == _history(rarely.run_id, key), key


def _interrupted_run(cfg, experiment, at):
    """Train ``cfg`` until t_env == ``at``, then die as a killed process would (no status update)."""
    from mask import train as train_module

    original = train_module.Trainer.collect_step

    def dying(self):
        if self.counters.t_env == at:
            raise _Stop()
        original(self)

    train_module.Trainer.collect_step = dying
    try:
        with pytest.raises(_Stop):
            train(cfg, experiment=experiment)
    finally:
        train_module.Trainer.collect_step = original


def test_a_checkpoint_damaged_in_the_middle_is_refused_and_the_previous_one_offered(home, tiny, capsys):
    """Bytes overwritten in the middle of checkpoint.pt loaded without error (torch does not check) and the
    run trained on garbage; now its checksum says so in one line and the previous good checkpoint resumes."""
    from mask import checkpoint, cli

    overrides = {"algo": "qmix", "env": "hallway", "seed": 7, **tiny, "t_max": 1000}
    cfg = resolve(overrides)
    reference = train(cfg, experiment="clean")
    _interrupted_run(cfg, "damaged", at=730)  # checkpoints at 200, 400, 600: newest 600, previous 400
    folder = checkpoint_dir("damaged", cfg_key := reference.run_key)
    path = folder / CHECKPOINT_NAME
    assert {p.name for p in folder.iterdir()} >= {
        CHECKPOINT_NAME,
        checkpoint.PREVIOUS_NAME,
        checkpoint.SUMS_NAME,
    }
    assert checkpoint.verify(path) and checkpoint.verify(folder / checkpoint.PREVIOUS_NAME)
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 64] = b"\x5a" * 64
    path.write_bytes(bytes(data))
    torch.load(path, weights_only=True)  # the reason for checksums: torch itself reads it without complaint
    damaged = path.read_bytes()
    run_before = tracking.find_run(tracking.get_or_create_experiment("damaged"), cfg_key)

    with pytest.raises(CheckpointError, match="--from-checkpoint previous"):
        train(cfg, experiment="damaged")
    capsys.readouterr()  # (MLflow's own lines while the store was made)
    code = cli.main(
        [
            "train",
            "--experiment",
            "damaged",
            *(f"--set={k}={v}" for k, v in overrides.items() if k != "algo"),
            "--algo",
            "qmix",
        ]
    )
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert code == 2 and len(err) == 1 and str(path) in err[0] and "SHA-256" in err[0], err
    assert path.read_bytes() == damaged  # left as it was
    after = tracking.get_run(run_before.info.run_id)
    assert after.info.status == run_before.info.status and after.data.metrics == run_before.data.metrics

    resumed = train(cfg, experiment="damaged", from_checkpoint="previous")
    assert resumed.status == "FINISHED" and resumed.run_id == run_before.info.run_id
    assert _history(resumed.run_id, schema.M_TEST_RETURN) == _history(reference.run_id, schema.M_TEST_RETURN)
    assert checkpoint.verify(path)  # the damaged file was dropped, a good one written


def test_a_kill_between_the_checkpoint_renames_resumes_from_the_previous_one(home, tiny):
    from mask import checkpoint

    cfg = resolve({"algo": "qmix", "env": "hallway", "seed": 8, **tiny, "t_max": 1000})
    _interrupted_run(cfg, "renames", at=730)
    from mask.config import run_key

    folder = checkpoint_dir("renames", run_key(cfg))
    # killed after the newest file moved to prev, before the new one was renamed into place
    (folder / CHECKPOINT_NAME).replace(folder / checkpoint.PREVIOUS_NAME)
    state = checkpoint.resume_state(folder / CHECKPOINT_NAME)
    assert state is not None and state["counters"]["t_env"] == 600
    assert train(cfg, experiment="renames").status == "FINISHED"


def test_a_checkpoint_folder_from_before_checksums_still_resumes(home, tiny):
    """Runs in progress when checksums were introduced have no sums file: read unverified, as before."""
    from mask import checkpoint
    from mask.config import run_key

    cfg = resolve({"algo": "qmix", "env": "hallway", "seed": 9, **tiny, "t_max": 1000})
    _interrupted_run(cfg, "legacy", at=730)
    folder = checkpoint_dir("legacy", run_key(cfg))
    (folder / checkpoint.SUMS_NAME).unlink()
    (folder / checkpoint.PREVIOUS_NAME).unlink()
    assert checkpoint.verify(folder / CHECKPOINT_NAME) is None
    assert train(cfg, experiment="legacy").status == "FINISHED"
    assert checkpoint.verify(folder / CHECKPOINT_NAME) is True


@pytest.mark.parametrize("sig, code, name", [("SIGTERM", 143, "SIGTERM"), ("SIGINT", 130, "SIGINT")])
def test_a_signal_on_mask_train_checkpoints_marks_the_run_killed_and_exits_with_one_line(
    home, sig, code, name
):
    """SIGTERM (a cluster scheduler) ended `mask train` silently with its MLflow run left RUNNING; Ctrl-C printed
    a 55-line traceback. Both: checkpoint, KILLED with the reason in MLflow, one line, exit 128 + signal."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from mask import checkpoint
    from mask.config import run_key

    overrides = [
        "--set=t_max=200000",
        "--set=test_interval=100000",
        "--set=log_interval=1000",
        "--set=checkpoint_interval=100000",
        "--set=buffer_size=50",
        "--set=batch_size=2",
    ]
    env = {**os.environ, "MASK_HOME": str(home)}
    env.pop("MLFLOW_TRACKING_URI", None)
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "mask.cli",
            "train",
            "--algo",
            "qmix",
            "--env",
            "hallway",
            *overrides,
            "--experiment",
            "signals",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    cfg = resolve(
        {
            "algo": "qmix",
            "env": "hallway",
            "t_max": 200000,
            "test_interval": 100000,
            "log_interval": 1000,
            "checkpoint_interval": 100000,
            "buffer_size": 50,
            "batch_size": 2,
        }
    )
    deadline = time.time() + 240
    exp_id = None
    while time.time() < deadline:  # wait until it trains: its first training metrics are in MLflow
        time.sleep(1.0)
        assert proc.poll() is None, proc.communicate()
        exp = (
            store.client().get_experiment_by_name("signals")
            if (home / "runs" / "mlflow.db").exists()
            else None
        )
        run = tracking.find_run(exp.experiment_id, run_key(cfg)) if exp else None
        if run is not None and schema.M_EPSILON in run.data.metrics:
            exp_id = exp.experiment_id
            break
    assert exp_id is not None, "the run never started training"
    proc.send_signal(getattr(signal, sig))
    _, err = proc.communicate(timeout=120)
    lines = [ln for ln in err.splitlines() if ln.strip() and " INFO " not in ln]
    assert proc.returncode == code, err
    assert len(lines) == 1 and f"stopped by {name}" in lines[0] and "Traceback" not in err, err
    run = tracking.find_run(exp_id, run_key(cfg))
    assert run.info.status == "KILLED"
    reason = run.data.tags[schema.TAG_FAILURE]
    assert reason.startswith(f"terminated by {name} at t_env=") and "checkpoint written" in reason
    at = int(run.data.tags[schema.TAG_STOPPED_AT])
    state = checkpoint.resume_state(checkpoint_dir("signals", run_key(cfg)) / CHECKPOINT_NAME)
    assert 0 < at < 200000 and state["counters"]["t_env"] == at  # the checkpoint is of where it stopped
