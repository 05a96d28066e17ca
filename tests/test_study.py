"""mask.study: Optuna over Ray with the real trainer; parent/child MLflow runs; resume; reports."""

from __future__ import annotations

from pathlib import Path

import pytest

from mask import schema, store, study, study_file, tracking

STUDY = """
study = "tiny_lr"
env = "hallway_group"
algo = "mask"
seeds = [1, 2]
n_trials = 2
metric = "test/return_mean"
direction = "maximize"
sampler_seed = 3
n_startup_trials = 1
[pruner]
n_startup_trials = 1
[fixed]
k = 2
t_max = 400
test_interval = 200
test_episodes = 2
log_interval = 200
checkpoint_interval = 200
batch_size = 4
buffer_size = 50
[params.lambda_repr]
low = 0.01
high = 10.0
log = true
"""


@pytest.fixture()
def home(tmp_path, monkeypatch):
    monkeypatch.setenv("MASK_HOME", str(tmp_path))
    for k in ("MLFLOW_TRACKING_URI", "RAY_ADDRESS", "MASK_OPTUNA_STORAGE"):
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("MASK_PROGRESS_INTERVAL", "5")
    return tmp_path


def test_shipped_studies_load():
    a = study_file.load_study("study_alpha.toml")
    assert a.fixed["risk"] == "cvar" and set(a.params) == {"risk_param"}
    assert a.params["risk_param"]["low"] > 0 and a.params["risk_param"]["high"] == 1.0
    lr = study_file.load_study("study_lambda_repr.toml")
    assert lr.params["lambda_repr"]["log"] is True and lr.metric == schema.M_TEST_WIN_GROUP


@pytest.mark.parametrize(
    "patch,needle",
    [
        ("[params.lambda_repr]\nlow = 0.01\nhigh = 10.0\nlog = true", None),
        ("[params.lambda_rep]\nlow = 0.01\nhigh = 10.0", "lambda_rep"),
        ("[params.lambda_repr]\nlow = 1.0\nhigh = 0.5", "low < high"),
        ("[params.lambda_repr]\nlow = 0.0\nhigh = 1.0\nlog = true", "log-scale"),
    ],
)
def test_bad_study_file_named(home, tmp_path, patch, needle, capsys):
    text = STUDY.split("[params.lambda_repr]")[0] + patch + "\n"
    f = tmp_path / "s.toml"
    f.write_text(text)
    if needle is None:
        study_file.load_study(f)
        return
    assert study.run_study(f) == 2
    err = capsys.readouterr().err
    assert str(f) in err and needle in err
    assert not (home / "runs" / "optuna").exists()


def test_unknown_study_file(home, capsys):
    assert study.run_study("study_nope.toml") == 2
    assert "no such study file" in capsys.readouterr().err


def test_study_runs_resumes_and_records_runs(home, tmp_path, capsys):
    import optuna

    f = tmp_path / "tiny.toml"
    # both trials random start-up trials: a sampler seeded once per call suggested trial 0's value again
    assert "n_startup_trials = 1\n[pruner]" in STUDY
    f.write_text(STUDY.replace("n_startup_trials = 1\n[pruner]", "n_startup_trials = 2\n[pruner]"))
    # first one trial, then the same command continues to n_trials = 2, then there is nothing left to do
    assert study.run_study(f, n_trials=1, num_cpus=2) == 0
    assert study.run_study(f, num_cpus=2) == 0
    out = capsys.readouterr().out
    assert "1 trial(s) done, 1 to run" in out
    assert study.run_study(f, num_cpus=2) == 0
    out = capsys.readouterr().out
    assert "2 trial(s) done, 0 to run" in out and "(0 new this time)" in out

    storage = f"sqlite:///{home}/runs/optuna/optuna.db"
    ost = optuna.load_study(study_name="tiny_lr", storage=storage)
    assert len(ost.trials) == 2 and all(t.state.name == "COMPLETE" for t in ost.trials)
    assert ost.trials[0].params != ost.trials[1].params  # the continued call suggested a new value
    assert ost.user_attrs["optuna_version"] == optuna.__version__
    assert ost.user_attrs["study_file"] == "tiny.toml"  # relative to MASK_HOME: no folder of this machine
    # both trials report the running mean of the seed-mean curve at each evaluation step
    assert all(sorted(t.intermediate_values) == [0, 200, 400] for t in ost.trials)

    c = store.client()
    exp = c.get_experiment_by_name("study_tiny_lr").experiment_id
    runs = tracking.search_runs(exp)
    parents = [r for r in runs if r.data.tags.get(schema.TAG_ROLE) == "study_parent"]
    children = [r for r in runs if r.data.tags.get(schema.TAG_ROLE) == "trial"]
    assert len(parents) == 1 and len(children) == 4 and len(runs) == 5
    pid = parents[0].info.run_id
    assert parents[0].data.tags[schema.TAG_VERSIONS_PREFIX + "optuna"] == optuna.__version__
    assert parents[0].info.status == "FINISHED"
    assert {(r.data.tags[schema.TAG_TRIAL], r.data.tags[schema.TAG_SEED]) for r in children} == {
        ("0", "1"),
        ("0", "2"),
        ("1", "1"),
        ("1", "2"),
    }
    for r in children:
        assert r.data.tags["mlflow.parentRunId"] == pid
        assert r.data.tags[schema.TAG_STUDY] == "tiny_lr" and r.info.status == "FINISHED"
    # child runs are filterable in the UI / API
    flt = f"tags.`{schema.TAG_STUDY}` = 'tiny_lr' and tags.`{schema.TAG_ROLE}` = 'trial'"
    assert len(tracking.search_runs(exp, flt)) == 4
    hist = tracking.metric_history(pid, "study/objective")
    assert [m.step for m in hist] == [0, 1]
    assert abs(max(m.value for m in hist) - ost.best_value) < 1e-9
    assert parents[0].data.tags["mask.best.lambda_repr"]
    assert parents[0].data.tags["mask.study_file"] == "tiny.toml"

    reports = home / "reports"
    assert (reports / "study_tiny_lr_history.png").stat().st_size > 1000
    md = (reports / "study_tiny_lr.md").read_text()
    assert f"Optuna {optuna.__version__}" in md and "TPESampler(seed=3" in md and "Separation" in md
    assert ("Best value" in md) != ("not named a best value" in md)
    assert "budget: 400 env steps per run" in md and "2 seeds per trial" in md
    assert "Learning: the untrained level of `test/return_mean`" in md and "over 4 runs" in md
    assert "of 2 completed trials moved above it" in md


def test_the_report_says_which_trials_moved_above_the_untrained_level(monkeypatch):
    """The untrained level is the mean of every run's step-0 evaluation; a completed trial counts as having
    moved above it only when its objective and its late value both exceed it."""
    from types import SimpleNamespace as NS

    from mask.reports import queries
    from mask.reports import study as report

    curves = {  # run id -> {t_env: test group-win}
        "a1": {0: 0.2, 10: 1.0, 20: 2.0, 30: 2.0},
        "a2": {0: 0.0, 10: 0.5, 20: 1.0, 30: 1.5},
        "b1": {0: 0.2, 10: 0.0, 20: 0.0, 30: 0.0},
        "b2": {0: 0.2, 10: 0.1, 20: 0.0, 30: 0.1},
    }
    monkeypatch.setattr(queries, "seed_curves", lambda ids, metric: [curves[i] for i in ids])
    spec = NS(metric=schema.M_TEST_WIN_GROUP, env="hallway_group", direction="maximize")
    trials = [
        NS(number=0, state=NS(name="COMPLETE"), value=0.9, user_attrs={"run_ids": ["a1", "a2"]}),
        NS(number=1, state=NS(name="COMPLETE"), value=0.075, user_attrs={"run_ids": ["b1", "b2"]}),
        NS(number=2, state=NS(name="RUNNING"), value=None, user_attrs={}),
    ]
    learned = report.learning(spec, trials)
    per_trial, lines = learned.per_trial, learned.lines
    assert learned.moved == {0} and learned.level == pytest.approx(0.15)
    assert per_trial[0] == (pytest.approx(0.1), pytest.approx(1.75))
    assert per_trial[1][1] == pytest.approx(0.05)
    text = " ".join(lines)
    assert "is 0.15" in text and "over 4 runs" in text and "random play scores 0.029" in text
    assert "1 of 2 completed trials moved above it" in text


def test_no_best_value_is_named_for_trials_that_never_left_the_untrained_level():
    """A separated best trial that did not move above the untrained level is not named: inconclusive."""
    from mask.reports import study as report

    assert report.best_verdict(True, 3, {3, 1}) == (True, "")
    assert report.best_verdict(True, 3, None) == (True, "")  # no evaluation: the level is unknown
    named, why = report.best_verdict(True, 3, {1})
    assert not named and "inconclusive" in why and "separation" not in why
    named, why = report.best_verdict(False, 3, set())
    assert not named and "separation" in why and "inconclusive" in why
    assert report.best_verdict(False, 3, {3}) == (False, "see the separation above")


def test_objective_statistics():
    curves = [{0: 0.0, 10: 1.0, 20: 2.0}, {0: 1.0, 10: 1.0, 20: 4.0}]
    from mask.reports import aggregate

    assert aggregate.mean_curve(curves) == [(0, 0.5), (10, 1.0), (20, 3.0)]
    assert aggregate.objective_value(curves, "mean_over_training") == pytest.approx((1.0 + 2.0) / 2)
    assert aggregate.objective_value(curves, "final") == pytest.approx(3.0)
    assert Path(study.__file__).name == "study.py"


PRUNE = """
study = "tiny_prune"
env = "hallway_group"
algo = "mask"
seeds = [1, 2]
n_trials = 3
metric = "test/comm_rate"
direction = "maximize"
sampler_seed = 3
n_startup_trials = 1
[pruner]
n_startup_trials = 2
n_warmup_steps = 0
[fixed]
t_max = 2000
test_interval = 200
test_episodes = 2
log_interval = 200
checkpoint_interval = 500
batch_size = 4
buffer_size = 50
[params.k]
choices = [4, 0]
"""


def test_a_trial_below_the_median_is_stopped_early_and_recorded_pruned(home, tmp_path, capsys):
    """K = 4 transmits 80% of the time from the first evaluation, K = 0 never: with two K = 4 trials done, the
    K = 0 trial's objective is below the median at its first intermediate value, so its running seeds are
    stopped long before their 2000-step budget, and it is PRUNED in Optuna and in MLflow."""
    import optuna

    f = tmp_path / "prune.toml"
    f.write_text(PRUNE)
    storage = f"sqlite:///{home}/runs/optuna/optuna.db"
    (home / "runs" / "optuna").mkdir(parents=True)
    ost = optuna.create_study(study_name="tiny_prune", storage=storage, direction="maximize")
    for k in (4, 4, 0):
        ost.enqueue_trial({"k": k})
    assert study.run_study(f, num_cpus=2) == 0
    out = capsys.readouterr().out
    ost = optuna.load_study(study_name="tiny_prune", storage=storage)
    states = [t.state.name for t in ost.trials]
    # the driver's output says what the monitor saw (the sweep's progress lines of each trial)
    assert states == ["COMPLETE", "COMPLETE", "PRUNED"], (states, out[-4000:])
    pruned = ost.trials[2]
    assert pruned.params == {"k": 0} and pruned.user_attrs["steps_saved"] > 2000
    assert "trial 2 pruned at t_env=" in out and "env steps saved" in out
    exp = store.client().get_experiment_by_name("study_tiny_prune").experiment_id
    runs = tracking.search_runs(exp, f"tags.`{schema.TAG_TRIAL}` = '2'")
    assert len(runs) == 2
    for r in runs:
        assert r.info.status == "KILLED" and r.data.tags[schema.TAG_PRUNED].startswith("pruned at t_env=")
        assert int(r.data.tags[schema.TAG_STOPPED_AT]) < 2000 / 2
    md = (home / "reports" / "study_tiny_prune.md").read_text()
    assert "1 pruned (" in md and "env steps saved" in md and "| 2 | PRUNED | pruned at" in md


def test_a_killed_study_resumes_and_reruns_the_interrupted_trial(home, tmp_path):
    """The driver is killed while a trial's seeds train; after the heartbeat grace period the same command
    fails that trial as stale through Optuna's heartbeat, enqueues its parameters again and completes the study;
    the re-run trial's runs resume from their checkpoints into the same MLflow runs."""
    import os
    import signal
    import subprocess
    import sys
    import time

    import optuna

    f = tmp_path / "kill.toml"
    f.write_text(
        STUDY.replace('study = "tiny_lr"', 'study = "tiny_kill"')
        .replace("n_trials = 2", "n_trials = 1")
        .replace("t_max = 400", "t_max = 3000")
        .replace("checkpoint_interval = 200", "checkpoint_interval = 400")
    )
    env = {**os.environ, "MASK_HOME": str(home), "MASK_OPTUNA_HEARTBEAT": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "mask.cli", "study", str(f), "--num-cpus", "2"],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    ckpts = home / "runs" / "checkpoints" / "study_tiny_kill"
    deadline = time.time() + 240
    while time.time() < deadline and len(list(ckpts.glob("*/checkpoint.pt"))) < 2:
        time.sleep(1)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert len(list(ckpts.glob("*/checkpoint.pt"))) == 2, "the trial's seeds should have checkpointed"
    storage = f"sqlite:///{home}/runs/optuna/optuna.db"
    first = optuna.load_study(study_name="tiny_kill", storage=storage).trials
    assert [t.state.name for t in first] == ["RUNNING"]
    time.sleep(4)  # the grace period is 3 heartbeats of 1 s
    os.environ["MASK_OPTUNA_HEARTBEAT"] = "1"
    try:
        import importlib

        importlib.reload(study)
        assert study.run_study(f, num_cpus=2) == 0
    finally:
        del os.environ["MASK_OPTUNA_HEARTBEAT"]
        importlib.reload(study)
    trials = optuna.load_study(study_name="tiny_kill", storage=storage).trials
    assert [t.state.name for t in trials] == ["FAIL", "COMPLETE"]
    assert trials[1].params == trials[0].params
    md = (home / "reports" / "study_tiny_kill.md").read_text()
    assert "1 complete, 0 pruned (0 env steps saved by stopping their seeds), 0 failed, 1 interrupted" in md
    assert "| 0 | FAIL (interrupted; run again as trial 1) |" in md and "| 1 | COMPLETE |" in md
    exp = store.client().get_experiment_by_name("study_tiny_kill").experiment_id
    children = [r for r in tracking.search_runs(exp) if r.data.tags.get(schema.TAG_ROLE) == "trial"]
    assert len(children) == 2 and all(r.info.status == "FINISHED" for r in children)  # resumed, not new runs
    for r in children:
        steps = [m.step for m in tracking.metric_history(r.info.run_id, schema.M_TEST_RETURN)]
        assert steps == sorted(set(steps)) and steps[-1] == 3000


def test_a_trial_interrupted_twice_is_rerun_and_not_counted_as_done(home, tmp_path):
    """A driver killed twice in the same trial (0 killed, its retry 1 killed): Optuna's heartbeat fails each and
    enqueues the parameters again, so 0 and 1 are both retries, the study has no trial done and one to rerun.
    Reading only the chain's first trial (``retried_trial_number``) counted trial 1 as a trial that failed on its
    own: `mask study --n-trials` then stopped one trial short, and the second recovery was reported as none."""
    import os
    import signal
    import subprocess
    import sys
    import textwrap
    import time

    import optuna

    storage = f"sqlite:///{tmp_path}/optuna.db"
    driver = textwrap.dedent(
        f"""
        import time
        from mask import study, study_file
        study.HEARTBEAT_S = 1
        spec = study_file.load_study("study_alpha.toml", "long")
        ost = study._make_study(spec, {storage!r})
        ost.optimize(lambda t: [t.suggest_float("risk_param", 0.05, 1.0), time.sleep(120)][0], n_trials=1)
        """
    )
    spec = study_file.load_study("study_alpha.toml", "long")

    def kill_a_driver_mid_trial(n_trials: int) -> None:
        proc = subprocess.Popen([sys.executable, "-c", driver], env=os.environ.copy(), start_new_session=True)
        deadline = time.time() + 120
        while time.time() < deadline:
            try:
                trials = optuna.load_study(study_name=spec.name, storage=storage).trials
            except KeyError:  # the study is not created yet
                trials = []
            if len(trials) >= n_trials and trials[n_trials - 1].state.name == "RUNNING":
                break
            time.sleep(0.2)
        time.sleep(1.5)  # a heartbeat is recorded
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        time.sleep(3.5)  # the grace period is 3 heartbeats of 1 s

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study.HEARTBEAT_S, heartbeat = 1, study.HEARTBEAT_S
    try:
        kill_a_driver_mid_trial(1)
        ost = study._make_study(spec, storage)
        assert study._recover_stale(ost) == 1
        assert study._retried(ost) == {0} and study._counted(ost) == 0
        kill_a_driver_mid_trial(2)  # the second driver runs the enqueued trial 1, and is killed too
        ost = study._make_study(spec, storage)
        assert study._recover_stale(ost) == 1
    finally:
        study.HEARTBEAT_S = heartbeat
    trials = ost.trials
    assert [t.state.name for t in trials] == ["FAIL", "FAIL", "WAITING"]
    assert trials[0].params == trials[1].params == trials[2].params
    assert study.reruns(ost) == {0: 1, 1: 2} and study._retried(ost) == {0, 1} and study._counted(ost) == 0


def test_a_study_run_in_parts_suggests_what_one_run_would_and_never_repeats_a_start_up_trial():
    """The per-trial seed (study.trial_seed) with Optuna's own ask/tell: three trials asked of one study object,
    and the same three asked of a new study object loaded from the same storage for each trial (as each `mask
    study` call loads it), suggest the same values, all different; a sampler seeded once per study object repeats
    trial 0's value in every continuation."""
    import optuna

    spec = study_file.load_study("study_alpha.toml", "long")
    assert spec.n_startup_trials >= 3

    def once_seeded(_n: int):
        return optuna.samplers.TPESampler(
            seed=spec.sampler_seed, n_startup_trials=spec.n_startup_trials, multivariate=True
        )

    def per_trial(n: int):
        return study.trial_sampler(spec, n)

    def run(parts: bool, sampler_for) -> list[float]:
        storage = optuna.storages.InMemoryStorage()
        st = optuna.create_study(
            study_name="s", storage=storage, direction="maximize", sampler=sampler_for(0)
        )
        for n in range(3):
            if parts and n:  # a continuation: the study loaded again, with the sampler its call makes
                st = optuna.load_study(study_name="s", storage=storage, sampler=sampler_for(n))
            elif sampler_for is per_trial:  # one go: mask.study.optimize seeds the sampler before each trial
                st.sampler = sampler_for(n)
            tr = st.ask()
            x = study.suggest(tr, spec.params)["risk_param"]
            st.tell(tr, -((x - 0.3) ** 2))
        return [t.params["risk_param"] for t in st.trials]

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    one_go, in_parts = run(False, per_trial), run(True, per_trial)
    assert one_go == in_parts and len(set(one_go)) == 3
    assert study.trial_seed(spec.sampler_seed, 0) == spec.sampler_seed
    assert in_parts[0] == run(False, once_seeded)[0]  # trial 0 as before the per-trial seed
    old_parts = run(True, once_seeded)
    assert len(set(old_parts)) == 1  # the bug: every continuation suggested trial 0's value


def test_separation_rule():
    from types import SimpleNamespace as NS

    from mask.reports.study import separation

    def t(n, value, seeds, state="COMPLETE"):
        return NS(number=n, value=value, state=NS(name=state), user_attrs={"seed_objectives": seeds})

    apart = [t(0, 1.9, [1.85, 1.95]), t(1, 0.2, [0.1, 0.3]), t(2, 0.5, [0.4, 0.6])]
    assert separation(apart, "maximize")[0]
    within = [t(0, 1.0, [0.2, 1.8]), t(1, 0.9, [0.5, 1.3]), t(2, 0.8, [0.6, 1.0])]
    ok, text = separation(within, "maximize")
    assert not ok and "within the seed spread" in text
    assert separation([t(0, 1.0, [1.0, 1.0])], "maximize")[0] is False
