"""`make figures` end to end on a real SQLite MLflow store of synthetic runs with the real tags and metrics.

The synthetic data is designed so that the claims check gives a known mix of verdicts; the expected
statistics are computed here from the logged arrays, independently of `mask.reports.aggregate`.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field

import mlflow
import numpy as np
import pytest
from mlflow.entities import Metric
from scipy import stats

from mask import experiments as mask_experiments
from mask import schema, versions
from mask.reports import queries
from mask.reports.build import build_all
from mask.traces import TRACE_ARTIFACT, make_trace

PROFILE = "paper"  # the verdicts are checked on the paper profile; "quick" is a pipeline check only
OTHER_PROFILE = "quick"
STEPS = np.arange(0, 200_001, 10_000)  # 21 evaluations; each seed's steps are jittered a little


def _declared_key(experiment, label, seed, budget):
    """The run key a declared experiment file gives this series and seed (the reports count only those), or
    None for a run no file declares."""
    from mask.reports import queries

    path = queries._file_of(experiment)
    if path is None:
        return None
    exp = mask_experiments.load_experiment(path)
    if budget not in exp.profiles:
        return None
    keys = {(s.series, s.seed): s.run_key for s in mask_experiments.expand(exp, budget)}
    return keys.get((label, int(seed)))


@dataclass
class Store:
    uri: str
    client: object
    artifacts: str
    logged: dict = field(default_factory=dict)  # (experiment, label, seed) -> {metric: (steps, values)}
    experiments: dict = field(default_factory=dict)

    def run(
        self,
        experiment,
        label,
        algo,
        seed,
        metrics,
        k="n/a",
        erasure="1.0",
        status="FINISHED",
        budget=PROFILE,
        trace=None,
        extra_tags=None,
    ):
        if experiment not in self.experiments:
            self.experiments[experiment] = self.client.create_experiment(
                experiment, artifact_location=f"{self.artifacts}/{experiment}"
            )
        tags = {
            schema.TAG_ALGO: algo,
            schema.TAG_K: str(k),
            schema.TAG_ERASURE: erasure,
            schema.TAG_SEED: str(seed),
            schema.TAG_PROFILE: budget,
            schema.TAG_SERIES: label,
            schema.TAG_EXPERIMENT: experiment,
            schema.TAG_ROLE: "run",
            schema.TAG_RUN_KEY: _declared_key(experiment, label, seed, budget)
            or f"{algo}-k{k}-p{erasure}-s{seed}-{budget}-{status}".replace("/", "_"),
            schema.TAG_RESULTS_VERSION: str(versions.BASE),
        }
        if status == "FAILED":
            tags[schema.TAG_FAILURE] = "NaN loss"
        tags.update(extra_tags or {})
        tags = {k: v for k, v in tags.items() if v is not None}  # None removes a tag
        run = self.client.create_run(self.experiments[experiment], tags=tags, run_name=f"{label}-s{seed}")
        steps = STEPS + 3 * seed  # slightly different evaluation steps per seed
        batch = [
            Metric(key, float(v), 0, int(s)) for key, vals in metrics.items() for s, v in zip(steps, vals)
        ]
        self.client.log_batch(run.info.run_id, metrics=batch)
        if trace is not None:
            self.client.log_dict(run.info.run_id, trace, TRACE_ARTIFACT)
        self.client.set_terminated(run.info.run_id, status)
        if status != "FAILED" and budget == PROFILE:
            self.logged[(experiment, label, seed)] = {
                m: (steps, np.asarray(v, float)) for m, v in metrics.items()
            }
        return run.info.run_id


def _rise(final, start, rng, noise=0.05):
    """A learning curve rising from `start` to `final`, constant at `final` +- noise from 160k on."""
    ramp = np.clip(STEPS / 150_000, 0, 1)
    return start + (final - start) * ramp + rng.normal(0, noise, STEPS.size) * (ramp < 1)


def _schedule_trace(seed):
    rng = np.random.default_rng(seed)
    scores = rng.normal(size=(30, 5))
    scheduled = np.argsort(-scores, axis=1).argsort(axis=1) < 4
    transmit = scheduled & (rng.random((30, 5)) < 0.9)
    return make_trace(
        env="hallway_group",
        algo="mask",
        obs=rng.normal(size=(30, 5, 2)),
        actions=rng.integers(0, 3, (30, 5)),
        rewards=np.zeros(30),
        scores=scores,
        scheduled=scheduled,
        transmit=transmit,
        t_env=200_000,
        seed=seed,
        k=4,
        erasure_p=1.0,
    )


HALLWAY_STEPS, GROUP0_CLOSES = 8, 4  # the synthetic Hallway Group episode: group 0 closes before step 4


def _hallway_active():
    """[T, N] which agents of the synthetic episode are in an open group (groups 0, 0, 1, 1, 1)."""
    active = np.ones((HALLWAY_STEPS, 5), bool)
    active[GROUP0_CLOSES:, :2] = False
    return active


def _hallway_grants(algo, k, seed):
    """[T, N] the agents granted at each step: MASK the K agents of open groups first (lowest index first),
    Random-K K agents drawn at random."""
    active, rng = _hallway_active(), np.random.default_rng(100 + seed)
    granted = np.zeros_like(active)
    for t in range(HALLWAY_STEPS):
        order = np.argsort(~active[t], kind="stable") if algo == "mask" else rng.permutation(5)
        granted[t, order[:k]] = True
    return granted


def _hallway_trace(algo, k, seed):
    """A Hallway Group trace: open agents at distance 10 - t from the goal, the closed group's at the goal."""
    active = _hallway_active()
    distance = np.where(active, 10 - np.arange(HALLWAY_STEPS)[:, None], 0)
    granted = _hallway_grants(algo, k, seed)
    return make_trace(
        env="hallway_group",
        algo=algo,
        obs=np.stack([distance, active], axis=2),
        actions=np.ones((HALLWAY_STEPS, 5), int),
        rewards=np.zeros(HALLWAY_STEPS),
        scheduled=granted,
        transmit=granted,
        k=k,
    )


def _macf_trace():
    t = np.arange(40) * 0.1
    v = np.stack([np.minimum(t, 0.95), np.minimum(0.9 * t, 0.9)], axis=1)
    x = np.cumsum(v, axis=0) * 0.1
    return make_trace(
        env="macf",
        algo="mask",
        obs=np.concatenate([x, v], 1)[:, None, :].repeat(2, 1),
        actions=np.full((40, 2), 15),
        rewards=-np.ones(40),
        scores=np.zeros((40, 2)),
        scheduled=np.eye(2, dtype=bool)[np.arange(40) % 2],
        transmit=np.eye(2, dtype=bool)[np.arange(40) % 2],
        positions=x,
        velocities=v,
        dt=0.1,
        k=1,
        env_params={"goal": 2.5, "speed_limit": 1.0},
    )


def _populate(store: Store) -> None:
    rng = np.random.default_rng(0)
    W, C, S = schema.M_TEST_WIN_GROUP, schema.M_TEST_COMM_RATE, schema.M_TEST_SCHEDULED_RATE
    ones = np.ones(STEPS.size)
    # Figure 2: MASK (K=4) reaches 2.0; MASIA straddles 1.9; QMIX plateaus at ~1.1; RiskQ at ~0.4;
    # the erasure series has a single finished seed (and one FAILED run).
    for seed in (1, 2, 3):
        store.run(
            "fig2", "QMIX", "qmix", seed, {W: _rise(1.1 + 0.02 * seed, 0, rng), C: 0 * ones, S: 0 * ones}
        )
        store.run(
            "fig2", "RiskQ", "riskq", seed, {W: _rise(0.35 + 0.05 * seed, 0, rng), C: 0 * ones, S: 0 * ones}
        )
        store.run(
            "fig2", "MASIA", "masia", seed, {W: _rise((2.0, 2.0, 1.7)[seed - 1], 0, rng), C: ones, S: ones}
        )
        store.run(
            "fig2",
            "MASK (K=4)",
            "mask",
            seed,
            {W: _rise(2.0, 0, rng), C: 0.8 * ones, S: 0.8 * ones},
            k=4,
            trace=_schedule_trace(seed) if seed == 2 else None,
        )
    store.run(
        "fig2",
        "MASK (K=4, p=0.7)",
        "mask",
        1,
        {W: _rise(1.9, 0, rng), C: 0.57 * ones, S: 0.8 * ones},
        k=4,
        erasure="0.7",
    )
    store.run(
        "fig2", "MASK (K=4, p=0.7)", "mask", 2, {W: _rise(1.9, 0, rng)}, k=4, erasure="0.7", status="FAILED"
    )
    store.run("fig2", "MASK (K=3)", "mask", 1, {W: _rise(1.5, 0, rng)}, k=3)  # not a declared series
    store.run("fig2", "QMIX", "qmix", 9, {W: 5 * ones}, budget=OTHER_PROFILE)  # another profile: filtered out
    # Figure 3: MASK steady near -60, QMIX swinging by ~1000, RiskQ present, MASIA missing.
    swing = 1000 * np.sin(np.arange(STEPS.size))
    for seed in (1, 2, 3):
        store.run(
            "fig3",
            "MASK (K=1)",
            "mask",
            seed,
            {
                schema.M_TEST_RETURN: _rise(-60 - seed, -400, rng, noise=5),
                schema.M_TEST_CRASHES: _rise(0.1 * seed, 3, rng, noise=0.1),
            },
            k=1,
            trace=_macf_trace() if seed == 1 else None,
        )
        store.run(
            "fig3",
            "QMIX",
            "qmix",
            seed,
            {
                schema.M_TEST_RETURN: -1500 + swing + rng.normal(0, 20, STEPS.size),
                schema.M_TEST_CRASHES: 4 + seed + rng.normal(0, 0.3, STEPS.size),
            },
        )
    for seed in (1, 2):
        store.run(
            "fig3",
            "RiskQ",
            "riskq",
            seed,
            {
                schema.M_TEST_RETURN: _rise(-300, -2000, rng, noise=50),
                schema.M_TEST_CRASHES: _rise(1.0, 4, rng, noise=0.2),
            },
        )
    # Figure 4: plateau at K=2, A-SIG above Random-K, MASIA as a reference.
    mask_k, random_k = (0.3, 1.0, 1.7, 1.75, 1.8, 1.8), (0.3, 0.6, 1.0, 1.3, 1.6, 1.8)
    for seed in (1, 2):
        for k in range(6):
            for algo, label, level in (("mask", "MASK", mask_k[k]), ("random_k", "Random-K", random_k[k])):
                store.run(
                    "fig4",
                    f"{label} (K={k})",
                    algo,
                    seed,
                    {W: level + rng.normal(0, 0.03, STEPS.size)},
                    k=k,
                    trace=_hallway_trace(algo, k, seed),
                )
        store.run("fig4", "MASIA", "masia", seed, {W: 1.75 + rng.normal(0, 0.03, STEPS.size)})


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("reports")
    uri = f"sqlite:///{root / 'mlflow.db'}"
    store = Store(uri, mlflow.MlflowClient(uri), str(root / "artifacts"))
    _populate(store)
    lines: list[str] = []
    code = build_all(root / "out", profile=PROFILE, tracking_uri=uri, echo=lines.append)
    return store, root / "out" / PROFILE, code, "\n".join(lines)


# ---- independent statistics --------------------------------------------------------------------------


def _summary(steps, values, summary):
    last = steps[-1]
    if summary == "average":
        return values.mean()
    window = values[steps >= (0.9 if summary == "final" else 0.5) * last]
    return window.std() if summary == "late_std" else window.mean()


def _seeds(store, experiment, label, metric, summary):
    return np.array(
        [
            _summary(*m[metric], summary)
            for (e, lab, _), m in sorted(store.logged.items())
            if e == experiment and lab == label and metric in m
        ]
    )


def _interval(samples, coefs):
    """95% t interval of sum_j c_j mean_j, Welch-Satterthwaite degrees of freedom."""
    value = sum(c * s.mean() for c, s in zip(coefs, samples))
    v = np.array([c**2 * s.var(ddof=1) / s.size for c, s in zip(coefs, samples)])
    n = np.array([s.size for s in samples])
    if v.sum() == 0:
        return np.array([value, value])
    df = v.sum() ** 2 / np.sum(v[v > 0] ** 2 / (n[v > 0] - 1))
    half = stats.t.ppf(0.975, df) * np.sqrt(v.sum())
    return np.array([value - half, value + half])


# ---- tests -------------------------------------------------------------------------------------------


def test_every_figure_and_table_is_written(built):
    _, out, code, _ = built
    assert code == 0
    figures = [
        "fig2_hallway_group",
        "fig3_macf",
        "fig4_k_ablation",
        "fig_erasure",
        "fig_schedule_raster",
        "fig_macf_trajectories",
    ]
    for name in [f"{f}.{ext}" for f in figures for ext in ("png", "pdf")] + [
        "tables.md",
        "tables.tex",
        "summary.csv",
        "claims.md",
        "claims.json",
    ]:
        assert (out / name).stat().st_size > 0, name
    tex = (out / "tables.tex").read_text()
    assert r"\toprule" in tex and r"\midrule" in tex and r"\bottomrule" in tex and "$\\pm$" in tex


def test_table_values_equal_independent_statistics(built):
    store, out, _, _ = built
    with (out / "summary.csv").open() as fh:
        table = list(csv.DictReader(fh))
    checked = 0
    for row in table:
        values = _seeds(store, row["experiment"], row["series"], row["metric"], row["summary"])
        assert int(row["n_seeds"]) == values.size, row
        if values.size == 0:
            assert row["mean"] == "nan"
            continue
        assert float(row["mean"]) == pytest.approx(values.mean(), abs=1e-9), row
        if values.size >= 2:
            lo, hi = _interval([values], [1.0])
            assert float(row["std"]) == pytest.approx(values.std(ddof=1), abs=1e-9), row
            assert (float(row["ci_lo"]), float(row["ci_hi"])) == pytest.approx((lo, hi), abs=1e-9), row
            checked += 1
    assert checked > 40
    # the paper-budget QMIX run (group-win 5) is not mixed into the quick profile
    qmix = [r for r in table if r["table"] == "fig2" and r["series"] == "QMIX" and r["summary"] == "final"]
    assert qmix[0]["n_seeds"] == "3" and float(qmix[0]["mean"]) < 1.5
    # the Markdown table shows the same numbers
    md = (out / "tables.md").read_text()
    riskq = _seeds(store, "fig2", "RiskQ", schema.M_TEST_WIN_GROUP, "final")
    lo, hi = _interval([riskq], [1.0])
    assert f"{riskq.mean():.3f} ± {riskq.std(ddof=1):.3f} [{lo:.3f}, {hi:.3f}]" in md


EXPECTED_VERDICTS = {
    "hg_mask_optimal": "reproduced",  # 2.0 on every seed
    "hg_masia_optimal": "inconclusive",  # seeds at 2.0, 2.0, 1.7: the interval straddles 1.9
    "hg_mask_matches_masia": "inconclusive",
    "hg_qmix_range": "not reproduced",  # ~1.1
    "hg_riskq_range": "reproduced",  # ~0.45
    "erasure_win": "inconclusive",  # one finished seed (the other FAILED)
    "erasure_comm": "inconclusive",
    "k_improves": "reproduced",
    "k_largest_gain_0_2": "reproduced",
    "k_plateau_2": "reproduced",
    "k2_near_masia": "reproduced",
    "asig_beats_random": "reproduced",
    "macf_mask_above_qmix": "reproduced",
    "macf_mask_above_masia": "inconclusive",  # MASIA has no MACF runs
    "macf_mask_stable": "reproduced",
    "macf_qmix_unstable": "reproduced",
    "macf_masia_unstable": "inconclusive",
    "macf_mask_fewer_crashes_qmix": "reproduced",
    "macf_mask_fewer_crashes_masia": "inconclusive",
}


def test_claims_give_the_expected_verdicts(built):
    store, out, _, _ = built
    outcomes = {c["id"]: c for c in json.loads((out / "claims.json").read_text())}
    assert {k: c["verdict"] for k, c in outcomes.items()} == EXPECTED_VERDICTS
    assert "1 seed" in outcomes["erasure_win"]["reason"]
    assert "no runs of MASIA in fig3" in outcomes["macf_mask_above_masia"]["reason"]
    # a combination's value and interval, recomputed here
    W = schema.M_TEST_WIN_GROUP
    mask = [_seeds(store, "fig4", f"MASK (K={k})", W, "average") for k in (1, 2, 3, 4)]
    rand = [_seeds(store, "fig4", f"Random-K (K={k})", W, "average") for k in (1, 2, 3, 4)]
    samples = [s for pair in zip(mask, rand) for s in pair]
    coefs = [0.25, -0.25] * 4
    gap = outcomes["asig_beats_random"]
    assert gap["value"] == pytest.approx(sum(c * s.mean() for c, s in zip(coefs, samples)), abs=1e-9)
    assert (gap["ci_lo"], gap["ci_hi"]) == pytest.approx(tuple(_interval(samples, coefs)), abs=1e-9)
    md = (out / "claims.md").read_text()
    assert "lies within [0.2, 0.6]" in md and "Student's t interval" in md and "pipeline check" not in md
    # the learning preconditions are declared, shown beside the criterion, and met by this data
    assert outcomes["k_plateau_2"]["precondition_met"] is True
    assert outcomes["k_plateau_2"]["precondition_value"] == pytest.approx(
        max(_seeds(store, "fig4", f"MASK (K={k})", W, "final").mean() for k in (2, 3, 4, 5)), abs=1e-9
    )
    assert "at least 1 (half the optimum of 2 group wins)" in outcomes["k_plateau_2"]["precondition"]
    assert outcomes["macf_mask_stable"]["precondition_met"] is True
    assert outcomes["hg_mask_optimal"]["precondition"] is None
    assert "random-play level" in md and "met (" in md
    assert "Student's t interval" in (out / "tables.md").read_text()


def test_fig4_draws_each_seed_beside_its_mean_and_masia_as_a_level_with_its_band(built):
    from mask.reports import figures, k_ablation
    from mask.reports.aggregate import group
    from mask.reports.catalog import paper

    FIG4 = paper().fig4
    store, _, _, _ = built
    W = schema.M_TEST_WIN_GROUP
    result = group(FIG4, PROFILE, queries.fetch_runs(store.client, FIG4, PROFILE))
    fig = figures.fig4_figure(result, k_ablation.collect(store.client, result, []))
    ax = fig.axes[0]
    drawn = {a.get_gid(): a for a in ax.get_children() if a.get_gid()}
    masia = _seeds(store, "fig4", "MASIA", W, "average")
    assert masia.size == 2 and np.allclose(drawn["masia-mean"].get_ydata(), masia.mean())
    band = drawn["masia-band"]
    assert (band.get_y(), band.get_y() + band.get_height()) == pytest.approx(
        (masia.mean() - masia.std(ddof=1), masia.mean() + masia.std(ddof=1))
    )
    for algo, label, offset in (("mask", "MASK", -0.08), ("random_k", "Random-K", 0.08)):
        seeds = [_seeds(store, "fig4", f"{label} (K={k})", W, "average") for k in range(6)]
        mean = drawn[f"{algo}-mean"]
        assert np.allclose(mean.get_xdata(), np.arange(6) + offset)
        assert np.allclose(mean.get_ydata(), [s.mean() for s in seeds])
        dots = drawn[f"{algo}-seeds"].get_offsets()
        expected = [(k + 2.2 * offset, v) for k in range(6) for v in seeds[k]]
        assert len(dots) == 12 and np.allclose(dots, expected)  # 2 seeds at each of the 6 K
    assert "MASIA, all transmit (n=2): mean ± std" in [t.get_text() for t in ax.get_legend().get_texts()]


def test_fig4_schedule_panel_and_table_show_the_useful_grant_share(built):
    from mask.reports import figures, k_ablation
    from mask.reports.aggregate import group
    from mask.reports.catalog import paper

    FIG4 = paper().fig4
    store, out, _, _ = built
    result = group(FIG4, PROFILE, queries.fetch_runs(store.client, FIG4, PROFILE))
    notes = []
    data = k_ablation.collect(store.client, result, notes)
    assert notes == [] and 0 not in data.schedule["mask"]  # nothing granted at K = 0: no share
    ax_s = figures.fig4_figure(result, data).axes[1]
    drawn = {a.get_gid(): a for a in ax_s.get_children() if a.get_gid()}
    # contested steps: 4-7, after group 0 closed (3 of 5 useful); MASK grants the open agents first
    mask = [min(k, 3) / k for k in range(1, 6)]
    assert np.allclose(drawn["schedule-mask-granted"].get_ydata(), mask)
    assert np.allclose(drawn["schedule-mask-chance"].get_ydata(), 3 / 5)
    late = slice(GROUP0_CLOSES, None)
    random = [
        np.mean(
            [_hallway_active()[late][_hallway_grants("random_k", k, seed)[late]].mean() for seed in (1, 2)]
        )
        for k in range(1, 6)
    ]
    assert np.allclose(drawn["schedule-random_k-granted"].get_ydata(), random)
    assert random[-1] == mask[-1] == pytest.approx(3 / 5)  # K = N: everybody granted, the chance level
    table = (out / "fig4_k_ablation.md").read_text()
    assert "Useful grant share: on the contested steps of each run's final greedy test episodes" in table
    assert "from a final evaluation: 0 runs; from a traced episode: 20 runs" in table
    assert "| 0 | " in table and "none (nothing granted at K = 0)" in table
    assert "| 0.750 ± 0.000 (0.750, 0.750; 4, 4 contested steps) | 0.600 ± 0.000 (0.600, 0.600) |" in table
    masia = _seeds(store, "fig4", "MASIA", schema.M_TEST_WIN_GROUP, "average")
    assert f"group-win averaged over training: {masia.mean():.2f} ± " in table


def test_missing_failed_and_extra_runs_are_named(built):
    _, out, _, echoed = built
    assert "fig3: missing series (drawn as absent): MASIA" in echoed
    assert "FAILED run excluded from statistics: MASK (K=4, p=0.7)-s2" in echoed and "NaN loss" in echoed
    assert "runs outside the declared series, drawn and tabulated as 'MASK (K=3)'" in echoed
    assert "| MASIA (no runs) | 0 |" in (out / "tables.md").read_text()
    assert "MASK (K=4, p=0.7)-s2" in (out / "claims.md").read_text()


def test_empty_or_absent_store_says_how_to_make_runs(tmp_path):
    lines: list[str] = []
    absent = tmp_path / "absent.db"
    assert build_all(tmp_path / "out", tracking_uri=f"sqlite:///{absent}", echo=lines.append) == 0
    assert not absent.exists()
    uri = f"sqlite:///{tmp_path / 'empty.db'}"
    mlflow.MlflowClient(uri).create_experiment("fig2", artifact_location=str(tmp_path / "a"))
    assert build_all(tmp_path / "out", tracking_uri=uri, echo=lines.append) == 0
    assert all("make reproduce PROFILE=quick" in line for line in lines) and len(lines) == 2
    assert not (tmp_path / "out").exists()


def test_without_a_profile_every_profile_with_runs_gets_its_own_folder(built, tmp_path):
    store, _, _, _ = built
    lines: list[str] = []
    assert build_all(tmp_path, tracking_uri=store.uri, echo=lines.append) == 0
    assert [line.split("\n")[0] for line in lines if line.startswith("Reports")] == [
        "Reports for profile paper",
        "Reports for profile quick",
    ]
    quick = json.loads((tmp_path / "quick" / "claims.json").read_text())
    assert {c["verdict"] for c in quick} == {"pipeline check"}  # the quick profile never gives a verdict
    md = (tmp_path / "quick" / "claims.md").read_text()
    assert "pipeline check" in md and "**reproduced**" not in md and "Summary: 19 pipeline check." in md
    paper = json.loads((tmp_path / "paper" / "claims.json").read_text())
    assert {c["id"]: c["verdict"] for c in paper} == EXPECTED_VERDICTS


def test_only_runs_of_the_results_version_of_their_config_are_reported(tmp_path, monkeypatch):
    """A results bump of one algorithm (here ``algo.qmix``, version 3) leaves QMIX's runs of version 2 out and
    keeps the runs of every other algorithm at version 2 current."""
    one_bump = (versions.Bump(3, ("algo.qmix",), "a change of QMIX's meaning"),)
    monkeypatch.setattr(versions, "RESULTS_HISTORY", one_bump)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    store = Store(uri, mlflow.MlflowClient(uri), str(tmp_path / "artifacts"))
    for seed in (1, 2, 3):
        store.run(
            "fig2",
            "QMIX",
            "qmix",
            seed,
            {schema.M_TEST_WIN_GROUP: 0.4 + 0.01 * seed * np.ones(STEPS.size)},
            extra_tags={schema.TAG_RESULTS_VERSION: "3"},
        )
        store.run("fig2", "MASIA", "masia", seed, {schema.M_TEST_WIN_GROUP: 1.5 * np.ones(STEPS.size)})
    store.run(
        "fig2",
        "QMIX",
        "qmix",
        4,
        {schema.M_TEST_WIN_GROUP: 5 * np.ones(STEPS.size)},
        extra_tags={schema.TAG_RESULTS_VERSION: "2"},
    )
    store.run(
        "fig2",
        "QMIX",
        "qmix",
        5,
        {schema.M_TEST_WIN_GROUP: 5 * np.ones(STEPS.size)},
        extra_tags={schema.TAG_RESULTS_VERSION: None},
    )  # made before versions existed
    lines: list[str] = []

    def fig2_rows(out) -> dict[str, dict]:  # the final group-win of each series
        with (out / PROFILE / "summary.csv").open() as fh:
            return {
                r["series"]: r
                for r in csv.DictReader(fh)
                if r["table"] == "fig2" and r["metric"] == schema.M_TEST_WIN_GROUP and r["summary"] == "final"
            }

    assert build_all(tmp_path / "out", profile=PROFILE, tracking_uri=uri, echo=lines.append) == 0
    rows = fig2_rows(tmp_path / "out")
    assert rows["QMIX"]["n_seeds"] == "3" and float(rows["QMIX"]["mean"]) == pytest.approx(0.42)
    assert rows["MASIA"]["n_seeds"] == "3"  # QMIX's bump is not MASIA's
    assert "fig2: 2 run(s) of another results version (2, none; current 3) left out" in "\n".join(lines)
    monkeypatch.setattr(versions, "RESULTS_HISTORY", (*one_bump, versions.Bump(4, ("algo.qmix",), "again")))
    lines.clear()
    assert build_all(tmp_path / "out4", profile=PROFILE, tracking_uri=uri, echo=lines.append) == 0
    rows = fig2_rows(tmp_path / "out4")
    assert rows["QMIX"]["n_seeds"] == "0" and rows["MASIA"]["n_seeds"] == "3"
    assert "fig2: 5 run(s) of another results version (2, 3, none; current 4) left out" in "\n".join(lines)


def test_the_tables_and_claims_name_the_numerics_of_their_runs(tmp_path):
    """Reports may mix numerics (float orders): the claims and each table say which its runs carry."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    store = Store(uri, mlflow.MlflowClient(uri), str(tmp_path / "artifacts"))
    for seed, numerics in ((1, "1"), (2, "1"), (3, "2")):
        store.run(
            "fig2",
            "QMIX",
            "qmix",
            seed,
            {schema.M_TEST_WIN_GROUP: 0.5 * np.ones(STEPS.size)},
            extra_tags={schema.TAG_NUMERICS: numerics},
        )
    store.run("fig2", "MASIA", "masia", 1, {schema.M_TEST_WIN_GROUP: np.ones(STEPS.size)})  # untagged
    assert build_all(tmp_path / "out", profile=PROFILE, tracking_uri=uri, echo=lambda _: None) == 0
    out = tmp_path / "out" / PROFILE
    claims_md = (out / "claims.md").read_text()
    (line,) = [ln for ln in claims_md.splitlines() if ln.startswith("Numerics")]
    assert "1 (2 runs), 2 (1 run), none (1 run)" in line
    tables_md = (out / "tables.md").read_text()
    assert "Numerics: 1 (2 runs), 2 (1 run), none (1 run)." in tables_md  # the Figure 2 table's caption
    assert "Numerics: 1 (2 runs), 2 (1 run), none (1 run)" in (out / "tables.tex").read_text()
    with (out / "summary.csv").open() as fh:
        rows = {r["series"]: r for r in csv.DictReader(fh) if r["table"] == "fig2"}
    assert rows["QMIX"]["numerics"] == "1 (2 runs), 2 (1 run)" and rows["MASIA"]["numerics"] == "none (1 run)"


def test_a_users_experiment_gets_generic_figures_and_tables(tmp_path):
    """An experiment file outside the paper's three: one figure per declared metric, the summary table with
    t intervals (Markdown, LaTeX, CSV) and every per-step value as CSV, from `mask figures FILE`."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    store = Store(uri, mlflow.MlflowClient(uri), str(tmp_path / "artifacts"))
    f = tmp_path / "my_experiment.toml"
    f.write_text(
        'experiment = "my_exp"\nenv = "hallway_group"\nseeds = [1, 2, 3]\n'
        'metrics = ["test/win_group_mean", "test/return_mean"]\n'
        '[profiles.paper]\nt_max = 200_000\n[[series]]\nlabel = "MASK lr 1e-3"\nalgo = "mask"\nk = 4\n'
    )
    queries.declare(f)  # its runs get the run keys it declares
    rng = np.random.default_rng(0)
    for label, algo, final in (("MASK lr 1e-3", "mask", 1.5), ("MASK lr 1e-4", "mask", 0.5)):
        for seed in (1, 2, 3):
            store.run(
                "my_exp",
                label,
                algo,
                seed,
                {
                    schema.M_TEST_WIN_GROUP: _rise(final, 0.0, rng),
                    schema.M_TEST_RETURN: _rise(final * 10, -5.0, rng),
                },
                k=4,
            )
    f = tmp_path / "my_experiment.toml"
    f.write_text(
        'experiment = "my_exp"\nenv = "hallway_group"\nseeds = [1, 2, 3]\n'
        'metrics = ["test/win_group_mean", "test/return_mean"]\n'
        '[profiles.paper]\nt_max = 200_000\n[[series]]\nlabel = "MASK lr 1e-3"\nalgo = "mask"\nk = 4\n'
    )
    lines: list[str] = []
    assert build_all(tmp_path / "out", profile=PROFILE, tracking_uri=uri, echo=lines.append, files=[f]) == 0
    out = tmp_path / "out" / PROFILE / "my_exp"
    for name in (
        "test_win_group_mean.png",
        "test_return_mean.pdf",
        "summary.md",
        "summary.tex",
        "summary.csv",
    ):
        assert (out / name).stat().st_size > 100, name
    assert not (tmp_path / "out" / PROFILE / "fig2_hallway_group.png").exists()  # only the named file
    md = (out / "summary.md").read_text()
    assert "Student's t interval" in md and "| MASK lr 1e-3 | `test/win_group_mean` | 3 |" in md
    with (out / "summary.csv").open() as fh:
        rows = [
            r
            for r in csv.DictReader(fh)
            if r["metric"] == schema.M_TEST_WIN_GROUP and r["summary"] == "final"
        ]
    means = {r["series"]: float(r["mean"]) for r in rows}
    assert means["MASK lr 1e-3"] == pytest.approx(1.5, abs=0.1) and means["MASK lr 1e-4"] == pytest.approx(
        0.5, abs=0.1
    )
    with (out / "curves.csv").open() as fh:
        curves = list(csv.DictReader(fh))
    assert len(curves) == 2 * 3 * 2 * STEPS.size and {r["seed"] for r in curves} == {"1", "2", "3"}


def test_runs_of_budget_custom_and_of_a_users_own_profile_get_their_folders(tmp_path):
    """`mask figures` (no --profile) skipped runs of budget `custom` although its help says every profile;
    a budget tag that is not a plain folder name is skipped, never a path."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    store = Store(uri, mlflow.MlflowClient(uri), str(tmp_path / "artifacts"))
    for budget in ("custom", "mine", "../evil"):
        for seed in (1, 2):
            store.run(
                "fig2",
                "QMIX",
                "qmix",
                seed,
                {schema.M_TEST_WIN_GROUP: 0.1 * np.ones(STEPS.size)},
                budget=budget,
            )
    lines: list[str] = []
    assert build_all(tmp_path / "out", tracking_uri=uri, echo=lines.append) == 0
    shown = [line.split("\n")[0] for line in lines if line.startswith("Reports")]
    assert shown == ["Reports for profile custom", "Reports for profile mine"]
    assert (tmp_path / "out" / "custom" / "summary.csv").is_file() and (tmp_path / "out" / "mine").is_dir()
    assert any("skipped runs of budget '../evil'" in line for line in lines)
    assert not (tmp_path / "evil").exists() and sorted(p.name for p in (tmp_path / "out").iterdir()) == [
        "custom",
        "mine",
    ]
