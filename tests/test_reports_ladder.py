"""The component-ladder report and the plateau diagnosis, on real MLflow runs in a temporary SQLite store.

The curves are made by hand so that each rung's verdict is known in advance; the per-seed numbers are
recomputed here from the logged arrays, independently of ``mask.reports.aggregate``.
"""

from __future__ import annotations

import filecmp

import mlflow
import numpy as np
import pytest
from mlflow.entities import Metric

from mask import schema, versions
from mask.reports import diagnosis, ladder
from mask.reports.build import build_all
from mask.traces import TRACE_ARTIFACT, make_trace

PROFILE = "paper"
VERSION = str(versions.BASE)  # the results version of every config until a bump (mask.versions)
STEPS = np.arange(0, 200_001, 10_000)  # 21 evaluations
FLAT = np.ones(STEPS.size)


class Store:
    """A temporary store; ``run`` makes one run with the report tags and the given metric histories."""

    def __init__(self, root):
        self.uri = f"sqlite:///{root / 'mlflow.db'}"
        self.client = mlflow.MlflowClient(self.uri)
        self.artifacts = root / "artifacts"
        self.ids: dict[str, str] = {}

    def run(
        self,
        experiment,
        label,
        seed,
        metrics,
        algo="mask",
        k=4,
        status="FINISHED",
        steps=STEPS,
        trace=None,
        params=None,
    ):
        if experiment not in self.ids:
            self.ids[experiment] = self.client.create_experiment(
                experiment, artifact_location=str(self.artifacts / experiment)
            )
        tags = {
            schema.TAG_ALGO: algo,
            schema.TAG_K: str(k),
            schema.TAG_ERASURE: "1.0",
            schema.TAG_SEED: str(seed),
            schema.TAG_PROFILE: PROFILE,
            schema.TAG_SERIES: label,
            schema.TAG_EXPERIMENT: experiment,
            schema.TAG_RESULTS_VERSION: VERSION,
        }
        run = self.client.create_run(self.ids[experiment], tags=tags, run_name=f"{label}-s{seed}")
        rid = run.info.run_id
        batch = [
            Metric(key, float(v), 0, int(s)) for key, vals in metrics.items() for s, v in zip(steps, vals)
        ]
        self.client.log_batch(rid, metrics=batch)
        for key, value in (params or {}).items():
            self.client.log_param(rid, key, value)
        if trace is not None:
            self.client.log_dict(rid, trace, TRACE_ARTIFACT)
        if status != "RUNNING":
            self.client.set_terminated(rid, status)
        return rid


def _ladder_file(tmp_path, env, labels, seeds=None):
    """An experiment file declaring ``labels`` as its series (``seeds``: label -> the series' own seeds)."""
    seeds = seeds or {}
    lines = [f'experiment = "{env}_ladder"', f'description = "A test ladder on {env}"', f'env = "{env}"']
    lines.append("seeds = [1, 2, 3]")
    for label in labels:
        lines += ["[[series]]", f'label = "{label}"', 'algo = "mask"', "k = 4"]
        if label in seeds:
            lines.append(f"seeds = {list(seeds[label])}")
    path = tmp_path / f"{env}_ladder.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _rows(md: str, first_cell: str) -> dict[str, list[str]]:
    """The Markdown table rows keyed by their series label (the first / second cell)."""
    out = {}
    for line in md.splitlines():
        if line.startswith("| ") and not line.startswith("| #") and not line.startswith("| series"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            if first_cell == "rank" and cells[0].isdigit():
                out[cells[1]] = cells
            elif first_cell == "label" and not cells[0].isdigit():
                out[f"{cells[0]}/{cells[1]}"] = cells
    return out


def _step_curve(reach_at, high=2.0, low=1.0):
    """1.0 until ``reach_at`` (None: never), then ``high``."""
    steps = STEPS
    return np.where(steps >= reach_at, high, low) if reach_at is not None else low * FLAT


# Hallway Group: the rungs and the verdict each must get against the rung above it.
HG_LABELS = [
    "MASIA",  # 1 of 3 reach 1.9
    "Better",  # 2 of 3 reach, mean over training higher: better
    "Worse",  # 0 reach, flat 1.2: a lower mean: worse
    "Mixed",  # 1 of 3 reach (a single spike) but a lower mean than Worse: no separation
    "Missing",  # declared, never run
    "After missing",  # compared with a rung without runs
    "MASK as it was (K=4)",
    "MASK + fix (K=4)",
]
HG_VERDICTS = {
    "MASIA": "(first rung)",
    "Better": ladder.BETTER,
    "Worse": ladder.WORSE,
    "Mixed": ladder.NO_SEPARATION,
    "Missing": ladder.MISSING,
    "After missing": ladder.MISSING,
    "MASK as it was (K=4)": ladder.BETTER,  # 1 of 3 reach against 0 of 3, a higher mean
    "MASK + fix (K=4)": ladder.BETTER,
}


def _populate_hg(store, experiment):
    W = schema.M_TEST_WIN_GROUP
    curves = {
        "MASIA": [_step_curve(100_000), _step_curve(None), _step_curve(None)],
        "Better": [_step_curve(50_000), _step_curve(150_000), _step_curve(None)],
        "Worse": [1.2 * FLAT] * 3,
        "Mixed": [np.where(STEPS == 100_000, 1.95, 0.0), 0.5 * FLAT, 0.5 * FLAT],
        "After missing": [_step_curve(None)] * 3,
        "MASK as it was (K=4)": [_step_curve(120_000), _step_curve(None), _step_curve(None)],
        "MASK + fix (K=4)": [_step_curve(60_000), _step_curve(80_000), _step_curve(None)],
    }
    for label, per_seed in curves.items():
        for seed, values in enumerate(per_seed, start=1):
            store.run(experiment, label, seed, {W: values}, algo="masia" if label == "MASIA" else "mask")
    # an unfinished and a failed run are named, not counted
    store.run(experiment, "MASK as it was (K=4)", 4, {W: 2.0 * FLAT}, status="RUNNING")
    store.run(experiment, "MASK + fix (K=4)", 4, {W: 2.0 * FLAT}, status="FAILED")
    store.run(experiment, "Not declared", 1, {W: FLAT})
    return curves


@pytest.fixture
def hg(tmp_path):
    store = Store(tmp_path)
    path = _ladder_file(tmp_path, "hallway_group", HG_LABELS, {"MASK as it was (K=4)": [1, 2, 3, 4, 5]})
    curves = _populate_hg(store, "hallway_group_ladder")
    return store, path, curves


def test_each_rung_gets_the_verdict_of_the_rule(hg, tmp_path):
    store, path, _ = hg
    out = tmp_path / "out"
    written = ladder.write(store.client, PROFILE, out, files=[path])
    assert sorted(p.name for p in written) == [
        "hallway_group_ladder.md",
        "hallway_group_ladder.pdf",
        "hallway_group_ladder.png",
    ]
    md = (out / "hallway_group_ladder.md").read_text()
    rows = _rows(md, "rank")
    assert list(rows) == HG_LABELS  # the file's order
    verdicts = {label: cells[6] for label, cells in rows.items()}
    assert verdicts == HG_VERDICTS
    against = {label: cells[7] for label, cells in rows.items()}
    assert against["MASK as it was (K=4)"] == "(the reference)"
    assert against["MASK + fix (K=4)"] == ladder.SUPPORTED
    assert against["Worse"] == f"{ladder.NOT_SUPPORTED} ({ladder.NO_SEPARATION})"  # fewer reach, higher mean
    assert against["Mixed"] == f"{ladder.NOT_SUPPORTED} ({ladder.NO_SEPARATION})"
    assert against["After missing"] == f"{ladder.NOT_SUPPORTED} ({ladder.WORSE})"
    assert against["Missing"] == ladder.MISSING
    assert rows["Missing"][2] == "not run yet (3 seeds declared)"
    assert rows["MASK as it was (K=4)"][2] == "3 of 5 (seed 4 RUNNING)"
    assert rows["MASK + fix (K=4)"][2] == "3 of 3 (seed 4 FAILED)"
    assert [rows[label][3] for label in ("MASIA", "Better", "Worse", "Mixed")] == [
        "1 of 3",
        "2 of 3",
        "0 of 3",
        "1 of 3",
    ]
    assert "count rule, not a significance test" in md
    assert "Not run yet: Missing (3 seeds declared)" in md
    assert "Runs outside the declared series (not in the ladder): Not declared." in md


def test_first_reach_final_and_mean_over_training_per_seed(hg, tmp_path):
    store, path, curves = hg
    out = tmp_path / "out"
    ladder.write(store.client, PROFILE, out, files=[path])
    rows = _rows((out / "hallway_group_ladder.md").read_text(), "label")
    steps = STEPS
    late = steps >= 0.9 * steps[-1]  # the last 10% of the steps: 180k, 190k, 200k
    for label, per_seed in curves.items():
        for seed, values in enumerate(per_seed, start=1):
            cells = rows[f"{label}/{seed}"]
            hit = np.flatnonzero(values >= 1.9)
            expected = f"{STEPS[hit[0]] // 1000}k" if hit.size else "never"
            if hit.size and STEPS[hit[0]] == 0:
                expected = "0"
            assert cells[2] == expected, (label, seed)
            assert cells[3] == f"{values[late].mean():.2f}", (label, seed)
            assert cells[4] == f"{values.mean():.2f}", (label, seed)
    assert rows["Mixed/1"][2] == "100k" and rows["Mixed/1"][3] == "0.00"  # reached once, ends at 0
    ranks = _rows((out / "hallway_group_ladder.md").read_text(), "rank")
    better = curves["Better"]
    assert ranks["Better"][4] == f"{np.mean([v[late].mean() for v in better]):.2f}"
    assert ranks["Better"][5] == f"{np.mean([v.mean() for v in better]):.2f}"


def test_more_seeds_is_a_share_when_the_seed_counts_differ():
    def rung(reached, n, level):
        seeds = [
            ladder.seed_result(
                str(i),
                {schema.M_TEST_WIN_GROUP: (STEPS, _step_curve(50_000 if i < reached else None, low=level))},
                "hallway_group",
            )
            for i in range(n)
        ]
        r = ladder.Rung(f"{reached} of {n}", "mask", tuple(range(n)))
        r.seeds = seeds
        return r

    # by the count each of these would be "no separation" (fewer or as many seeds reach 1.9)
    five, three = rung(3, 5, 1.0), rung(2, 3, 1.0)  # 2 of 3 reach against 3 of 5: a larger share
    assert five.reached > three.reached and ladder.compare(five, three, "hallway_group") == ladder.BETTER
    assert ladder.compare(rung(2, 5, 1.0), rung(2, 3, 1.0), "hallway_group") == ladder.BETTER
    assert ladder.compare(rung(3, 3, 1.0), rung(3, 5, 0.5), "hallway_group") == ladder.WORSE
    assert ladder.compare(rung(1, 3, 1.0), rung(1, 3, 1.0), "hallway_group") == ladder.NO_SEPARATION
    assert ladder.compare(None, three, "hallway_group") == ladder.MISSING


def test_the_macf_ladder_reads_the_return_and_the_crashes(tmp_path):
    store = Store(tmp_path)
    R, C = schema.M_TEST_RETURN, schema.M_TEST_CRASHES
    labels = ["MASK as it was (K=1)", "Value scale", "Risk-neutral", "All fixes", "No crashes logged"]
    path = _ladder_file(tmp_path, "macf", labels)
    levels = {  # (return, crashes): each against the one above
        "MASK as it was (K=1)": (-5000, 10),
        "Value scale": (-2000, 5),  # higher return, fewer crashes: better
        "Risk-neutral": (-4000, 8),  # lower return, more crashes: worse
        "All fixes": (-1000, 9),  # higher return but more crashes: no separation
    }
    for label, (ret, crashes) in levels.items():
        for seed in (1, 2, 3):
            store.run(
                "macf_ladder",
                label,
                seed,
                {R: (ret + 10 * seed) * FLAT, C: (crashes + 0.1 * seed) * FLAT},
                k=1,
            )
    for seed in (1, 2, 3):
        store.run("macf_ladder", "No crashes logged", seed, {R: -500 * FLAT}, k=1)  # the return alone: better
    out = tmp_path / "out"
    ladder.write(store.client, PROFILE, out, files=[path])
    md = (out / "macf_ladder.md").read_text()
    rows = _rows(md, "rank")
    assert {label: cells[6] for label, cells in rows.items()} == {
        "MASK as it was (K=1)": "(first rung)",
        "Value scale": ladder.BETTER,
        "Risk-neutral": ladder.WORSE,
        "All fixes": ladder.NO_SEPARATION,
        "No crashes logged": ladder.BETTER,
    }
    assert rows["Value scale"][7] == ladder.SUPPORTED
    assert rows["Value scale"][3:6] == [
        "-1980",
        "-1980",
        "5.2",
    ]  # final return, mean over training, final crashes
    assert rows["No crashes logged"][5] == "-"
    seeds = _rows(md, "label")
    assert seeds["Risk-neutral/2"][2:5] == ["-3980", "-3980", "8.2"]
    assert (out / "macf_ladder.png").stat().st_size > 1000


def test_a_ladder_without_finished_runs_writes_nothing(tmp_path):
    store = Store(tmp_path)
    path = _ladder_file(tmp_path, "hallway_group", ["A", "B"])
    store.run("hallway_group_ladder", "A", 1, {schema.M_TEST_WIN_GROUP: FLAT}, status="RUNNING")
    assert ladder.write(store.client, PROFILE, tmp_path / "out", files=[path]) == []
    old = store.run("hallway_group_ladder", "A", 2, {schema.M_TEST_WIN_GROUP: FLAT})
    store.client.set_tag(old, schema.TAG_RESULTS_VERSION, "1")  # made by older code: not current
    assert ladder.write(store.client, PROFILE, tmp_path / "out", files=[path]) == []
    assert ladder.write(store.client, PROFILE, tmp_path / "out", current_only=False, files=[path]) != []


def test_the_report_is_the_same_file_when_built_twice(hg, tmp_path):
    store, path, _ = hg
    first, second = tmp_path / "first", tmp_path / "second"
    names = [p.name for p in ladder.write(store.client, PROFILE, first, files=[path])]
    assert names == [p.name for p in ladder.write(store.client, PROFILE, second, files=[path])]
    for name in names:
        assert filecmp.cmp(first / name, second / name, shallow=False), name


def test_make_figures_writes_the_ladder_of_the_declared_file(tmp_path):
    """Through ``build_all``: runs of the declared Hallway Group ladder give its report beside the others."""
    store = Store(tmp_path)
    exp = ladder.experiments.load_experiment(ladder.LADDER_FILES[0])
    for seed in (1, 2, 3):
        store.run(exp.name, "MASK as it was (K=4)", seed, {schema.M_TEST_WIN_GROUP: _step_curve(100_000)})
    lines: list[str] = []
    assert build_all(tmp_path / "out", profile=PROFILE, tracking_uri=store.uri, echo=lines.append) == 0
    md = (tmp_path / "out" / PROFILE / f"{exp.name}.md").read_text()
    assert "| 5 | MASK as it was (K=4) | 3 of 5 | 3 of 3 |" in md
    assert "not run yet (5 seeds declared)" in md  # MASIA, declared with seeds 1-5
    assert (tmp_path / "out" / PROFILE / f"{exp.name}.png").is_file()
    assert not (tmp_path / "out" / PROFILE / f"{ladder.LADDER_FILES[1][:-5]}.md").exists()  # no MACF runs


# ---- the plateau diagnosis ---------------------------------------------------------------------------


def _hallway_trace(seed):
    """An episode in which group 0 (agents 0, 1) wins at step 1 and agent 2 of group 1 reaches the goal at
    step 2 alone (group 1 fails)."""
    pos = np.array([[2, 2, 3, 4, 6], [1, 1, 2, 3, 5], [0, 0, 1, 2, 4]], dtype=float)
    active = np.array([[1, 1, 1, 1, 1], [1, 1, 1, 1, 1], [0, 0, 1, 1, 1]], dtype=float)
    actions = np.array([[1, 1, 1, 1, 1], [1, 1, 1, 1, 1], [0, 0, 1, 1, 1]])
    scores = np.arange(15, dtype=float).reshape(3, 5)
    return make_trace(
        env="hallway_group",
        algo="mask",
        obs=np.stack([pos, active], axis=2),
        actions=actions,
        rewards=np.array([0.0, 1.0, 0.0]),
        scores=scores,
        scheduled=np.argsort(-scores, axis=1).argsort(axis=1) < 4,
        transmit=np.argsort(-scores, axis=1).argsort(axis=1) < 4,
        t_env=200_000,
        seed=seed,
        k=4,
        erasure_p=1.0,
    )


def test_group_outcomes_are_replayed_from_the_traced_episode():
    trace = _hallway_trace(1)
    got = diagnosis.group_outcomes(trace["obs"], trace["actions"], (0, 0, 1, 1, 1))
    assert [(o.group, o.agents, o.outcome, o.step) for o in got] == [
        (0, (0, 1), "won", 1),
        (1, (2, 3, 4), "failed", 2),
    ]
    nobody = diagnosis.group_outcomes(trace["obs"][:1], trace["actions"][:1], (0, 0, 1, 1, 1))
    assert [o.outcome for o in nobody] == ["open at the end", "open at the end"]


def _fig2_and_ladder(store, with_fix=True):
    W, B = schema.M_TEST_WIN_GROUP, schema.M_TEST_BATTLE_WON
    params = {"env.group_ids": "[0, 0, 1, 1, 1]"}
    ids = {}
    for seed, level in ((1, 2.0), (2, 1.05), (3, 1.0)):  # seed 3 ends lowest: the plateaued one
        ids[seed] = store.run(
            "fig2",
            "MASK (K=4)",
            seed,
            {W: _step_curve(100_000, high=level, low=0.5), B: 0.0 * FLAT},
            trace=_hallway_trace(seed),
            params=params,
        )
    store.run("fig2", "QMIX", 9, {W: 0.0 * FLAT}, algo="qmix", k="n/a")  # another series: never picked
    if with_fix:
        ladder_name = ladder.experiments.load_experiment(ladder.LADDER_FILES[0]).name
        grads = {
            schema.train_metric("grad_rl_share_encoder"): 0.4 * FLAT,
            schema.train_metric("grad_rl_share_scorer"): 0.5 * FLAT,
            schema.train_metric("grad_cos_encoder"): -0.1 * FLAT,
            schema.train_metric("grad_cos_scorer"): 0.05 * FLAT,
            schema.train_metric("repr_weight"): np.linspace(1.0, 0.01, STEPS.size),
        }
        ids["fix"] = store.run(
            ladder_name,
            "MASK + balance (K=4)",
            1,
            {W: 1.95 * FLAT, B: 0.95 * FLAT, **grads},
            trace=_hallway_trace(1),
            params=params,
        )
        store.run(ladder_name, "MASK + silence flag (K=4)", 1, {W: 1.5 * FLAT})
        store.run(ladder_name, "MASK as it was (K=4)", 1, {W: 2.0 * FLAT})  # not a "MASK +" series
    return ids


def test_the_diagnosis_picks_the_plateaued_seed_and_the_best_fix(tmp_path):
    store = Store(tmp_path)
    ids = _fig2_and_ladder(store)
    assert diagnosis.plateaued_run(store.client, PROFILE) == ids[3]
    assert diagnosis.best_fix_run(store.client, PROFILE) == ids["fix"]
    out = tmp_path / "out"
    written = diagnosis.write(store.client, PROFILE, out)
    assert sorted(p.name for p in written) == [
        "diagnosis_plateau.md",
        "diagnosis_plateau.pdf",
        "diagnosis_plateau.png",
    ]
    md = (out / "diagnosis_plateau.md").read_text()
    assert f"| plateaued seed | `{ids[3][:8]}` | fig2 | MASK (K=4) | 3 | none | 1.00 | never |" in md
    assert "| MASK + balance (K=4) | 1 | none | 1.95 | 0 |" in md
    assert "group 0 (agents 0, 1) won at step 1; group 1 (agents 2, 3, 4) failed at step 2" in md
    assert "plateaued seed: gradient measurements" in md and "not logged by this run" in md
    assert "best 'MASK +' ladder run: gradient" not in md


def test_the_diagnosis_is_written_without_gradient_metrics_or_a_fixed_run(tmp_path):
    store = Store(tmp_path)
    _fig2_and_ladder(store, with_fix=False)
    out = tmp_path / "out"
    written = diagnosis.write(store.client, PROFILE, out)
    assert (out / "diagnosis_plateau.png").stat().st_size > 1000 and len(written) == 3
    md = (out / "diagnosis_plateau.md").read_text()
    assert "| best 'MASK +' ladder run | none |" in md
    assert "no finished run of a 'MASK + ...' series in ablation_mask_components (profile paper)" in md
    assert "gradient measurements (train/grad_*, train/repr_weight) not logged by this run" in md
    again = tmp_path / "again"
    diagnosis.write(store.client, PROFILE, again)
    assert (again / "diagnosis_plateau.md").read_bytes() == md.encode()
    (tmp_path / "empty").mkdir()
    assert diagnosis.write(Store(tmp_path / "empty").client, PROFILE, tmp_path / "none") == []


def test_runs_at_a_superseded_default_are_left_out_of_the_figures_and_named(tmp_path):
    """A series whose defaults moved (MASK's) keeps its old runs in the store under the same label;
    only the run keys the experiment file declares now count, the others are named in the notes."""
    from mask import experiments
    from mask.reports import build
    from mask.reports.catalog import paper
    from mask.reports.queries import declared_keys, fetch_runs

    FIG2 = paper().fig2
    W = schema.M_TEST_WIN_GROUP
    store = Store(tmp_path)
    keys = declared_keys(FIG2.name, PROFILE)
    spec = next(
        s
        for s in experiments.expand(experiments.load_experiment("fig2_hallway_group.toml"), PROFILE)
        if s.series == "MASK (K=4)" and s.seed == 1
    )
    assert spec.run_key in keys.keys and "MASK (K=4)" in keys.series
    new = store.run(FIG2.name, "MASK (K=4)", 1, {W: 2.0 * FLAT})
    old = store.run(FIG2.name, "MASK (K=4)", 1, {W: FLAT})
    by_hand = store.run(FIG2.name, "MASK (K=4)", 2, {W: FLAT})  # no run key: not made by mask train
    store.client.set_tag(new, schema.TAG_RUN_KEY, spec.run_key)
    store.client.set_tag(old, schema.TAG_RUN_KEY, "00000000deadbeef")
    ignored: list = []
    got = {r.run_id for r in fetch_runs(store.client, FIG2, PROFILE, ignored)}
    assert got == {new, by_hand}
    assert [r.run_id for r in ignored] == [old]
    (note,) = build.version_notes({FIG2.name: ignored})
    assert (
        "1 run(s) whose run key the experiment file does not declare under this profile" in note
        and "MASK (K=4)" in note
    )
    # the ladder's and the ablation's selections read the same rule
    got = {r.info.run_id for r in ladder.profile_runs(store.client, FIG2.name, PROFILE)}
    assert got == {new, by_hand}
    # an experiment no file declares keeps every current run
    assert declared_keys("no_such_experiment", PROFILE) is None


def test_a_rung_with_fewer_than_three_finished_seeds_gets_no_verdict_yet():
    def rung(reached, finished, declared):
        seeds = [
            ladder.seed_result(
                str(i),
                {schema.M_TEST_WIN_GROUP: (STEPS, _step_curve(50_000 if i < reached else None))},
                "hallway_group",
            )
            for i in range(finished)
        ]
        r = ladder.Rung(f"{reached} of {finished}", "mask", tuple(range(declared)))
        r.seeds = seeds
        return r

    reference = rung(1, 5, 5)
    one_seed = rung(1, 1, 3)  # 1 of 1 reached: a share of 1 from a single seed
    assert ladder.compare(reference, one_seed, "hallway_group") == ladder.TOO_FEW
    assert ladder.compare(one_seed, reference, "hallway_group") == ladder.TOO_FEW
    assert ladder.against_reference(reference, one_seed, "hallway_group") == ladder.TOO_FEW
    assert ladder.compare(reference, rung(2, 3, 3), "hallway_group") == ladder.BETTER  # 3 finished: a verdict
    assert ladder.compare(reference, rung(2, 2, 2), "hallway_group") == ladder.BETTER  # it declares only 2
