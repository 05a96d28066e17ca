"""The baseline-vs-original comparison and the ablation table, on synthetic curves and the shipped references."""

from __future__ import annotations

import numpy as np

from mask.reports import ablation, fidelity


def test_every_reference_file_is_shipped_and_has_its_metric():
    for ref in fidelity.REFERENCES:
        for name in ref.files:
            steps, values = fidelity.load_reference(name, ref.ref_metric)
            assert steps.size > 20 and np.all(np.diff(steps) > 0) and np.isfinite(values).all(), name


def _ours(offset: float, seeds=3):
    steps = np.arange(0, 600_001, 10_000)
    ref = fidelity.REFERENCES[
        0
    ]  # QMIX on Hallway Group: three original seeds, one rose to ~1.1, two stayed ~0
    base = np.mean([np.interp(steps, *fidelity.load_reference(f, ref.ref_metric)) for f in ref.files], axis=0)
    return [(f"ours seed {i}", steps, base + offset + 0.01 * i) for i in range(seeds)]


def test_curves_on_top_of_the_reference_are_inside_and_far_ones_outside():
    ref = fidelity.REFERENCES[0]  # QMIX on Hallway Group, three original seeds
    inside = fidelity.compare(ref, _ours(0.0))
    assert inside.compared > 20 and inside.verdict == "inside the spread"
    outside = fidelity.compare(ref, _ours(1.5))
    assert outside.verdict == "outside the spread" and len(outside.separated_steps) > outside.compared // 2
    assert fidelity.compare(ref, []).verdict == "no runs of ours"


def test_one_seed_against_one_original_seed_is_undecided_and_two_are_judged():
    ref = fidelity.REFERENCES[1]  # MASIA on Hallway Group: one original seed
    steps, values = fidelity.load_reference(ref.files[0], ref.ref_metric)
    one = fidelity.compare(ref, [("1", steps, values + 0.05)])  # no spread on either side: never "inside"
    assert one.verdict == fidelity.UNDECIDED and one.separated_steps
    two = fidelity.compare(ref, [("1", steps, values + 0.05), ("2", steps, values - 0.05)])
    assert two.verdict == "inside the spread" and not two.separated_steps
    far = fidelity.compare(ref, [("1", steps, values + 3.0), ("2", steps, values + 3.1)])
    assert far.verdict == "outside the spread"


def test_smoothing_averages_within_the_window_only():
    steps = np.array([0, 10, 20, 100])
    values = np.array([1.0, 2.0, 3.0, 10.0])
    got = fidelity.smooth_at(steps, values, np.array([10, 100, 500]), window=25)
    assert got[0] == 2.0 and got[1] == 10.0 and np.isnan(got[2])


def test_first_reach_of_the_threshold():
    steps = np.array([0, 10, 20, 30])
    assert ablation.first_reach(steps, np.array([0.0, 1.0, 1.95, 2.0])) == 20
    assert ablation.first_reach(steps, np.array([0.0, 1.0, 1.5, 1.8])) is None


def _run(seed: int, t_max: int, rid: str):
    from types import SimpleNamespace

    from mask import schema

    data = SimpleNamespace(tags={schema.TAG_SEED: str(seed)}, params={"t_max": str(t_max)}, metrics={})
    return SimpleNamespace(data=data, info=SimpleNamespace(run_id=rid))


def test_our_seeds_are_taken_at_one_budget_never_mixed():
    """Two QMIX runs at 1M steps (made ahead of the short profile's new MACF budget) beside three at 500k: the
    comparison took seeds 1-2 at 1M and seed 3 at 500k, one spread of two experiments. It takes one budget:
    the one with the most seeds, the longer one on a tie."""
    old = [_run(s, 500_000, f"old{s}") for s in (1, 2, 3)]
    new = [_run(s, 1_000_000, f"new{s}") for s in (1, 2)]
    picked = fidelity.pick_runs(new + old)  # newest first, as MLflow returns them
    assert [(s, r.info.run_id) for s, r in picked] == [("1", "old1"), ("2", "old2"), ("3", "old3")]
    third = _run(3, 1_000_000, "new3")
    picked = fidelity.pick_runs([third, *new, *old])
    assert [r.info.run_id for _, r in picked] == ["new1", "new2", "new3"]
    twice = [_run(10, 500_000, "a"), _run(10, 500_000, "b"), _run(2, 500_000, "c")]
    assert [(s, r.info.run_id) for s, r in fidelity.pick_runs(twice)] == [("2", "c"), ("10", "a")]
    assert fidelity.pick_runs([]) == []
