"""``mask reproduce --plan``: the sweep's decisions and their cost, read from the store without writing to it."""

from __future__ import annotations

import pytest

from mask import cli, experiments, leases, schema, store, tracking
from tests.test_sweep import TINY, write_experiment


def _exp_file(tmp_path):
    return write_experiment(
        tmp_path / "plan.toml", "planx", [{"label": "A", "algo": "qmix"}], seeds=[1, 2, 3, 4, 5], budget=TINY
    )


def _store_snapshot():
    c = store.client()
    exps = sorted(e.name for e in c.search_experiments())
    runs = sorted(
        (r.info.run_id, r.info.status, tuple(sorted(r.data.metrics.items())))
        for r in c.search_runs([e.experiment_id for e in c.search_experiments()])
    )
    return exps, runs


def test_plan_says_what_each_run_would_do_and_writes_nothing(home, tmp_path, capsys):
    f = _exp_file(tmp_path)
    specs = {s.seed: s for s in experiments.expand(experiments.load_experiment(f), "tiny")}
    store.ensure_store()
    own = tracking.get_or_create_experiment("planx")
    other = tracking.get_or_create_experiment("elsewhere")
    done = tracking.create_run(own, "s1", {schema.TAG_RUN_KEY: specs[1].run_key})
    tracking.set_terminated(done)
    twin = tracking.create_run(other, "s2", {schema.TAG_RUN_KEY: specs[2].run_key})  # same key, other exp.
    tracking.set_terminated(twin)
    part = tracking.create_run(own, "s3", {schema.TAG_RUN_KEY: specs[3].run_key})  # unfinished, at step 200
    tracking.log_metrics(part, {schema.M_EPSILON: 0.5}, step=200)
    tracking.set_terminated(part, "KILLED")
    before = _store_snapshot()
    with leases.lease(specs[4].run_key, note="another sweep") as got:  # seed 4 is being trained elsewhere
        assert got
        assert cli.main(["reproduce", "--plan", "--profile", "tiny", "--num-cpus", "2", str(f)]) == 0
    out = capsys.readouterr().out
    assert (
        "[plan tiny] planx | A: 1 finished, 1 held, 1 copy, 2 train (600 env steps left; seeds 3, 5)" in out
    )
    assert "5 runs: 1 finished, 1 held, 1 copy, 0 copy after, 2 train" in out
    assert "estimate: 2 runs, 0.00M env steps left" in out and "on 2 CPU(s)" in out
    assert _store_snapshot() == before  # nothing copied, created or trained


def test_plan_without_a_store_creates_none(home, tmp_path, capsys):
    f = _exp_file(tmp_path)
    assert cli.main(["reproduce", "--plan", "--profile", "tiny", str(f)]) == 0
    out = capsys.readouterr().out
    assert "no store at" in out and "every run is to train" in out
    assert "planx | A: 5 train (2000 env steps left; seeds 1, 2, 3, 4, 5)" in out
    assert not (home / "runs" / "mlflow.db").exists()


def test_plan_covers_the_paper_manifest_and_its_evaluations(home, capsys):
    assert cli.main(["reproduce", "--plan", "--profile", "quick"]) == 0
    out = capsys.readouterr().out
    assert "[plan quick] fig4 | MASK (K=4): 3 copy after" in out  # fig2 trains them, fig4 copies them
    assert "0 finished, 0 held, 0 copy, " in out and "identical runs are copied, not trained" in out
    line = next(x for x in out.splitlines() if "robustness_erasure (evaluations)" in x)
    made, todo = line.split(": ", 1)[1].split(" (")[0].split(", ")
    assert made == "0 made" and todo.endswith(" to make") and f"({todo.split()[0]} wait for their" in line


@pytest.mark.parametrize("args", [["--profile", "shrot"], ["--profile", "tiny", "no_such_file.toml"]])
def test_plan_of_a_bad_request_is_an_error(home, capsys, args):
    assert cli.main(["reproduce", "--plan", *args]) == 2
    assert "error:" in capsys.readouterr().err


# ---- a part of the declared runs: --series / --seeds --------------------------------------------------------


def _two_series_file(tmp_path):
    return write_experiment(
        tmp_path / "part.toml",
        "partx",
        [{"label": "QMIX", "algo": "qmix"}, {"label": "MASK (K={k})", "algo": "mask", "k": [1, 2]}],
        seeds=[1, 2, 3],
        budget=TINY,
    )


def test_a_selection_is_the_files_own_runs_of_the_named_series_and_seeds(home, tmp_path, capsys):
    """--series/--seeds keep the file's run keys (a part of its runs, not new ones), in the plan and in the
    sweep: with the selected run finished, the sweep has nothing to do and starts no Ray, although the file's
    other runs are untrained."""
    from mask import sweep

    f = _two_series_file(tmp_path)
    every = {(s.series, s.seed): s for s in experiments.expand(experiments.load_experiment(f), "tiny")}
    sel = sweep.Selection(series=("MASK (K=2)", "QMIX"), seeds=(2, 3))
    specs, evaluations = sweep.read_files([f], "tiny", sel)
    assert evaluations == []
    assert {(s.series, s.seed): s.run_key for s in specs} == {
        k: every[k].run_key for k in [("QMIX", 2), ("QMIX", 3), ("MASK (K=2)", 2), ("MASK (K=2)", 3)]
    }
    # in the order the series are named (the file declares QMIX first), each series' seeds in the file's order
    assert [(s.series, s.seed) for s in specs] == [
        ("MASK (K=2)", 2),
        ("MASK (K=2)", 3),
        ("QMIX", 2),
        ("QMIX", 3),
    ]

    argv = ["reproduce", "--plan", "--profile", "tiny", "--series", "MASK (K=2)", "--seeds", "3", str(f)]
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "[plan tiny] selected runs only (--series/--seeds): the robustness evaluations are not made" in out
    assert "partx | MASK (K=2): 1 train (400 env steps left; seed 3)" in out
    assert "QMIX" not in out and "MASK (K=1)" not in out

    store.ensure_store()
    exp = tracking.get_or_create_experiment("partx")
    done = tracking.create_run(exp, "s3", {schema.TAG_RUN_KEY: every[("MASK (K=2)", 3)].run_key})
    tracking.set_terminated(done)
    assert cli.main(["reproduce", "--profile", "tiny", "--series", "MASK (K=2)", "--seeds", "3", str(f)]) == 0
    assert "1 runs: 1 already finished, 0 to run" in capsys.readouterr().out
    assert len(tracking.search_runs(exp)) == 1  # the other eight runs of the file were left alone


@pytest.mark.parametrize(
    "args, needle",
    [
        (
            ["--series", "MASK (K=3)"],
            "no series ['MASK (K=3)'] in the files; their series: ['QMIX', 'MASK (K=1)'",
        ),
        (
            ["--series", "QMIX", "--seeds", "4"],
            "seed(s) [4] not declared by the selected series; their seeds: [1, 2, 3]",
        ),
        (["--seeds", "two"], "--seeds 'two': a comma-separated list of integers"),
        (["--seeds", ","], "--seeds ',': no seed in it"),
    ],
)
@pytest.mark.parametrize("plan", [True, False])
def test_a_selection_of_nothing_declared_is_refused_and_nothing_is_written(
    home, tmp_path, capsys, args, needle, plan
):
    f = _two_series_file(tmp_path)
    argv = ["reproduce", "--profile", "tiny", *(["--plan"] if plan else []), *args, str(f)]
    assert cli.main(argv) == 2
    out, err = capsys.readouterr()
    assert err.startswith("error: ") and needle in err, err
    assert "selected runs only" not in out
    assert not (home / "runs").exists()
