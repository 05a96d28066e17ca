"""Figure 4's numbers: the effect of K on Hallway Group, and how informative each schedule is.

``collect`` gathers once what ``figures.fig4`` draws and ``markdown`` writes beside it
(``fig4_k_ablation.md``), so that the figure and its table show the same numbers:

- **group-win averaged over training**, per algorithm (MASK's learned A-SIG scheduler, Random-K) and K = 0..5:
  each seed's mean test group-win over all of its evaluations (``aggregate.summarize``, ``"average"``: the
  paper's Figure 4 quantity), and MASIA's (everybody transmits), the full-communication reference;
- **useful grant share** (``traces.useful_grant_share``), per algorithm and K: in each run's traced final greedy
  episode (``traces/episode.json``), on the *contested* steps (some but not all agents useful), the share of
  the granted channel slots (agent i scheduled at step t) that went to a *useful* agent: one whose group is
  still open and who is not at the goal, i.e. whose observation the team can still act on. Its **chance
  level** is the share of the contested agent-steps of the same episode that were useful: what K agents drawn
  uniformly at random each step get in expectation (each agent is granted with probability K/N at every
  step). Above chance: the scheduler prefers the agents that still matter. The other steps are left out
  because every schedule grants the same share there (all useful before any group closes, none once both
  have). Undefined at K = 0 (no grant) and for an episode without a contested step; at K = N every agent is
  granted, so the share is the chance level by construction. Random-K's share is a draw around its own chance
  level: a check of the measure.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mlflow import MlflowClient

from mask import schema
from mask.reports import catalog
from mask.reports.aggregate import ExperimentResult
from mask.reports.catalog import SeriesSpec
from mask.reports.queries import load_trace
from mask.reports.tables import decimals, number
from mask.traces import GrantShare, useful_grant_share

ALGO_NAMES = {"mask": "MASK (A-SIG)", "random_k": "Random-K", "masia": "MASIA"}
FILE = "fig4_k_ablation"
USEFUL_DEFINITION = (
    "Useful grant share: in each run's traced final greedy episode, on its contested steps (some but not all "
    "agents useful; on the others every schedule grants the same share), the share of the granted channel "
    "slots (agent i scheduled at step t) that went to a useful agent, one whose group is still open and who is "
    "not at the goal (its observation [distance, group open] reads distance > 0 and open = 1). Chance: the "
    "share of the contested agent-steps of the same episode that were useful, what K agents drawn uniformly "
    "at random each step get in expectation. Undefined at K = 0 (nothing granted) and for an episode without "
    "a contested step; equal to chance at K = 5 (everybody granted)."
)


@dataclass(frozen=True)
class KAblation:
    """What Figure 4 shows. ``win``: algorithm -> K -> each seed's group-win averaged over training (seed order;
    only the K that have runs). ``masia``: MASIA's seeds, the same quantity. ``schedule``: algorithm -> K ->
    the useful grant share of each run (seed order) whose traced episode has one (only the K that have one)."""

    win: dict[str, dict[int, np.ndarray]]
    masia: np.ndarray
    schedule: dict[str, dict[int, list[GrantShare]]]


def by_algo() -> dict[str, dict[int, SeriesSpec]]:
    """The two scheduled series of Figure 4, in drawing order: algorithm -> K -> series (``catalog.paper()``)."""
    p = catalog.paper()
    return {"mask": p.mask_by_k, "random_k": p.random_by_k}


def collect(client: MlflowClient, result: ExperimentResult, notes: list[str]) -> KAblation:
    """Figure 4's numbers from the grouped runs of ``fig4`` and their traced episodes (an invalid trace adds
    a note and counts as absent)."""
    return KAblation(
        win_by_k(result), _average_win(result, catalog.paper().masia), schedule_by_k(client, result, notes)
    )


def _average_win(result: ExperimentResult, spec) -> np.ndarray:
    return result.get(spec).per_seed(schema.M_TEST_WIN_GROUP, "average")


def win_by_k(result: ExperimentResult) -> dict[str, dict[int, np.ndarray]]:
    """Algorithm -> K -> each seed's group-win averaged over training, for the K that have runs."""
    out: dict[str, dict[int, np.ndarray]] = {}
    for algo, by_k in by_algo().items():
        values = {k: _average_win(result, by_k[k]) for k in catalog.paper().k_values}
        out[algo] = {k: v for k, v in values.items() if v.size}
    return out


def schedule_by_k(
    client: MlflowClient, result: ExperimentResult, notes: list[str]
) -> dict[str, dict[int, list[GrantShare]]]:
    """Algorithm -> K -> the useful grant share of each run's traced episode that has one, in seed order."""
    out: dict[str, dict[int, list[GrantShare]]] = {}
    for algo, by_k in by_algo().items():
        out[algo] = {}
        for k in catalog.paper().k_values:
            traces = (load_trace(client, run, notes) for run in result.get(by_k[k]).runs)
            shares = [s for s in (useful_grant_share(t) for t in traces if t is not None) if s is not None]
            if shares:
                out[algo][k] = shares
    return out


# ---- the table beside the figure ---------------------------------------------------------------------


def _mean_std(values: Sequence[float], after: str = "") -> str:
    """'mean ± std (seed values<after>)' with the std over seeds (ddof = 1; none for one seed); '-' without
    values."""
    v = np.asarray(values, dtype=np.float64)
    if not v.size:
        return "-"
    std = float(v.std(ddof=1)) if v.size > 1 else float("nan")
    digits = decimals(float(v.mean()), std)
    text = number(float(v.mean()), digits) + ("" if np.isnan(std) else f" ± {number(std, digits)}")
    return f"{text} ({', '.join(number(float(x), digits) for x in v)}{after})"


def _schedule_cells(data: KAblation, algo: str, k: int) -> tuple[str, str]:
    """(useful grant share, chance level) cells of one algorithm at K, or why there are none."""
    shares = data.schedule[algo].get(k)
    if shares:
        steps = f"; {', '.join(str(s.steps) for s in shares)} contested steps"
        return _mean_std([s.granted for s in shares], steps), _mean_std([s.chance for s in shares])
    if k == 0:
        return "none (nothing granted at K = 0)", "-"
    return ("no traced episode with a contested step" if k in data.win[algo] else "no runs"), "-"


def markdown(data: KAblation, result: ExperimentResult) -> str:
    """The numbers of Figure 4, one row per K, with the definitions."""
    algos = by_algo()
    names = [ALGO_NAMES[a] for a in algos]
    lines = [
        f"# Figure 4. {result.spec.env_label}: effect of K [profile: {result.profile}]",
        "",
        (
            "Group-win averaged over training: each seed's mean test group-win over all of its evaluations "
            "(0-2 groups won per episode); cells are mean ± std over seeds (ddof = 1), then each seed's value in "
            "seed order (for the share: each run whose traced episode has a contested step, then the number of "
            "those steps in each). " + USEFUL_DEFINITION
        ),
        "",
        "| K | "
        + " | ".join(f"{n} group-win" for n in names)
        + " | "
        + " | ".join(f"{n} useful grant share | chance" for n in names)
        + " |",
        "|---|" + "---|" * (3 * len(names)),
    ]
    for k in catalog.paper().k_values:
        wins = [_mean_std(data.win[a][k]) if k in data.win[a] else "no runs" for a in algos]
        shares = [c for a in algos for c in _schedule_cells(data, a, k)]
        lines.append(f"| {k} | " + " | ".join(wins + shares) + " |")
    masia = _mean_std(data.masia) if data.masia.size else "no runs"
    lines += ["", f"MASIA (everybody transmits), group-win averaged over training: {masia}.", ""]
    return "\n".join(lines)


def write(data: KAblation, result: ExperimentResult, out_dir: Path) -> list[Path]:
    """``fig4_k_ablation.md`` in ``out_dir``."""
    path = out_dir / f"{FILE}.md"
    path.write_text(markdown(data, result))
    return [path]
