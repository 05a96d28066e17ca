"""Measured training throughput, for the wall-time estimate a sweep prints before it starts.

Env steps/s per run with training at the paper cadence (B = 1, one update on 32 episodes per episode) and the
greedy tests, one run per core. Three sources, the first that knows the (algorithm, environment):

1. **this store's finished runs** (``observed_rates``): every FINISHED training run of at least
   ``MIN_OBSERVED_STEPS`` steps and the current results version logs ``perf/env_steps_per_s`` per log interval
   (wall time of the interval, evaluations included); a run's rate is total steps / total time over its intervals
   (``run_rate``: downtime between sessions excluded), and the estimate takes the median over the
   ``RECENT_RUNS`` runs that finished last. It is what this machine, at the concurrency its sweeps ran with,
   actually did; the latest runs, because a store outlives the machine and the load it was made under (the same
   runs can differ by a factor of almost two between a loaded and an idle machine);
2. for an algorithm the store has not measured, the measured rate of its proxy (``PROXY_COST``: Random-K costs
   what MASK costs);
3. the rate the environment declares (``mask.envs.Facts.steps_per_s``), for pairs the store has not seen
   (``DEFAULT_STEPS_PER_S`` where it declares none).

The estimate is runs x remaining budget / these rates, scheduled first-come first-served on the available CPUs
(Ray's order).
"""

from __future__ import annotations

import heapq
import statistics
from collections.abc import Sequence
from typing import Any

from mask import currency, envs, schema, store, tracking
from mask.progress import fmt_duration

SAME_COST = {"mask_paper": "mask"}  # variants that cost what their base costs (measured as their base)
# Algorithms whose cost is close to another's: until the store has measured them, the other's measured rate is a
# better guess than the table (Random-K is MASK's declaration with the scorer replaced by a uniform draw; its own
# finished runs replace the proxy).
PROXY_COST = {"random_k": "mask"}
DEFAULT_STEPS_PER_S = 75.0  # an algorithm or environment not measured (about MASK on Hallway Group)


MIN_OBSERVED_STEPS = 50_000  # shorter runs are dominated by the warm-up (no updates before 32 episodes)
RECENT_RUNS = 3  # per (algorithm, environment): the median over the runs that finished last


def cost_key(algo: str, env: str) -> tuple[str, str]:
    """The (algorithm, environment) whose rate a run costs: a variant (``SAME_COST``) is measured by its base."""
    return SAME_COST.get(algo, algo), env


def rate_key(algo: str, env: str, observed: dict[tuple[str, str], float] | None = None) -> tuple[str, str]:
    """The measured (algorithm, environment) a run's rate comes from: its own cost key if the store measured it,
    else its proxy's (``PROXY_COST``) if that is measured, else its own (the table)."""
    key = cost_key(algo, env)
    if observed and key not in observed and key[0] in PROXY_COST:
        proxy = cost_key(PROXY_COST[key[0]], env)
        if proxy in observed:
            return proxy
    return key


def steps_per_s(algo: str, env: str, observed: dict[tuple[str, str], float] | None = None) -> float:
    key = rate_key(algo, env, observed)
    if observed and key in observed:
        return observed[key]
    return fallback_steps_per_s(*key)


def fallback_steps_per_s(algo: str, env: str) -> float:
    """The rate the environment declares for ``algo`` (``mask.envs.Facts.steps_per_s``), else
    ``DEFAULT_STEPS_PER_S``."""
    try:
        declared = envs.facts(env).steps_per_s
    except ValueError:  # an environment this process does not know (a tag of another store)
        return DEFAULT_STEPS_PER_S
    return float(declared.get(algo, DEFAULT_STEPS_PER_S))


MIN_INTERVAL_STEPS = 1_000  # a log a few steps after a (re)start measures the setup, not training


def run_rate(points: Sequence[tuple[int, float]]) -> float | None:
    """A run's env steps/s from its logged (step, steps/s of the interval ending there): total steps / total time
    over the intervals of at least ``MIN_INTERVAL_STEPS`` steps (a step logged twice keeps its last value)."""
    latest = dict(points)
    steps = sorted(latest)
    total_steps = total_time = 0.0
    prev = 0
    for step in steps:
        span, rate = step - prev, latest[step]
        prev = step
        if span >= MIN_INTERVAL_STEPS and rate > 0:
            total_steps += span
            total_time += span / rate
    return total_steps / total_time if total_time > 0 else None


def observed_rates(client=None) -> dict[tuple[str, str], float]:
    """(algorithm, environment) -> median env steps/s of this store's ``RECENT_RUNS`` last finished training runs
    (see module doc); {} when the store cannot be read."""
    try:
        c = client or store.client()
        ids = [e.experiment_id for e in store.retry(c.search_experiments)]
        runs = tracking.search_runs(ids, "attributes.status = 'FINISHED'", c=c) if ids else []
        rates: dict[tuple[str, str], list[tuple[int, int, float]]] = {}  # key -> (end, start, rate)
        for run in runs:
            tags = run.data.tags
            if (
                tags.get(schema.TAG_ROLE, "run") not in ("run", "trial")
                or schema.TAG_COPIED_FROM in tags
                or not currency.is_current(tags, run.data.params)
            ):
                continue
            if run.data.metrics.get(schema.M_TEST_RETURN) is None:
                continue
            hist = store.retry(c.get_metric_history, run.info.run_id, schema.M_ENV_STEPS_PER_S)
            if not hist or max(m.step for m in hist) < MIN_OBSERVED_STEPS:
                continue
            rate = run_rate([(m.step, m.value) for m in sorted(hist, key=lambda m: (m.step, m.timestamp))])
            if rate is not None:
                key = cost_key(tags.get(schema.TAG_ALGO, "?"), tags.get(schema.TAG_ENV, "?"))
                rates.setdefault(key, []).append((run.info.end_time or 0, run.info.start_time or 0, rate))
        return {
            k: float(statistics.median(r for *_, r in sorted(v)[-RECENT_RUNS:])) for k, v in rates.items()
        }
    except Exception:  # noqa: BLE001 - an estimate must never stop a sweep
        return {}


def estimate_seconds(
    runs: Sequence[tuple[dict[str, Any], int]],
    cpus: int,
    observed: dict[tuple[str, str], float] | None = None,
) -> float:
    """Makespan of ``runs`` ((overrides with algo and env, remaining steps)) on ``cpus`` in submission order."""
    free = [0.0] * max(cpus, 1)
    heapq.heapify(free)
    end = 0.0
    for overrides, steps in runs:
        start = heapq.heappop(free)
        rate = steps_per_s(overrides.get("algo", "mask"), overrides.get("env", "hallway_group"), observed)
        finish = start + steps / rate
        end = max(end, finish)
        heapq.heappush(free, finish)
    return end


def estimate_line(
    title: str,
    runs: Sequence[tuple[dict[str, Any], int, int]],
    cpus: int,
    copies: int = 0,
    observed: dict[tuple[str, str], float] | None = None,
) -> str:
    """'[title] estimate: ...' for runs given as (overrides, t_max, remaining steps), at the ``observed`` rates
    (default: this store's, ``observed_rates``)."""
    total = sum(r for _, _, r in runs)
    observed = observed_rates() if observed is None else observed
    pairs = {rate_key(o.get("algo", "mask"), o.get("env", "hallway_group"), observed) for o, _, _ in runs}
    seen = sorted(pairs & set(observed))
    seconds = estimate_seconds([(o, r) for o, _, r in runs], cpus, observed)
    source = (
        (
            f"this store's finished runs for {', '.join(f'{a}/{e}' for a, e in seen)}"
            + (", mask/throughput.py for the rest" if len(seen) < len(pairs) else "")
        )
        if seen
        else "mask/throughput.py"
    )
    return (
        f"[{title}] estimate: {len(runs)} runs, {total / 1e6:.2f}M env steps left, about "
        f"{fmt_duration(seconds)} on {cpus} CPU(s) at the measured throughput ({source})"
        + (f"; {copies} identical runs are copied, not trained" if copies else "")
    )
