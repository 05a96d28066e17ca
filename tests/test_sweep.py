"""mask.sweep: experiment files, expansion, and real sweeps (Ray + MLflow + the real trainer)."""

from __future__ import annotations

import io
import os
import signal
import time
from pathlib import Path

import pytest

from mask import config, experiments, schema, store, sweep, tracking
from mask.reports import catalog

# A budget the real trainer finishes in seconds: tiny replay and batch so that updates start at once.
TINY = {
    "t_max": 400,
    "test_interval": 200,
    "test_episodes": 2,
    "log_interval": 200,
    "checkpoint_interval": 200,
    "batch_size": 4,
    "buffer_size": 50,
}


def _toml_table(d: dict) -> str:
    return "\n".join(f"{k} = {v!r}".replace("'", '"') for k, v in d.items())


def write_experiment(
    path: Path, name: str, series: list[dict], seeds=(1, 2), budget: dict | None = None
) -> Path:
    body = [
        f'experiment = "{name}"',
        'env = "hallway_group"',
        f"seeds = {list(seeds)}",
        "[profiles.tiny]",
        _toml_table(budget or TINY),
    ]
    for s in series:
        body += ["[[series]]", _toml_table(s)]
    path.write_text("\n".join(body) + "\n")
    return path


@pytest.fixture()
def home(tmp_path, monkeypatch):
    monkeypatch.setenv("MASK_HOME", str(tmp_path))
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.setenv("MASK_PROGRESS_INTERVAL", "3")
    return tmp_path


# ---- files and expansion (no Ray) -------------------------------------------------------------------------


def test_paper_experiments_expand():
    files = [e.path for e in experiments.manifest() if e.kind == "training"]
    by_exp = {}
    for profile in ("quick", "short", "paper"):
        specs = experiments.expand_files(files, profile)
        assert len({s.uid for s in specs}) == len(specs)
        by_exp[profile] = {}
        for s in specs:
            by_exp[profile].setdefault(s.experiment, set()).add(s.series)
            assert s.tags == {
                schema.TAG_EXPERIMENT: s.experiment,
                schema.TAG_SERIES: s.series,
                schema.TAG_PROFILE: profile,
            }
            assert s.overrides["profile"] == profile
        assert len(specs) == (5 + 4 + 13 + 2) * 3 + 2  # Figure 2's MASK (K=4) runs seeds 4 and 5 too
    # the series labels are the ones the reports expect
    for spec in catalog.paper().experiments:
        assert by_exp["paper"][spec.name] == {s.label for s in spec.series}
        assert by_exp["quick"][spec.name] == {s.label for s in spec.series}
    paper = {(s.experiment, s.t_max) for s in experiments.expand_files(files, "paper")}
    assert paper == {
        ("fig2", 2_050_000),
        ("fig3", 2_010_000),
        ("fig4", 2_050_000),
        ("ablation_mask_losses", 2_050_000),
    }
    short = {
        (s.experiment, s.t_max, s.overrides["test_interval"], config.resolve(s.overrides).test_episodes)
        for s in experiments.expand_files(files, "short")
    }
    assert short == {
        ("fig2", 300_000, 10_000, 100),
        ("fig4", 300_000, 10_000, 100),
        ("fig3", 1_000_000, 10_000, 10),
        ("ablation_mask_losses", 300_000, 10_000, 100),
    }
    quick = experiments.expand_files(files, "quick")
    assert sum(s.t_max for s in quick) < sum(s.t_max for s in experiments.expand_files(files, "paper")) / 100


def test_k_list_expands_and_profile_seeds(tmp_path):
    f = write_experiment(
        tmp_path / "e.toml",
        "e",
        [
            {"label": "MASK (K={k}) lr", "algo": "mask", "k": [0, 2]},
            {"label": "R", "algo": "random_k", "k": [1, 3]},
        ],
        budget={**TINY, "seeds": [7]},
    )
    specs = experiments.expand(experiments.load_experiment(f), "tiny")
    assert [(s.series, s.seed) for s in specs] == [
        ("MASK (K=0) lr", 7),
        ("MASK (K=2) lr", 7),
        ("R (K=1)", 7),
        ("R (K=3)", 7),
    ]
    assert [s.overrides["k"] for s in specs] == [0, 2, 1, 3]
    assert {s.overrides["profile"] for s in specs} == {"tiny"} and specs[0].tags[schema.TAG_PROFILE] == "tiny"


@pytest.mark.parametrize(
    "series,needle",
    [
        ({"label": "X", "algo": "mask", "kk": 2}, "series[0] 'X'"),
        ({"label": "X", "algo": "nope"}, "unknown algorithm 'nope'"),
        ({"label": "X", "algo": "mask", "k": 9}, "config key 'k'"),
        ({"label": "X", "algo": "mask", "lr": [1, 2]}, "only 'k'"),
        ({"algo": "mask"}, "label"),
    ],
)
def test_bad_series_named(tmp_path, series, needle):
    f = write_experiment(tmp_path / "bad.toml", "bad", [series])
    with pytest.raises(experiments.ExperimentError) as ei:
        experiments.expand(experiments.load_experiment(f), "tiny")
    assert str(f) in str(ei.value) and needle in str(ei.value)


def test_bad_input_exit_code_and_nothing_recorded(home, tmp_path, capsys):
    assert sweep.sweep(["no_such_experiment.toml"], "quick") == 2
    assert "no such experiment file" in capsys.readouterr().err
    f = write_experiment(tmp_path / "bad.toml", "bad", [{"label": "X", "algo": "mask", "kk": 2}])
    assert sweep.sweep([f], "tiny") == 2
    err = capsys.readouterr().err
    assert "unknown config key 'kk'" in err and "did you mean 'k'" in err and "bad.toml" in err
    assert sweep.reproduce("nope") == 2
    assert "no profile 'nope'" in capsys.readouterr().err
    (tmp_path / "top.toml").write_text('experiment = "x"\nenv = "macf"\nseeds = [1]\nsries = []\n')
    assert sweep.sweep([tmp_path / "top.toml"], "tiny") == 2
    assert "unknown top-level key" in capsys.readouterr().err
    assert not (home / "runs").exists()  # nothing created


def test_progress_line():
    from mask import progress

    st = progress.summarize(
        "quick",
        10,
        3,
        1,
        {
            "a": {"t_env": 500, "t_max": 1000, "steps_per_s": 100.0},
            "b": {"t_env": 900, "t_max": 1000, "steps_per_s": 100.0},
        },
        pending_steps=1000,
        labels={"a": "fig2 | QMIX | seed 1"},
        elapsed_s=65,
    )
    assert st.done == 3 and st.running == 2 and st.left == 5
    assert "3/10 done, 2 running, 5 left, 1 failed" in st.line
    assert "slowest: fig2 | QMIX | seed 1 500/1.0k (50%)" in st.line
    assert "ETA 8s" in st.line and "elapsed 1m05s" in st.line  # (500 + 100 + 1000) / 200
    # a run without a rate yet counts at the others' mean rate; nothing known -> "ETA ?"
    st = progress.summarize(
        "q",
        3,
        0,
        0,
        {
            "a": {"t_env": 0, "t_max": 1000, "steps_per_s": None},
            "b": {"t_env": 500, "t_max": 1000, "steps_per_s": 50.0},
        },
        pending_steps=0,
        labels={},
        elapsed_s=1,
    )
    assert "slowest: a 0/1.0k (0%) ? steps/s" in st.line and "ETA 15s" in st.line
    st = progress.summarize("q", 1, 0, 0, {"a": {"t_env": 0, "t_max": 1000}}, 0, {}, 1)
    assert "ETA ?" in st.line


# ---- real sweeps -----------------------------------------------------------------------------------------


def test_sweep_2x2_then_nothing(home, tmp_path, capsys):
    f = write_experiment(
        tmp_path / "two.toml",
        "two",
        [{"label": "QMIX", "algo": "qmix"}, {"label": "MASK (K=2)", "algo": "mask", "k": 2}],
    )
    t0 = time.time()
    assert sweep.sweep([f], "tiny", num_cpus=2) == 0
    first = time.time() - t0
    out = capsys.readouterr().out
    assert "4 runs: 0 already finished, 4 to run" in out
    assert "summary: 4 runs" in out and "estimate: 4 runs" in out
    exp = store.client().get_experiment_by_name("two")
    runs = tracking.search_runs(exp.experiment_id)
    assert len(runs) == 4
    assert {(r.data.tags[schema.TAG_SERIES], r.data.tags[schema.TAG_SEED]) for r in runs} == {
        ("QMIX", "1"),
        ("QMIX", "2"),
        ("MASK (K=2)", "1"),
        ("MASK (K=2)", "2"),
    }
    for r in runs:
        assert r.info.status == "FINISHED"
        assert r.data.tags[schema.TAG_EXPERIMENT] == "two" and r.data.tags[schema.TAG_PROFILE] == "tiny"
        steps = [m.step for m in tracking.metric_history(r.info.run_id, schema.M_TEST_RETURN)]
        assert steps == [0, 200, 400]

    import ray

    t0 = time.time()
    assert sweep.sweep([f], "tiny", num_cpus=2) == 0
    out = capsys.readouterr().out
    assert "4 already finished, 0 to run" in out and "4 skipped" in out
    assert not ray.is_initialized()  # nothing was started
    assert len(tracking.search_runs(exp.experiment_id)) == 4  # no duplicates
    print(f"first sweep {first:.1f}s, second {time.time() - t0:.1f}s")


def test_sweep_survives_killed_worker_and_divergence(home, tmp_path):
    """Run A's worker is SIGKILLed mid-run (after a checkpoint): it is retried, resumes from the checkpoint
    and its curves stay continuous. Run B diverges (injected NaN): FAILED in MLflow with the reason, the
    sweep completes, reports it, and exits 1."""
    from mask import checkpoint

    budget = dict(TINY, t_max=4000, checkpoint_interval=400)
    f = write_experiment(
        tmp_path / "faults.toml",
        "faults",
        [{"label": "A", "algo": "qmix"}, {"label": "B", "algo": "qmix", "debug_nan_at_step": 300}],
        seeds=[1],
        budget=budget,
    )
    specs = experiments.expand(experiments.load_experiment(f), "tiny")
    a, b = specs
    ckpt = checkpoint.checkpoint_dir("faults", a.run_key) / checkpoint.CHECKPOINT_NAME
    killed: list[dict] = []

    def monitor(running):
        info = running.get(a.uid)
        # mid-run (well before t_max) and after its first checkpoint
        if not killed and info and 800 <= info.get("t_env", 0) <= 2800 and ckpt.exists():
            os.kill(info["pid"], signal.SIGKILL)
            killed.append(dict(info))

    out = io.StringIO()
    res = sweep.run_specs(
        specs, title="faults", num_cpus=2, max_retries=2, monitor=monitor, out=out, interval_s=3
    )
    sweep.print_summary(res, "faults", out=out)
    text = out.getvalue()
    print(text)
    assert killed, "the worker was never seen mid-run with a checkpoint"
    oa, ob = res.outcomes
    assert oa.status == "FINISHED" and oa.attempts == 2, oa
    assert ob.status == "FAILED" and "diverged" in ob.reason
    assert res.exit_code == 1
    assert "worker died: faults | A | seed 1" in text and "FAILED   faults | B | seed 1" in text

    c = store.client()
    exp = c.get_experiment_by_name("faults").experiment_id
    runs = tracking.search_runs(exp)
    assert len(runs) == 2  # the retry resumed into the same MLflow run
    run_a = tracking.find_run(exp, a.run_key)
    assert run_a.info.status == "FINISHED" and run_a.info.run_id == oa.run_id
    steps = [m.step for m in tracking.metric_history(oa.run_id, schema.M_TEST_RETURN)]
    assert steps == list(range(0, budget["t_max"] + 1, budget["test_interval"]))  # no gap, no duplicate
    for key in tracking.get_run(oa.run_id).data.metrics:
        st = [m.step for m in tracking.metric_history(oa.run_id, key)]
        assert st == sorted(set(st)), key  # strictly increasing
    run_b = tracking.find_run(exp, b.run_key)
    assert run_b.info.status == "FAILED"
    assert "diverged" in run_b.data.tags[schema.TAG_FAILURE]


def test_a_worker_stopped_by_sigterm_checkpoints_and_marks_its_run_killed(home, tmp_path):
    """A Ray worker that gets SIGTERM (Ray stopping it, a node draining) ended with its MLflow run left
    RUNNING; now it checkpoints, ends the run KILLED with the reason and dies as a killed worker does."""
    from mask import checkpoint

    budget = dict(TINY, t_max=40000, checkpoint_interval=20000, test_interval=20000)
    f = write_experiment(
        tmp_path / "term.toml", "term", [{"label": "A", "algo": "qmix"}], seeds=[1], budget=budget
    )
    (a,) = experiments.expand(experiments.load_experiment(f), "tiny")
    sent: list[dict] = []

    def monitor(running):
        info = running.get(a.uid)
        if not sent and info and 600 <= info.get("t_env", 0) <= 30000:
            os.kill(info["pid"], signal.SIGTERM)
            sent.append(dict(info))

    out = io.StringIO()
    res = sweep.run_specs(
        [a], title="term", num_cpus=1, max_retries=0, monitor=monitor, out=out, interval_s=3
    )
    assert sent, "the worker was never seen mid-run"
    (oa,) = res.outcomes
    assert oa.status == "DIED", (oa, out.getvalue())
    exp = store.client().get_experiment_by_name("term").experiment_id
    run = tracking.find_run(exp, a.run_key)
    assert run.info.status == "KILLED"
    reason = run.data.tags[schema.TAG_FAILURE]
    assert reason.startswith("terminated by SIGTERM at t_env=") and "checkpoint written" in reason
    at = int(run.data.tags[schema.TAG_STOPPED_AT])
    state = checkpoint.resume_state(checkpoint.checkpoint_dir("term", a.run_key) / checkpoint.CHECKPOINT_NAME)
    assert state["counters"]["t_env"] == at > 0


def test_sigterm_on_the_sweep_driver_stops_its_runs_cleanly(home, tmp_path):
    """The driver of a sweep (`mask reproduce`) stopped by SIGTERM left its runs RUNNING; now it asks each run
    in flight to stop (checkpoint, KILLED with the reason), waits for them, and exits 143. A queued run (one
    core, two runs) is cancelled: it used to start on the core the stopped run freed, open its MLflow run and
    be left RUNNING when Ray shut down under it."""
    import subprocess
    import sys

    from mask import checkpoint

    budget = dict(TINY, t_max=40000, checkpoint_interval=20000, test_interval=20000)
    f = write_experiment(
        tmp_path / "drv.toml", "drv", [{"label": "A", "algo": "qmix"}], seeds=[1, 2], budget=budget
    )
    specs = experiments.expand(experiments.load_experiment(f), "tiny")
    code = "import sys; from mask import sweep; sys.exit(sweep.sweep([sys.argv[1]], 'tiny', num_cpus=1))"
    proc = subprocess.Popen(
        [sys.executable, "-c", code, str(f)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ},
    )
    run, deadline = None, time.time() + 240
    while run is None and time.time() < deadline:
        time.sleep(1.0)
        assert proc.poll() is None, proc.communicate()[0]
        exp = store.client().get_experiment_by_name("drv") if (home / "runs" / "mlflow.db").exists() else None
        for s in specs if exp else ():
            got = tracking.find_run(exp.experiment_id, s.run_key)
            if got is not None and schema.M_EPSILON in got.data.metrics:
                run, a = got, s  # the run on the one core; the other is queued behind it
    assert run is not None, "no run started training"
    (queued,) = [s for s in specs if s is not a]
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=180)
    assert proc.returncode == 143, out
    assert "interrupted (SIGTERM)" in out and "Traceback" not in out, out
    run = tracking.find_run(run.info.experiment_id, a.run_key)
    assert run.info.status == "KILLED", out
    assert "sweep interrupted (SIGTERM)" in run.data.tags[schema.TAG_FAILURE]
    state = checkpoint.resume_state(checkpoint.checkpoint_dir("drv", a.run_key) / checkpoint.CHECKPOINT_NAME)
    assert state["counters"]["t_env"] == int(run.data.tags[schema.TAG_STOPPED_AT]) > 0
    late = tracking.find_run(run.info.experiment_id, queued.run_key)
    assert late is None, (late.info.status, out)  # cancelled before it started: no MLflow run, none RUNNING


def test_a_run_declared_by_two_experiments_is_trained_once_and_copied(home, tmp_path, capsys):
    series = [{"label": "MASK (K=2)", "algo": "mask", "k": 2}]
    a = write_experiment(tmp_path / "a.toml", "exp_a", series, budget={**TINY, "seeds": [1]})
    b = write_experiment(tmp_path / "b.toml", "exp_b", series, budget={**TINY, "seeds": [1]})
    assert sweep.sweep([a, b], "tiny", num_cpus=2) == 0
    out = capsys.readouterr().out
    assert "1 to run (1 more copied from those when they finish)" in out and "copied  exp_b" in out
    c = store.client()
    (run_a,) = tracking.search_runs(c.get_experiment_by_name("exp_a").experiment_id)
    (run_b,) = tracking.search_runs(c.get_experiment_by_name("exp_b").experiment_id)
    assert run_b.info.status == "FINISHED" and run_b.data.tags[schema.TAG_COPIED_FROM] == run_a.info.run_id
    assert run_b.data.tags[schema.TAG_EXPERIMENT] == "exp_b" and run_b.data.params == run_a.data.params
    for key in (schema.M_TEST_RETURN, schema.M_LOSS):
        hist = [
            [(m.step, m.value, m.timestamp) for m in tracking.metric_history(r.info.run_id, key)]
            for r in (run_a, run_b)
        ]
        assert hist[0] == hist[1] and hist[0]
    assert {f.path for f in c.list_artifacts(run_b.info.run_id)} == {
        f.path for f in c.list_artifacts(run_a.info.run_id)
    }
    # a later sweep of b alone finds its run finished; a new experiment declaring it gets a copy at once
    assert sweep.sweep([b], "tiny", num_cpus=2) == 0
    assert "1 already finished, 0 to run" in capsys.readouterr().out
    d = write_experiment(tmp_path / "d.toml", "exp_d", series, budget={**TINY, "seeds": [1]})
    assert sweep.sweep([d], "tiny", num_cpus=2) == 0
    assert "1 copied from an identical run, 0 to run" in capsys.readouterr().out


def test_a_stop_request_stops_a_running_run_resumably(home):
    """request_stop (what the sweep's controller uses for a pruned trial): the run checkpoints, ends KILLED
    with the reason and returns STOPPED; a later train() resumes it to the end; stale requests are ignored."""
    from mask import config
    from mask import tracked_run as train

    # t_max: the stop lands at the first progress report, about 2 s in, while 8k steps of this config train in
    # about 8-10 s here (the test took 48.8 s of CPU at 20k steps, 36.3 s at 8k), so before the end even on a
    # machine a few times faster; the resume then trains the rest
    cfg = config.resolve({"algo": "qmix", "env": "hallway_group", "seed": 1, **TINY, "t_max": 8_000})
    key = config.run_key(cfg)
    stale = train.request_stop("stopme", key, "old request")
    os.utime(stale, (time.time() - 3600, time.time() - 3600))  # older than the run: ignored
    requested: list[int] = []

    def ask_once_running(p) -> None:
        # The request is made from inside the running trainer (its first progress report, ~2 s in), so it is
        # newer than the run's start however slow the store's setup is; a wall-clock timer raced that setup.
        if not requested:
            requested.append(p.t_env)
            train.request_stop("stopme", key, "pruned by the test")

    res = train.train(cfg, experiment="stopme", progress=ask_once_running)
    assert requested, "the run never reported progress"
    assert res.status == "STOPPED" and "pruned by the test" in res.reason
    run = tracking.get_run(res.run_id)
    stopped_at = int(run.data.tags[schema.TAG_STOPPED_AT])
    assert run.info.status == "KILLED" and 0 < stopped_at < 8_000
    again = train.train(cfg, experiment="stopme")
    assert again.status == "FINISHED" and again.run_id == res.run_id
