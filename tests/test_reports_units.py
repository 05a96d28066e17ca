"""Units of `mask.reports` that need no MLflow store: the trace format, curve alignment, claim criteria."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mask import envs, schema
from mask.reports.aggregate import Series, curve, estimate
from mask.reports.catalog import SeriesSpec
from mask.reports.claims import INCONCLUSIVE, NOT_REPRODUCED, REPRODUCED, Above, AtLeast, AtMost, Within
from mask.reports.queries import RunRecord
from mask.traces import TRACE_FORMAT, make_trace, parse_trace


def test_trace_round_trips_through_json():
    rng = np.random.default_rng(0)
    T, N = 7, 2
    trace = make_trace(
        env="macf",
        algo="mask",
        obs=rng.normal(size=(T, N, 4)),
        actions=np.ones((T, N), int),
        rewards=np.arange(T),
        scores=rng.normal(size=(T, N)),
        scheduled=np.eye(N, dtype=bool)[np.arange(T) % N],
        transmit=np.zeros((T, N), bool),
        positions=rng.random((T, N)),
        velocities=rng.random((T, N)),
        t_env=1000,
        seed=3,
        k=1,
        dt=0.1,
        env_params={"goal": 2.5},
    )
    parsed = parse_trace(json.loads(json.dumps(trace)))
    assert trace["format"] == TRACE_FORMAT and (trace["n_steps"], trace["n_agents"]) == (T, N)
    assert parsed.scheduled.dtype == bool and parsed.scheduled[1, 1] and not parsed.scheduled[1, 0]
    np.testing.assert_allclose(parsed.time, np.arange(T) * 0.1)
    assert parsed.env_params == {"goal": 2.5} and parsed.t_env == 1000
    qmix = make_trace(
        env="macf", algo="qmix", obs=np.zeros((T, N, 4)), actions=np.zeros((T, N)), rewards=np.zeros(T)
    )
    assert qmix["scores"] is None and parse_trace(qmix).transmit is None


def test_trace_shapes_are_checked():
    with pytest.raises(ValueError, match="transmit must have shape \\[5, 3\\]"):
        make_trace(
            env="hallway_group",
            algo="mask",
            obs=np.zeros((5, 3, 2)),
            actions=np.zeros((5, 3)),
            rewards=np.zeros(5),
            transmit=np.zeros((5, 2)),
        )
    with pytest.raises(ValueError, match=r"not a mask\.trace\.v1 trace"):
        parse_trace({"format": "something else"})


def _run(seed, steps, values):
    return RunRecord(
        f"id{seed}",
        f"r{seed}",
        "FINISHED",
        {schema.TAG_SEED: str(seed)},
        {"m": (np.asarray(steps), np.asarray(values, float))},
    )


def test_curves_bin_slightly_different_steps_onto_one_grid():
    series = Series(
        SeriesSpec("mask", "MASK"),
        runs=[
            _run(1, [0, 1003, 2003, 3003], [0.0, 1.0, 2.0, 3.0]),
            _run(2, [0, 998, 1998], [1.0, 2.0, 3.0]),  # a shorter seed: the last point has one seed
        ],
    )
    c = curve(series, "m", interval=1000)
    np.testing.assert_array_equal(c.steps, [0, 1000, 2000, 3000])
    np.testing.assert_allclose(c.mean, [0.5, 1.5, 2.5, 3.0])
    np.testing.assert_array_equal(c.n, [2, 2, 2, 1])
    np.testing.assert_allclose(c.std[:3], np.std([0, 1], ddof=1))
    assert np.isnan(c.std[3])


def test_estimate_needs_two_seeds_for_an_interval():
    single = estimate([np.array([1.5])])
    assert single.value == 1.5 and np.isnan(single.lo) and np.isnan(single.std)
    assert np.isnan(estimate([np.array([])]).value)


@pytest.mark.parametrize(
    "criterion, interval, verdict",
    [
        (AtLeast(1.9), (1.9, 2.0), REPRODUCED),
        (AtLeast(1.9), (1.7, 2.0), INCONCLUSIVE),
        (AtLeast(1.9), (1.0, 1.8), NOT_REPRODUCED),
        (Above(0.0), (0.0, 0.0), NOT_REPRODUCED),
        (Above(0.0), (0.1, 0.3), REPRODUCED),
        (AtMost(100), (120, 300), NOT_REPRODUCED),
        (Within(0.2, 0.6), (0.3, 0.5), REPRODUCED),
        (Within(0.2, 0.6), (0.5, 0.9), INCONCLUSIVE),
        (Within(0.2, 0.6), (1.0, 1.2), NOT_REPRODUCED),
    ],
)
def test_criteria_are_predicates_on_the_interval(criterion, interval, verdict):
    assert criterion.verdict(*interval) == verdict
    assert "95% CI" in str(criterion)


# ---- intervals: coverage at the seed counts used ------------------------------------------------------


def _coverage(ns, sigmas, coefs, reps, seed):
    """Fraction of `reps` simulated normal data sets whose 95% interval covers the true combination (0)."""
    rng = np.random.default_rng(seed)
    hits = 0
    for _ in range(reps):
        samples = [rng.normal(3.0 * c, s, n) for n, s, c in zip(ns, sigmas, coefs)]  # true value: 3*sum c^2
        e = estimate(samples, coefs)
        truth = 3.0 * sum(c * c for c in coefs)
        hits += e.lo <= truth <= e.hi
    return hits / reps


@pytest.mark.parametrize("n", [3, 5])
def test_interval_covers_a_normal_mean_at_the_nominal_rate(n):
    assert _coverage((n,), (1.0,), (1.0,), reps=4000, seed=n) >= 0.93


@pytest.mark.parametrize(
    "ns, sigmas, coefs",
    [
        ((3, 3), (1.0, 4.0), (1.0, -1.0)),  # a difference of two series with unequal spreads
        ((5, 3), (1.0, 1.0), (1.0, -1.0)),
        ((3,) * 8, (1.0,) * 8, (0.25, -0.25) * 4),  # the A-SIG vs Random-K gap averaged over K
        ((3,) * 4, (0.2, 0.2, 0.2, 1.0), (1 / 3, 1 / 3, 1 / 3, -1.0)),  # the plateau contrast
    ],
)
def test_interval_of_a_combination_keeps_its_coverage(ns, sigmas, coefs):
    assert _coverage(ns, sigmas, coefs, reps=2000, seed=len(ns)) >= 0.93


def test_a_percentile_bootstrap_would_not_cover_at_three_seeds():
    """Why the t interval: the percentile bootstrap this module used before covers ~75% at n = 3."""
    rng = np.random.default_rng(0)
    reps, resamples, n = 2000, 1000, 3
    data = rng.normal(0.0, 1.0, (reps, n))
    idx = rng.integers(0, n, (reps, resamples, n))
    boot = np.take_along_axis(data[:, None, :].repeat(resamples, 1), idx, 2).mean(axis=2)
    lo, hi = np.percentile(boot, [2.5, 97.5], axis=1)
    assert np.mean((lo <= 0) & (hi >= 0)) < 0.85


def test_zero_spread_gives_the_point_itself():
    e = estimate([np.array([2.0, 2.0, 2.0])])
    assert (e.value, e.lo, e.hi) == (2.0, 2.0, 2.0)
    d = estimate([np.array([2.0, 2.0, 2.0]), np.array([1.0, 1.5, 2.0])], [1.0, -1.0])
    assert d.lo < d.value < d.hi and d.df == pytest.approx(2.0)  # only the second term has spread


# ---- learning preconditions and profiles ---------------------------------------------------------------


def _results(level_by_series: dict, experiment, n_seeds=3, profile="paper", noise=0.01):
    """An ExperimentResult whose series sit flat at the given level (+ a little noise), from RunRecords."""
    from mask.reports.aggregate import group

    rng = np.random.default_rng(1)
    steps = np.arange(0, 100_001, 10_000)
    runs = []
    for spec, level in level_by_series.items():
        for seed in range(1, n_seeds + 1):
            values = level + rng.normal(0, noise, steps.size)
            tags = {
                schema.TAG_ALGO: spec.algo,
                schema.TAG_K: str(spec.k if spec.k is not None else "n/a"),
                schema.TAG_ERASURE: str(spec.erasure or 1.0),
                schema.TAG_SEED: str(seed),
            }
            runs.append(
                RunRecord(
                    f"{spec.label}{seed}",
                    spec.label,
                    "FINISHED",
                    tags,
                    dict.fromkeys(experiment.metrics, (steps, values)),
                )
            )
    return {experiment.name: group(experiment, profile, runs)}


def test_a_plateau_of_untrained_curves_is_inconclusive():
    from mask.reports import claims
    from mask.reports.catalog import paper

    FIG4, MASIA, MASK_BY_K, RANDOM_BY_K = paper().fig4, paper().masia, paper().mask_by_k, paper().random_by_k
    plateau = next(c for c in claims.all_claims() if c.id == "k_plateau_2")
    flat = {**{MASK_BY_K[k]: 0.03 for k in range(6)}, **{RANDOM_BY_K[k]: 0.03 for k in range(6)}, MASIA: 0.03}
    untrained = claims.evaluate(plateau, _results(flat, FIG4))
    assert plateau.criterion.verdict(untrained.lo, untrained.hi) == REPRODUCED  # would pass on noise...
    assert untrained.verdict == INCONCLUSIVE and untrained.precondition_met is False  # ...but does not
    assert "learning not shown" in untrained.reason and "< 1 (half the optimum" in untrained.reason
    learned = claims.evaluate(plateau, _results({**flat, **{MASK_BY_K[k]: 1.8 for k in (2, 3, 4, 5)}}, FIG4))
    assert learned.verdict == REPRODUCED and learned.precondition_met is True
    assert learned.precondition_value == pytest.approx(1.8, abs=0.02)


FIG4_CLAIMS = ("k_improves", "k_largest_gain_0_2", "k_plateau_2", "k2_near_masia", "asig_beats_random")


def test_figure4_claims_say_missing_series_then_learning_not_shown_and_decide_once_learned():
    from mask.reports import claims
    from mask.reports.catalog import paper

    FIG4, MASIA, MASK_BY_K, RANDOM_BY_K = paper().fig4, paper().masia, paper().mask_by_k, paper().random_by_k
    HALLWAY_GROUP_RANDOM_WIN_GROUP = envs.facts("hallway_group").random_play["win_group"]

    def verdicts(levels):
        outcomes = {r.claim.id: r for r in claims.evaluate_all(_results(levels, FIG4))}
        return {c: outcomes[c] for c in FIG4_CLAIMS}

    # MASIA copied in, no MASK or Random-K run yet: every claim names its missing series
    for r in verdicts({MASIA: 1.9}).values():
        assert r.verdict == INCONCLUSIVE and r.reason.startswith("missing series: no runs of "), r.reason
    assert "missing series: no runs of MASK (K=5) in fig4; no runs of MASK (K=0) in fig4" in (
        verdicts({MASIA: 1.9})["k_improves"].reason
    )
    # every series present, none left the untrained level (random play's group-win): inconclusive, never
    # reproduced on noise
    untrained = HALLWAY_GROUP_RANDOM_WIN_GROUP
    flat = dict.fromkeys([MASIA, *MASK_BY_K.values(), *RANDOM_BY_K.values()], untrained)
    for r in verdicts(flat).values():
        assert r.verdict == INCONCLUSIVE and r.precondition_met is False, r.claim.id
        assert "learning not shown" in r.reason and "missing series" not in r.reason
    # the paper's shape (gain up to K=2, then a plateau near MASIA, A-SIG above Random-K): all reproduced
    shape = {MASIA: 1.8, **{MASK_BY_K[k]: v for k, v in enumerate((0.3, 1.2, 1.8, 1.8, 1.8, 1.8))}}
    shape |= {RANDOM_BY_K[k]: v for k, v in enumerate((0.3, 0.6, 1.0, 1.3, 1.6, 1.8))}
    assert {c: r.verdict for c, r in verdicts(shape).items()} == dict.fromkeys(FIG4_CLAIMS, REPRODUCED)
    # and the opposite shape is decided as well: MASK losing with K, Random-K above A-SIG
    worse = shape | {MASK_BY_K[k]: 1.6 - 0.08 * k for k in range(6)} | {RANDOM_BY_K[k]: 1.7 for k in range(6)}
    got = verdicts(worse)
    assert got["asig_beats_random"].verdict == NOT_REPRODUCED and got["k_improves"].verdict == NOT_REPRODUCED


def test_macf_stability_needs_a_return_above_random_play():
    from mask.reports import claims
    from mask.reports.catalog import paper

    MACF_RANDOM_RETURN = envs.facts("macf").random_play["return"]

    FIG3, MASK_K1 = paper().fig3, paper().mask_k1
    stable = next(c for c in claims.all_claims() if c.id == "macf_mask_stable")
    below = claims.evaluate(stable, _results({MASK_K1: MACF_RANDOM_RETURN - 500}, FIG3))
    assert below.verdict == INCONCLUSIVE and "random-play level" in below.reason
    above = claims.evaluate(stable, _results({MASK_K1: -60.0}, FIG3))
    assert above.verdict == REPRODUCED and above.reason == ""


def test_every_learning_claim_declares_its_precondition():
    from mask.reports import claims

    needing = {
        "hg_mask_matches_masia",
        "k_improves",
        "k_largest_gain_0_2",
        "k_plateau_2",
        "k2_near_masia",
        "asig_beats_random",
        "macf_mask_stable",
        "macf_qmix_unstable",
        "macf_masia_unstable",
        "macf_mask_above_qmix",
        "macf_mask_above_masia",
        "macf_mask_fewer_crashes_qmix",
        "macf_mask_fewer_crashes_masia",
    }
    assert {c.id for c in claims.all_claims() if c.precondition is not None} == needing


def test_the_quick_profile_is_only_a_pipeline_check():
    from mask.reports import claims
    from mask.reports.catalog import paper

    FIG3, MASK_K1 = paper().fig3, paper().mask_k1
    outcomes = claims.evaluate_all(_results({MASK_K1: -60.0}, FIG3, profile="quick"))
    assert {r.verdict for r in outcomes} == {claims.PIPELINE_CHECK}
    md = claims.markdown(outcomes, "quick", [])
    assert md.count("**pipeline check**") == len(claims.all_claims()) and "reproduced**" not in md


def test_random_play_levels_are_what_the_environment_gives():
    from mask.reports import reference

    macf = reference.random_play("macf")
    assert macf["return"][0] == pytest.approx(envs.facts("macf").random_play["return"], abs=0.01)
    hg = reference.random_play("hallway_group")
    hallway_group = envs.facts("hallway_group")
    assert hg["win_group"][0] == pytest.approx(hallway_group.random_play["win_group"], abs=1e-9)
    assert hallway_group.random_play["win_group"] < hallway_group.optimum["win_group"] / 2


def _hallway(obs, scheduled, algo="mask"):
    from mask.traces import make_trace, parse_trace

    steps, n = np.shape(obs)[:2]
    return parse_trace(
        make_trace(
            env="hallway_group",
            algo=algo,
            obs=obs,
            actions=np.zeros((steps, n)),
            rewards=np.zeros(steps),
            scheduled=scheduled,
        )
    )


def test_useful_grant_share_counts_grants_to_useful_agents_on_contested_steps():
    from mask.traces import GrantShare, make_trace, parse_trace, useful_grant_share

    # 4 steps, 3 agents, obs [distance, group open]. Step 0: all useful (not contested). Step 1: agent 0 at the
    # goal with its group reopened (the shipped simultaneous arrival), agent 2's group closed: only agent 1
    # useful. Step 2: agent 2 closed. Step 3: all closed (not contested).
    obs = [
        [[2, 1], [3, 1], [1, 1]],
        [[0, 1], [2, 1], [4, 0]],
        [[2, 1], [1, 1], [0, 0]],
        [[0, 0], [0, 0], [0, 0]],
    ]
    scheduled = [[True, False, True], [True, True, False], [True, True, False], [True, True, False]]
    share = useful_grant_share(_hallway(obs, scheduled))
    # contested grants: step 1 one useful of two, step 2 two of two; useful agent-steps there: 1 + 2 of 6
    assert share == GrantShare(granted=3 / 4, chance=3 / 6, steps=2)
    assert useful_grant_share(_hallway(obs, np.zeros((4, 3), bool))) is None  # K = 0: nothing granted
    assert useful_grant_share(_hallway(obs[:1] + obs[3:], scheduled[:2])) is None  # no contested step
    everyone = useful_grant_share(_hallway(obs, np.ones((4, 3), bool)))
    assert everyone.granted == everyone.chance == 3 / 6  # K = N: chance by construction
    unscheduled = make_trace(
        env="hallway_group", algo="qmix", obs=obs, actions=np.zeros((4, 3)), rewards=[0] * 4
    )
    assert useful_grant_share(parse_trace(unscheduled)) is None
    macf = make_trace(
        env="macf", algo="mask", obs=obs, actions=np.zeros((4, 3)), rewards=[0] * 4, scheduled=scheduled
    )
    assert useful_grant_share(parse_trace(macf)) is None  # the measure is Hallway Group's


def test_useful_grant_share_of_a_uniform_random_grant_is_the_chance_level_on_average():
    """The chance level is what K agents drawn uniformly at random each step get in expectation: the mean of
    the measure over every choice of K-subsets, one per step, is the share of contested agent-steps that are
    useful."""
    from itertools import combinations, product

    from mask.traces import useful_grant_share

    obs = [
        [[2, 1], [3, 1], [1, 1], [2, 1]],
        [[0, 0], [0, 0], [1, 1], [5, 1]],
        [[0, 0], [0, 0], [0, 0], [4, 1]],
    ]
    n_agents, k = 4, 2
    subsets = [np.isin(np.arange(n_agents), c) for c in combinations(range(n_agents), k)]
    shares = [
        useful_grant_share(_hallway(obs, np.array(grant), "random_k")) for grant in product(subsets, repeat=3)
    ]
    assert {s.chance for s in shares} == {3 / 8} and {s.steps for s in shares} == {
        2
    }  # steps 1, 2: 2 + 1 of 8
    assert np.mean([s.granted for s in shares]) == pytest.approx(3 / 8, abs=1e-12)
    assert min(s.granted for s in shares) == 0 and max(s.granted for s in shares) == 3 / 4  # worst and best
