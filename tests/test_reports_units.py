"""Units of `mask.reports` that need no MLflow store: the trace format, curve alignment, claim criteria."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mask import schema
from mask.reports.aggregate import Series, curve, estimate
from mask.reports.catalog import SeriesSpec
from mask.reports.claims import INCONCLUSIVE, NOT_REPRODUCED, REPRODUCED, Above, AtLeast, AtMost, Within
from mask.reports.queries import RunRecord
from mask.reports.traces import TRACE_FORMAT, make_trace, parse_trace


def test_trace_round_trips_through_json():
    rng = np.random.default_rng(0)
    T, N = 7, 2
    trace = make_trace(env="macf", algo="mask", obs=rng.normal(size=(T, N, 4)), actions=np.ones((T, N), int),
                       rewards=np.arange(T), scores=rng.normal(size=(T, N)), scheduled=np.eye(N, dtype=bool)[
                           np.arange(T) % N], transmit=np.zeros((T, N), bool), positions=rng.random((T, N)),
                       velocities=rng.random((T, N)), t_env=1000, seed=3, k=1, dt=0.1,
                       env_params={"goal": 2.5})
    parsed = parse_trace(json.loads(json.dumps(trace)))
    assert trace["format"] == TRACE_FORMAT and (trace["n_steps"], trace["n_agents"]) == (T, N)
    assert parsed.scheduled.dtype == bool and parsed.scheduled[1, 1] and not parsed.scheduled[1, 0]
    np.testing.assert_allclose(parsed.time, np.arange(T) * 0.1)
    assert parsed.env_params == {"goal": 2.5} and parsed.t_env == 1000
    qmix = make_trace(env="macf", algo="qmix", obs=np.zeros((T, N, 4)), actions=np.zeros((T, N)),
                      rewards=np.zeros(T))
    assert qmix["scores"] is None and parse_trace(qmix).transmit is None


def test_trace_shapes_are_checked():
    with pytest.raises(ValueError, match="transmit must have shape \\[5, 3\\]"):
        make_trace(env="hallway_group", algo="mask", obs=np.zeros((5, 3, 2)), actions=np.zeros((5, 3)),
                   rewards=np.zeros(5), transmit=np.zeros((5, 2)))
    with pytest.raises(ValueError, match="not a mask.trace.v1 trace"):
        parse_trace({"format": "something else"})


def _run(seed, steps, values):
    return RunRecord(f"id{seed}", f"r{seed}", "FINISHED", {schema.TAG_SEED: str(seed)},
                     {"m": (np.asarray(steps), np.asarray(values, float))})


def test_curves_bin_slightly_different_steps_onto_one_grid():
    series = Series(SeriesSpec("mask", "MASK"), runs=[
        _run(1, [0, 1003, 2003, 3003], [0.0, 1.0, 2.0, 3.0]),
        _run(2, [0, 998, 1998], [1.0, 2.0, 3.0]),  # a shorter seed: the last point has one seed
    ])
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


@pytest.mark.parametrize("criterion, interval, verdict", [
    (AtLeast(1.9), (1.9, 2.0), REPRODUCED), (AtLeast(1.9), (1.7, 2.0), INCONCLUSIVE),
    (AtLeast(1.9), (1.0, 1.8), NOT_REPRODUCED), (Above(0.0), (0.0, 0.0), NOT_REPRODUCED),
    (Above(0.0), (0.1, 0.3), REPRODUCED), (AtMost(100), (120, 300), NOT_REPRODUCED),
    (Within(0.2, 0.6), (0.3, 0.5), REPRODUCED), (Within(0.2, 0.6), (0.5, 0.9), INCONCLUSIVE),
    (Within(0.2, 0.6), (1.0, 1.2), NOT_REPRODUCED),
])
def test_criteria_are_predicates_on_the_interval(criterion, interval, verdict):
    assert criterion.verdict(*interval) == verdict
    assert "95% CI" in str(criterion)
