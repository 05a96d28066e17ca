"""Behaviour pinned across refactors: a fixed config and seed give the run key and the metric history recorded
in ``tests/fixtures/behaviour_pin.json`` (recorded by ``tests/fixtures/record_behaviour.py`` before the first
refactor of the harness), and every declared experiment keeps the run keys of its series (they name runs already trained)."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest

FIXTURES = Path(__file__).resolve().parent / "fixtures"
sys.path.insert(0, str(FIXTURES))

import record_behaviour  # noqa: E402

PIN = json.loads((FIXTURES / "behaviour_pin.json").read_text())


def _same_history(got: list, want: list) -> bool:
    return len(got) == len(want) and all(
        gs == ws
        and (
            gv == wv
            or (math.isnan(gv) and math.isnan(wv))
            or math.isclose(gv, wv, rel_tol=1e-6, abs_tol=1e-9)
        )
        for (gs, gv), (ws, wv) in zip(got, want)
    )


@pytest.mark.parametrize("name", sorted(PIN["runs"]))
def test_a_pinned_config_gives_the_recorded_run_key_and_metric_history(home, name):
    want = PIN["runs"][name]
    got = record_behaviour.record_run(want["overrides"])
    assert got["run_key"] == want["run_key"]
    # every pinned metric is still logged; the only new ones are the loss-balance diagnostics, which measure
    # the update without changing it (their histories are pinned by the tests of the learner)
    assert set(want["history"]) <= set(got["history"])
    new = set(got["history"]) - set(want["history"])
    diagnostics = ("train/repr_weight", "train/score_abs", "train/score_spread")
    assert all(k.startswith("train/grad_") or k in diagnostics for k in new), sorted(new)
    for key, history in want["history"].items():
        assert _same_history(got["history"][key], history), key
    assert got["trace_sha256"] == want["trace_sha256"]  # the trace but the networks' float outputs: exact
    assert _same_floats(got["trace_network"], want["trace_network"])  # those: within a relative 1e-5


def _same_floats(got, want) -> bool:
    """Nested lists (or dicts) of the same shape, with the same None and bool entries, floats within 1e-5."""
    if isinstance(want, dict):
        return (
            isinstance(got, dict)
            and got.keys() == want.keys()
            and all(_same_floats(got[k], want[k]) for k in want)
        )
    if isinstance(want, list):
        return isinstance(got, list) and len(got) == len(want) and all(map(_same_floats, got, want))
    if isinstance(want, float) and isinstance(got, float):
        return math.isclose(got, want, rel_tol=1e-5, abs_tol=1e-6)
    return got == want


def test_every_declared_experiment_keeps_its_run_keys():
    got = record_behaviour.record_experiments()
    for file, profiles in PIN["experiments"].items():  # new files or profiles may appear; none may change
        assert file in got, file
        for profile, rows in profiles.items():
            assert profile in got[file], f"{file}: profile {profile} is gone"
            assert got[file][profile] == rows, f"{file} [profiles.{profile}]"
