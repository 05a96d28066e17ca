"""The policies committed with the short profile's runs give the committed numbers.

`reports/short/runs/` carries, beside each run file of a run trained since policies travel with their runs, the
run's controller (`<experiment>-<run key>.policy.pt.xz`, SHA-256 in the run file). The robustness evaluations in
`reports/short/robustness_erasure/evaluations.csv` were made from those runs in the store that trained them. Here
the policy files alone, read from the repository, are evaluated again under the same protocol (greedy, the
evaluation seed, the declared erasure probability, the short profile's 100 test episodes) and must give the
same values: the weights a user clones are the weights behind the committed results.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from mask import evaluate, policy, robustness

# a store to log into, copied (tests/conftest.py: seeded_store); how a store is made is tested in test_tracking.py
pytestmark = pytest.mark.usefixtures("seeded_store")

ROOT = Path(__file__).resolve().parents[1]
RUNS = ROOT / "reports" / "short" / "runs"
EVALUATIONS = ROOT / "reports" / "short" / "robustness_erasure" / "evaluations.csv"
METRICS = ("test/win_group_mean", "test/comm_rate", "test/length_mean")


def _committed(series: str, seed: int) -> tuple[Path, dict]:
    """The run file of Figure 2's ``series`` at ``seed`` and its policy file."""
    for path in sorted(RUNS.glob("fig2-*.json")):
        doc = json.loads(path.read_text())
        tags = doc["tags"]
        if tags.get("mask.series") == series and tags.get("mask.seed") == str(seed) and doc.get("weights"):
            return path.with_name(doc["weights"]["file"]), doc
    raise AssertionError(f"no committed run of Figure 2's {series!r} seed {seed} with its policy")


def _recorded(series: str, seed: int, p: float) -> dict[str, float]:
    with EVALUATIONS.open() as fh:
        rows = [r for r in csv.DictReader(fh) if r["series"] == series and int(r["seed"]) == seed]
    got = {r["metric"]: float(r["value"]) for r in rows if float(r["erasure_p"]) == p}
    assert got, f"no committed evaluation of {series!r} seed {seed} at erasure_p={p}"
    return got


@pytest.mark.parametrize(
    "series, seed, p",
    [("MASK (K=4)", 1, 1.0), ("MASK (K=4)", 1, 0.5), ("MASK (K=4, p=0.7)", 3, 0.7)],
)
def test_a_committed_policy_gives_its_committed_robustness_evaluation(home, series, seed, p):
    rob = robustness.load("robustness_erasure.toml")
    weights, doc = _committed(series, seed)
    assert policy.sha256(weights.read_bytes()) == doc["weights"]["sha256"]
    res = evaluate.evaluate(str(weights), episodes=100, seed=rob.eval_seed, erasure=p, log=False)
    recorded = _recorded(series, seed, p)
    for metric in METRICS:
        # evaluations.csv holds 6 significant digits
        assert res["metrics"][metric] == pytest.approx(recorded[metric], rel=1e-5, abs=1e-9), metric


def test_the_evaluation_counts_the_schedule_as_the_traced_episode_does(home):
    """``test/useful_grant_*`` (counted in ``Trainer.evaluate`` over its test episodes) and the traced
    episode's ``useful_grant_share`` count the same grants: with one test episode, the traced one, they agree
    exactly; with ten, the evaluation counts the contested steps of all ten."""
    from mask import schema
    from mask.traces import parse_trace, useful_grant_share
    from mask.tracked_run import episode_trace

    weights, _ = _committed("MASK (K=4)", 1)
    source = evaluate.load_source(str(weights))
    trainer = evaluate.build(source, {"test_episodes": 1})
    result = trainer.evaluate(index=evaluate.EVAL_INDEX_BASE, trace=True)
    one = useful_grant_share(parse_trace(episode_trace(trainer, result["trace_steps"])))
    assert one is not None and one.steps > 0 and one.granted > one.chance  # it grants the agents that matter
    assert result[schema.M_TEST_USEFUL_SHARE] == pytest.approx(one.granted, abs=1e-12)
    assert result[schema.M_TEST_USEFUL_CHANCE] == pytest.approx(one.chance, abs=1e-12)
    assert result[schema.M_TEST_CONTESTED_STEPS] == one.steps
    ten = evaluate.build(source, {"test_episodes": 10}).evaluate(index=evaluate.EVAL_INDEX_BASE)
    assert ten[schema.M_TEST_CONTESTED_STEPS] > one.steps
    assert ten[schema.M_TEST_USEFUL_CHANCE] < ten[schema.M_TEST_USEFUL_SHARE] <= 1
