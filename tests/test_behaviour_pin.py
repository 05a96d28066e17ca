"""Behaviour pinned across refactors: a fixed config and seed give the run key and the metric history recorded
in ``tests/fixtures/behaviour_pin.json`` (recorded by ``tests/fixtures/record_behaviour.py`` before the first
refactor of the harness), and every declared experiment keeps the run keys of its series (they name runs already
trained). The pin is re-recorded only with a results bump (the run key changes) or a numerics bump
(``mask.versions``): the recorder refuses anything else."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

# a store to log into, copied (tests/conftest.py: seeded_store); how a store is made is tested in test_tracking.py
pytestmark = pytest.mark.usefixtures("seeded_store")

FIXTURES = Path(__file__).resolve().parent / "fixtures"
sys.path.insert(0, str(FIXTURES))

import record_behaviour  # noqa: E402

from mask import schema  # noqa: E402

PIN = json.loads((FIXTURES / "behaviour_pin.json").read_text())


@pytest.mark.parametrize("name", sorted(PIN["runs"]))
def test_a_pinned_config_gives_the_recorded_run_key_and_metric_history(home, name):
    want = PIN["runs"][name]
    got = record_behaviour.record_run(want["overrides"])
    assert got["run_key"] == want["run_key"]
    # every pinned metric is still logged; the only new ones are the loss-balance diagnostics, which measure
    # the update without changing it (their histories are pinned by the tests of the learner), and the
    # schedule's informativeness, counted in the greedy tests without changing them
    # (tests/test_committed_policies.py)
    assert set(want["history"]) <= set(got["history"])
    new = set(got["history"]) - set(want["history"])
    diagnostics = (
        "train/repr_weight",
        "train/score_abs",
        "train/score_spread",
        schema.M_TEST_USEFUL_SHARE,
        schema.M_TEST_USEFUL_CHANCE,
        schema.M_TEST_CONTESTED_STEPS,
    )
    assert all(k.startswith("train/grad_") or k in diagnostics for k in new), sorted(new)
    for key, history in want["history"].items():
        assert record_behaviour.same_history(got["history"][key], history, key), key
    assert got["trace_sha256"] == want["trace_sha256"]  # the trace but the networks' float outputs: exact
    assert record_behaviour.same_floats(got["trace_network"], want["trace_network"])  # those: within 1e-5


def test_the_pin_was_recorded_under_the_codes_numerics():
    from mask import versions

    assert PIN.get("numerics") == versions.NUMERICS, (
        f"the behaviour pin was recorded under numerics {PIN.get('numerics')} and the code's are "
        f"{versions.NUMERICS}: re-record it (tests/fixtures/record_behaviour.py) in the commit that bumps NUMERICS"
    )


def test_the_recorder_refuses_changed_numbers_under_the_same_run_key_and_numerics():
    (name, want) = next(iter(PIN["runs"].items()))
    key = next(iter(want["history"]))
    moved = json.loads(json.dumps(want))
    moved["history"][key][-1][1] += 1.0  # the same run key, other numbers
    old = {"numerics": 1, "runs": {name: want}}
    (line,) = record_behaviour.refusals(old, {name: moved}, numerics=1)
    assert name in line and key in line and "RESULTS_HISTORY" in line
    assert record_behaviour.refusals(old, {name: moved}, numerics=2) == []  # a numerics bump
    rekeyed = {**moved, "run_key": "0" * 16}  # a results bump: the key moved with the numbers
    assert record_behaviour.refusals(old, {name: rekeyed}, numerics=1) == []
    assert record_behaviour.refusals(old, {name: json.loads(json.dumps(want))}, numerics=1) == []
    # a pin that still holds keeps its recorded entry; one that changed is replaced
    assert record_behaviour.merged(old, {name: moved})[name] is moved
    assert record_behaviour.merged(old, {name: json.loads(json.dumps(want))})[name] is want


def test_gradient_diagnostics_are_pinned_at_the_network_floats_tolerance():
    # the case met on a second CPU: a cosine of nearly orthogonal float32 gradients moved by a relative 1.1e-6
    want = [[100, 0.07375527628452835]]
    cpu = [[100, 0.07375519488714714]]
    assert record_behaviour.same_history(cpu, want, "train/grad_cos_encoder")
    assert not record_behaviour.same_history(cpu, want, "train/loss")  # every other history: within 1e-6
    assert not record_behaviour.same_history([[100, 0.0738]], want, "train/grad_cos_encoder")  # a real change
    assert not record_behaviour.same_history([[110, want[0][1]]], want, "train/grad_cos_encoder")  # the steps


def test_every_declared_experiment_keeps_its_run_keys():
    got = record_behaviour.record_experiments()
    for file, profiles in PIN["experiments"].items():  # new files or profiles may appear; none may change
        assert file in got, file
        for profile, rows in profiles.items():
            assert profile in got[file], f"{file}: profile {profile} is gone"
            assert got[file][profile] == rows, f"{file} [profiles.{profile}]"
