"""The sweep's wall-time estimate: rates measured by this store's finished runs, else the table."""

from __future__ import annotations

import pytest

from mask import envs, schema, throughput, tracking, versions


def test_run_rate_is_total_steps_over_total_time():
    # setup log at step 1 and a log 100 steps after a restart are left out; a step logged twice keeps its last
    points = [(1, 2.0), (10_000, 100.0), (20_000, 50.0), (20_000, 200.0), (20_100, 3.0)]
    assert throughput.run_rate(points) == pytest.approx(19_999 / (9_999 / 100 + 10_000 / 200))
    assert throughput.run_rate([(5, 1.0)]) is None


def _run(exp, algo, rates, status="FINISHED", **tags):
    base = {
        schema.TAG_ALGO: algo,
        schema.TAG_ENV: "hallway_group",
        schema.TAG_RESULTS_VERSION: str(versions.BASE),
    }
    rid = tracking.create_run(exp, algo, {**base, **tags})
    for i, r in enumerate(rates, 1):
        tracking.log_metrics(rid, {schema.M_ENV_STEPS_PER_S: r}, step=i * 10_000)
    tracking.log_metrics(rid, {schema.M_TEST_RETURN: 0.0}, step=len(rates) * 10_000)
    tracking.set_terminated(rid, status)


def test_observed_rates_take_the_median_of_finished_current_runs(home):
    exp = tracking.get_or_create_experiment("tp")
    for rate in (100.0, 400.0):
        _run(exp, "mask", [rate] * 6)
    _run(exp, "mask_paper", [120.0] * 6)  # a variant of the same cost measures its base
    _run(exp, "mask", [1.0] * 6, status="FAILED")  # not finished
    _run(exp, "mask", [1.0] * 6, **{schema.TAG_COPIED_FROM: "x"})  # a copy: its times are the original's
    _run(exp, "mask", [1.0] * 6, **{schema.TAG_RESULTS_VERSION: "0"})  # older code
    _run(exp, "qmix", [1.0] * 2)  # too short to measure training
    observed = throughput.observed_rates()
    assert observed == {("mask", "hallway_group"): pytest.approx(120.0)}
    for rate in (200.0, 210.0, 220.0):  # three later runs (a new machine, less load): they decide
        _run(exp, "mask", [rate] * 6)
    assert throughput.observed_rates() == {("mask", "hallway_group"): pytest.approx(210.0)}
    runs = [
        ({"algo": "mask", "env": "hallway_group"}, 120_000),
        ({"algo": "qmix", "env": "hallway_group"}, 0),
    ]
    assert throughput.estimate_seconds(runs, 1, observed) == pytest.approx(1000.0)
    line = throughput.estimate_line("t", [(o, s, s) for o, s in runs], 1)
    assert "this store's finished runs for mask/hallway_group, mask/throughput.py for the rest" in line
    assert throughput.steps_per_s("mask_paper", "hallway_group", observed) == pytest.approx(
        120.0
    )  # same cost
    # Random-K has no runs of its own yet: MASK's measured rate stands in; its own runs then replace it
    assert throughput.steps_per_s("random_k", "hallway_group", observed) == pytest.approx(120.0)
    assert throughput.steps_per_s("random_k", "macf", observed) == envs.facts("macf").steps_per_s["random_k"]
    line = throughput.estimate_line("t", [({"algo": "random_k", "env": "hallway_group"}, 10, 10)], 1)
    assert "this store's finished runs for mask/hallway_group" in line and "for the rest" not in line
    _run(exp, "random_k", [90.0] * 6)
    assert throughput.steps_per_s("random_k", "hallway_group", throughput.observed_rates()) == pytest.approx(
        90.0
    )
