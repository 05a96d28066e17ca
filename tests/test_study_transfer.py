"""mask.study_transfer: a study exported part way, imported into an empty MASK_HOME and continued there; bad
files and stores refused with one line, nothing written."""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path

import optuna
import pytest
from test_study import STUDY

from mask import cli, paths, schema, store, study, study_file, tracking

TINY = STUDY.replace('study = "tiny_lr"', 'study = "tiny_move"')


@pytest.fixture()
def homes(tmp_path, monkeypatch):
    """Three empty MASK_HOMEs (a, b, c); ``use(name)`` makes one current (its own Optuna storage and MLflow
    store)."""
    for k in ("MLFLOW_TRACKING_URI", "RAY_ADDRESS", "MASK_OPTUNA_STORAGE"):
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("MASK_PROGRESS_INTERVAL", "5")
    optuna.logging.set_verbosity(optuna.logging.WARNING)  # as `mask study*` runs: only the commands' lines
    (tmp_path / "tiny.toml").write_text(TINY)

    def use(name: str) -> Path:
        d = tmp_path / name
        d.mkdir(exist_ok=True)
        monkeypatch.setenv("MASK_HOME", str(d))
        return d

    use.file = tmp_path / "tiny.toml"
    return use


def _ostudy(name: str = "tiny_move"):
    """The Optuna study in the current MASK_HOME, or None."""
    import optuna

    storage = f"sqlite:///{paths.runs_dir() / 'optuna' / 'optuna.db'}"
    if name not in optuna.get_all_study_names(storage):
        return None
    return optuna.load_study(study_name=name, storage=storage)


def _runs(experiment: str = "study_tiny_move"):
    """The runs of the experiment in the current MASK_HOME (no store: none; none is created)."""
    if not store.sqlite_path(store.tracking_uri()).exists():
        return []
    exp = store.client().get_experiment_by_name(experiment)
    return tracking.search_runs(exp.experiment_id) if exp is not None else []


def _synthetic(f: Path) -> dict[int, list[str]]:
    """A study with a trial in every state, its runs real MLflow runs with curves: 0 COMPLETE, 1 PRUNED (KILLED
    runs), 2 FAIL (a seed FAILED), 3 RUNNING, 4 WAITING (enqueued). Returns trial -> run ids."""
    from optuna.distributions import FloatDistribution
    from optuna.trial import TrialState, create_trial

    spec = study_file.load_study(f)
    storage = study_file.storage_url(spec)
    ost = study._make_study(spec, storage)
    store.ensure_store()
    exp = tracking.get_or_create_experiment(spec.experiment)
    parent = study.parent_run(spec, exp, storage)
    tracking.log_metrics(parent, {"study/objective": 0.5}, step=0)
    dist = {"lambda_repr": FloatDistribution(0.01, 10.0, log=True)}
    ids: dict[int, list[str]] = {}

    def runs(n: int, statuses: tuple[str, str], curve: list[float]) -> list[str]:
        out = []
        for seed, status in zip((1, 2), statuses):
            rid = tracking.create_run(
                exp,
                f"trial {n} seed {seed}",
                {
                    schema.TAG_RUN_KEY: f"key{n}s{seed}",
                    schema.TAG_EXPERIMENT: spec.experiment,
                    schema.TAG_STUDY: spec.name,
                    schema.TAG_TRIAL: str(n),
                    schema.TAG_SEED: str(seed),
                    schema.TAG_ROLE: "trial",
                    schema.TAG_PROFILE: "custom",
                    "mlflow.parentRunId": parent,
                },
            )
            for step, v in zip((0, 200, 400), curve):
                tracking.log_metrics(rid, {spec.metric: v + seed / 10}, step=step)
            tracking.set_terminated(rid, status)
            out.append(rid)
        return out

    ids[0] = runs(0, ("FINISHED", "FINISHED"), [0.0, 0.4, 0.8])
    ost.add_trial(
        create_trial(
            params={"lambda_repr": 0.1},
            distributions=dist,
            value=0.55,
            intermediate_values={0: 0.15, 200: 0.35, 400: 0.55},
            user_attrs={"run_ids": ids[0], "seed_objectives": [0.5, 0.6]},
        )
    )
    ids[1] = runs(1, ("KILLED", "KILLED"), [-1.0])
    ost.add_trial(
        create_trial(
            state=TrialState.PRUNED,
            params={"lambda_repr": 5.0},
            distributions=dist,
            value=-0.85,  # Optuna gives a pruned trial its last intermediate value
            intermediate_values={0: -0.85},
            user_attrs={"run_ids": ids[1], "steps_saved": 700},
        )
    )
    ids[2] = runs(2, ("FINISHED", "FAILED"), [0.0, 0.1])
    ost.add_trial(
        create_trial(
            state=TrialState.FAIL,
            params={"lambda_repr": 1.0},
            distributions=dist,
            user_attrs={"run_ids": ids[2], "failure": "seed 2: diverged"},
        )
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # ask() on a storage with a heartbeat: Optuna warns, not needed here
        running = ost.ask()
    running.suggest_float("lambda_repr", 0.01, 10.0, log=True)
    ost.enqueue_trial({"lambda_repr": 0.5})
    return ids


def _main(*argv: str) -> int:
    return cli.main([str(a) for a in argv])


def test_a_study_moves_with_every_trial_state_and_imports_once(homes, capsys):
    f = homes.file
    a = homes("a")
    ids = _synthetic(f)
    src = {t.number: t for t in _ostudy().trials}
    src_runs = {r.data.tags[schema.TAG_RUN_KEY]: r for r in _runs() if schema.TAG_RUN_KEY in r.data.tags}
    assert _main("study-export", f) == 0
    folder = a / "reports" / "studies" / "tiny_move"
    out = capsys.readouterr().out
    assert "exported 5 trial(s)" in out and "6 run file(s)" in out and str(folder / "study.json") in out
    doc = json.loads((folder / "study.json").read_text())
    assert [t["state"] for t in doc["trials"]] == ["COMPLETE", "PRUNED", "FAIL", "RUNNING", "WAITING"]
    assert sorted(p.name for p in (folder / "runs").glob("*.json")) == sorted(
        f"study_tiny_move-key{n}s{s}.json" for n in (0, 1, 2) for s in (1, 2)
    )

    homes("b")
    assert _main("study-import", f, "--from", folder) == 0
    assert "6 trial(s) added (incl. 1 interrupted trial(s) enqueued again)" in capsys.readouterr().out
    ost = _ostudy()
    trials = ost.trials
    assert [t.state.name for t in trials] == ["COMPLETE", "PRUNED", "FAIL", "FAIL", "WAITING", "WAITING"]
    for n in (0, 1, 2):  # what the sampler and the pruner read, kept
        t, s = trials[n], src[n]
        assert (t.params, t.distributions, t.values, t.intermediate_values) == (
            s.params,
            s.distributions,
            s.values,
            s.intermediate_values,
        )
        assert t.datetime_start == s.datetime_start and t.datetime_complete == s.datetime_complete
        assert {k: v for k, v in t.user_attrs.items() if k != "run_ids"} == {
            k: v for k, v in s.user_attrs.items() if k != "run_ids"
        }
    # the interrupted trial: failed, its parameters enqueued again, counted as a retry (reruns; not counted)
    assert trials[3].params == src[3].params and trials[5].user_attrs[study.RETRY_OF] == 3
    assert study.reruns(ost) == {3: 5} and study._retried(ost) == {3} and study._counted(ost) == 3
    assert trials[4].system_attrs == src[4].system_attrs  # the enqueued trial keeps its fixed parameters
    # the runs: in the new store, the trials name them by their new ids, their parent is the new parent run
    runs = {r.data.tags[schema.TAG_RUN_KEY]: r for r in _runs() if schema.TAG_RUN_KEY in r.data.tags}
    parents = [r for r in _runs() if r.data.tags.get(schema.TAG_ROLE) == "study_parent"]
    assert len(parents) == 1 and len(runs) == 6
    assert [h.value for h in tracking.metric_history(parents[0].info.run_id, "study/objective")] == [0.5]
    for n in (0, 1, 2):
        new_ids = trials[n].user_attrs["run_ids"]
        assert new_ids == [runs[f"key{n}s{s}"].info.run_id for s in (1, 2)]
        assert not set(new_ids) & set(ids[n])
    for key, r in runs.items():
        old = src_runs[key]
        assert r.info.status == old.info.status and r.info.start_time == old.info.start_time
        assert r.data.tags["mlflow.parentRunId"] == parents[0].info.run_id
        assert r.data.metrics == old.data.metrics
    assert runs["key1s1"].info.status == "KILLED" and runs["key2s2"].info.status == "FAILED"

    # the same file again: nothing added, in Optuna or in MLflow
    assert _main("study-import", f, "--from", folder / "study.json") == 0
    assert (
        "0 trial(s) added, 6 already present; 0 run(s) imported, 6 already present" in capsys.readouterr().out
    )
    assert len(_ostudy().trials) == 6 and len(_runs()) == 7


def _one_error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


def test_bad_files_and_stores_are_refused_and_nothing_is_written(homes, tmp_path, capsys):
    import optuna

    f = homes.file
    a = homes("a")
    _synthetic(f)
    assert _main("study-export", f) == 0
    folder = a / "reports" / "studies" / "tiny_move"
    good = (folder / "study.json").read_text()
    capsys.readouterr()

    def nothing_in(home: Path) -> None:
        db = home / "runs" / "optuna" / "optuna.db"
        if db.exists():
            assert "tiny_move" not in optuna.get_all_study_names(f"sqlite:///{db}")
        assert _runs() == []

    b = homes("b")
    bad = tmp_path / "bad"
    shutil.copytree(folder, bad)
    (bad / "study.json").write_text(good[: len(good) // 2])  # truncated
    assert _main("study-import", f, "--from", bad) == 2
    assert "study.json: not valid JSON, truncated or damaged" in _one_error(capsys)
    nothing_in(b)

    run_file = next((folder / "runs").glob("*.json"))
    assert _main("study-import", f, "--from", run_file) == 2  # a run file, not a study file
    assert "not a mask.study.v1 study file" in _one_error(capsys)

    other = tmp_path / "other.toml"
    other.write_text(TINY.replace('study = "tiny_move"', 'study = "tiny_other"'))
    assert _main("study-import", other, "--from", folder) == 2
    assert "holds study 'tiny_move', not 'tiny_other'" in _one_error(capsys)

    moved = tmp_path / "moved.toml"
    moved.write_text(TINY.replace("high = 10.0", "high = 5.0"))
    assert _main("study-import", moved, "--from", folder) == 2
    assert "exported from another declaration: params differ(s)" in _one_error(capsys)

    (bad / "study.json").write_text(good)  # a run file of the export damaged: nothing imported at all
    damaged = bad / "runs" / "study_tiny_move-key1s2.json"
    damaged.write_text(damaged.read_text().replace('"KILLED"', '"RUNNING"'))
    assert _main("study-import", f, "--from", bad) == 2
    line = _one_error(capsys)
    assert "study_tiny_move-key1s2.json" in line and "'RUNNING'" in line
    nothing_in(b)

    shutil.copy(folder / "runs" / "study_tiny_move-key0s1.json", bad / "runs" / "study_tiny_move-key1s2.json")
    doc = json.loads((bad / "study.json").read_text())
    doc["trials"][1]["runs"][1]["run_key"] = "key0s1"  # trial 1 naming a run of trial 0
    (bad / "study.json").write_text(json.dumps(doc))
    assert _main("study-import", f, "--from", bad) == 2
    assert "not a run of trial 1 of study 'tiny_move'" in _one_error(capsys)
    nothing_in(b)

    # a store that has a study of that name with other trials: refused, its trials untouched
    spec = study_file.load_study(f)
    ost = study._make_study(spec, study_file.storage_url(spec))
    ost.enqueue_trial({"lambda_repr": 3.0})
    ost.add_trial(optuna.trial.create_trial(params={}, distributions={}, value=1.0))
    assert _main("study-import", f, "--from", folder) == 2
    assert "already has a study 'tiny_move' with other trials (trial 0 is WAITING" in _one_error(capsys)
    assert [t.state.name for t in _ostudy().trials] == ["WAITING", "COMPLETE"] and _runs() == []


def test_no_study_to_export(homes, capsys):
    homes("a")
    assert _main("study-export", homes.file) == 2
    assert "no study 'tiny_move' in the Optuna storage" in _one_error(capsys)


def test_a_study_stopped_part_way_continues_in_an_empty_store_as_if_run_in_one_go(homes, capsys):
    """The same two trials (enqueued) run in one go in home a; in home b one trial runs, the study is
    exported, imported into the empty home c and continued there: the finished trial does not run again (its
    runs are the imported ones, none is trained in c), and c's report equals a's. One seed per trial: the
    seed mean is test_study.py's; here each trained run costs a Ray worker's start-up on a shared machine."""
    import optuna

    f = homes.file
    f.write_text(TINY.replace("seeds = [1, 2]", "seeds = [1]"))
    params = [{"lambda_repr": 0.05}, {"lambda_repr": 2.0}]

    def enqueue(home: Path) -> None:
        (home / "runs" / "optuna").mkdir(parents=True)
        ost = optuna.create_study(
            study_name="tiny_move", storage=f"sqlite:///{home}/runs/optuna/optuna.db", direction="maximize"
        )
        for p in params:
            ost.enqueue_trial(p)

    a = homes("a")
    enqueue(a)
    assert study.run_study(f, num_cpus=2) == 0

    b = homes("b")
    enqueue(b)
    assert study.run_study(f, n_trials=1, num_cpus=2) == 0
    assert [t.state.name for t in _ostudy().trials] == ["COMPLETE", "WAITING"]
    b_runs = {
        r.data.tags[schema.TAG_RUN_KEY]: r for r in _runs() if r.data.tags.get(schema.TAG_ROLE) == "trial"
    }
    assert len(b_runs) == 1
    assert _main("study-export", f) == 0
    capsys.readouterr()

    c = homes("c")
    shutil.copytree(b / "reports" / "studies", c / "reports" / "studies")  # as git carries it
    assert _main("study-import", f) == 0
    assert study.run_study(f, num_cpus=2) == 0
    out = capsys.readouterr().out
    assert "1 trial(s) done, 1 to run" in out, out
    assert "(1 new this time)" in out, out
    trials = _ostudy().trials
    assert [t.state.name for t in trials] == ["COMPLETE", "COMPLETE"]
    assert [t.params for t in trials] == params
    children = [r for r in _runs() if r.data.tags.get(schema.TAG_ROLE) == "trial"]
    assert len(children) == 2 and all(r.info.status == "FINISHED" for r in children)
    first = {r.data.tags[schema.TAG_RUN_KEY]: r for r in children if r.data.tags[schema.TAG_TRIAL] == "0"}
    assert set(first) == set(b_runs)
    assert sorted(trials[0].user_attrs["run_ids"]) == sorted(r.info.run_id for r in first.values())
    for key, r in first.items():  # imported, not trained again: same start, no checkpoint of it in c
        assert r.info.start_time == b_runs[key].info.start_time
        assert not (c / "runs" / "checkpoints" / "study_tiny_move" / key).exists()
    for r in children:  # ... while the continued trial's runs were trained here
        if r.data.tags[schema.TAG_TRIAL] == "1":
            assert (c / "runs" / "checkpoints" / "study_tiny_move" / r.data.tags[schema.TAG_RUN_KEY]).is_dir()
    parent = [r for r in _runs() if r.data.tags.get(schema.TAG_ROLE) == "study_parent"]
    assert len(parent) == 1 and all(
        r.data.tags["mlflow.parentRunId"] == parent[0].info.run_id for r in children
    )

    name = "study_tiny_move.md"
    assert (c / "reports" / name).read_text() == (a / "reports" / name).read_text()
    assert "| 0 | COMPLETE |" in (c / "reports" / name).read_text()


def test_what_study_export_writes_is_not_ignored_by_git():
    """`make study-export` says to commit reports/studies/<study>/; .gitignore once ignored it (the rule
    /reports/*/* for local reports caught it). What stays local stays ignored."""
    import subprocess

    root = Path(__file__).resolve().parent.parent

    def ignored(rel: str) -> bool:
        res = subprocess.run(["git", "-C", str(root), "check-ignore", "-q", "--no-index", rel], check=False)
        assert res.returncode in (0, 1), res
        return res.returncode == 0

    committed = [
        "reports/studies/alpha-long/study.json",
        "reports/studies/alpha-long/runs/study_alpha_long-0123456789abcdef.json",
        "reports/studies/alpha-long/runs/study_alpha_long-0123456789abcdef.policy.pt.xz",
        "reports/short/runs/fig2-0123456789abcdef.json",
        "reports/quick/runs/fig2-0123456789abcdef.json",
        "reports/short/claims.md",
        "reports/study_alpha-long.md",
    ]
    assert [p for p in committed if ignored(p)] == []
    assert ignored("reports/quick/claims.md") and ignored("runs/mlflow.db")
