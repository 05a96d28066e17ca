"""Measured training throughput, for the wall-time estimate a sweep prints before it starts.

Env steps/s per core with training at the paper cadence (B = 1, one update on 32 episodes per episode), as
``make bench-train`` measured them on the 2-core reference machine (one run per core, both cores busy). Update
the table when the learner's cost changes; the estimate is runs x remaining budget / these rates, scheduled
first-come first-served on the available CPUs (Ray's order), plus the greedy evaluations.
"""

from __future__ import annotations

import heapq
from collections.abc import Sequence
from typing import Any

from mask.progress import fmt_duration

# (algorithm, environment) -> env steps/s per core with training. Estimated on 2026-12-14 from the previous
# benchmark (Hallway Group 160-380, MACF 240-980 steps/s per core at commit ff80b6d) times the speed-up the
# cheaper update measured by CPU time (`bench_train.py --vs-rev ff80b6d`, issue 9's closing note); re-measure
# with `make bench-train` on an idle machine and update.
STEPS_PER_S: dict[tuple[str, str], float] = {
    ("qmix", "hallway_group"): 460.0, ("riskq", "hallway_group"): 345.0, ("masia", "hallway_group"): 260.0,
    ("mask", "hallway_group"): 215.0, ("random_k", "hallway_group"): 215.0,
    ("qmix", "macf"): 1040.0, ("riskq", "macf"): 820.0, ("masia", "macf"): 435.0, ("mask", "macf"): 285.0,
    ("random_k", "macf"): 285.0,
}
SAME_COST = {"mask_paper": "mask"}  # variants that cost what their base costs
DEFAULT_STEPS_PER_S = 150.0  # an algorithm or environment not measured


def steps_per_s(algo: str, env: str) -> float:
    return STEPS_PER_S.get((SAME_COST.get(algo, algo), env), DEFAULT_STEPS_PER_S)


def estimate_seconds(runs: Sequence[tuple[dict[str, Any], int]], cpus: int) -> float:
    """Makespan of ``runs`` ((overrides with algo and env, remaining steps)) on ``cpus`` in submission order."""
    free = [0.0] * max(cpus, 1)
    heapq.heapify(free)
    end = 0.0
    for overrides, steps in runs:
        start = heapq.heappop(free)
        finish = start + steps / steps_per_s(overrides.get("algo", "mask"), overrides.get("env", "hallway_group"))
        end = max(end, finish)
        heapq.heappush(free, finish)
    return end


def estimate_line(title: str, runs: Sequence[tuple[dict[str, Any], int, int]], cpus: int, copies: int = 0) -> str:
    """'[title] estimate: ...' for runs given as (overrides, t_max, remaining steps)."""
    total = sum(r for _, _, r in runs)
    seconds = estimate_seconds([(o, r) for o, _, r in runs], cpus)
    return (f"[{title}] estimate: {len(runs)} runs, {total / 1e6:.2f}M env steps left, about "
            f"{fmt_duration(seconds)} on {cpus} CPU(s) at the measured throughput (mask/throughput.py)"
            + (f"; {copies} identical runs are copied, not trained" if copies else ""))
