"""Figure 4's numbers: the effect of K on Hallway Group, and how informative each schedule is.

``collect`` gathers once what ``figures.fig4`` draws and ``markdown`` writes beside it
(``fig4_k_ablation.md``), so that the figure and its table show the same numbers:

- **group-win averaged over training**, per algorithm (MASK's learned A-SIG scheduler, Random-K) and K = 0..5:
  each seed's mean test group-win over all of its evaluations (``aggregate.summarize``, ``"average"``: the
  paper's Figure 4 quantity), and MASIA's (everybody transmits), the full-communication reference;
- **useful grant share** (``traces.grant_share``), per algorithm and K: on the *contested* steps (some but not
  all agents useful) of each run's final greedy test episodes, the share of the granted channel slots (agent i
  scheduled at step t) that went to a *useful* agent: one whose group is still open and who is not at the
  goal, i.e. whose observation the team can still act on (``Facts.useful_agents``). Its **chance level** is
  the share of the contested agent-steps of the same episodes that were useful: what K agents drawn uniformly
  at random each step get in expectation (each agent is granted with probability K/N at every step). Above
  chance: the scheduler prefers the agents that still matter. The other steps are left out because every
  schedule grants the same share there (all useful before any group closes, none once both have). Undefined
  at K = 0 (no grant) and for episodes without a contested step; at K = N every agent is granted, so the share
  is the chance level by construction. Random-K's share is a draw around its own chance level: a check of the
  measure. Source, per run: the final evaluation's ``test/useful_grant_share`` (every test episode, logged by
  runs made since it exists), else its one traced final episode (``traces/episode.json``), which is one
  of the same policy's greedy episodes (tested: ``tests/test_committed_policies.py``).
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
    "Useful grant share: on the contested steps of each run's final greedy test episodes (some but not all "
    "agents useful; on the others every schedule grants the same share), the share of the granted channel "
    "slots (agent i scheduled at step t) that went to a useful agent, one whose group is still open and who is "
    "not at the goal (its observation [distance, group open] reads distance > 0 and open = 1). Chance: the "
    "share of the contested agent-steps of the same episodes that were useful, what K agents drawn uniformly "
    "at random each step get in expectation. Undefined at K = 0 (nothing granted) and for episodes without "
    "a contested step; equal to chance at K = 5 (everybody granted). Per run, from its final evaluation "
    "(`test/useful_grant_share`, all of its test episodes) where it logged one, else from its one traced final "
    "episode."
)


@dataclass(frozen=True)
class KAblation:
    """What Figure 4 shows. ``win``: algorithm -> K -> each seed's group-win averaged over training (seed order;
    only the K that have runs). ``masia``: MASIA's seeds, the same quantity. ``schedule``: algorithm -> K ->
    the useful grant share of each run (seed order) whose traced episode has one (only the K that have one)."""

    win: dict[str, dict[int, np.ndarray]]
    masia: np.ndarray
    schedule: dict[str, dict[int, list[GrantShare]]]
    share_sources: dict[str, int]


def by_algo() -> dict[str, dict[int, SeriesSpec]]:
    """The two scheduled series of Figure 4, in drawing order: algorithm -> K -> series (``catalog.paper()``)."""
    p = catalog.paper()
    return {"mask": p.mask_by_k, "random_k": p.random_by_k}


def collect(client: MlflowClient, result: ExperimentResult, notes: list[str]) -> KAblation:
    """Figure 4's numbers from the grouped runs of ``fig4``, their final evaluations and traced episodes (an
    invalid trace adds a note and counts as absent)."""
    sources: dict[str, int] = {"evaluation": 0, "trace": 0}
    schedule = schedule_by_k(client, result, notes, sources)
    return KAblation(win_by_k(result), _average_win(result, catalog.paper().masia), schedule, sources)


def _average_win(result: ExperimentResult, spec) -> np.ndarray:
    return result.get(spec).per_seed(schema.M_TEST_WIN_GROUP, "average")


def win_by_k(result: ExperimentResult) -> dict[str, dict[int, np.ndarray]]:
    """Algorithm -> K -> each seed's group-win averaged over training, for the K that have runs."""
    out: dict[str, dict[int, np.ndarray]] = {}
    for algo, by_k in by_algo().items():
        values = {k: _average_win(result, by_k[k]) for k in catalog.paper().k_values}
        out[algo] = {k: v for k, v in values.items() if v.size}
    return out


def run_share(client: MlflowClient, run, notes: list[str]) -> tuple[GrantShare | None, str]:
    """(the run's useful grant share, where it came from): its final evaluation's ``test/useful_grant_*``
    metrics when it logged them ("evaluation"), else its traced final episode ("trace")."""
    metrics = client.get_run(run.run_id).data.metrics  # the latest value of each: the final evaluation's
    if schema.M_TEST_USEFUL_SHARE in metrics:
        share = GrantShare(
            metrics[schema.M_TEST_USEFUL_SHARE],
            metrics[schema.M_TEST_USEFUL_CHANCE],
            int(metrics[schema.M_TEST_CONTESTED_STEPS]),
        )
        return share, "evaluation"
    trace = load_trace(client, run, notes)
    return (None if trace is None else useful_grant_share(trace)), "trace"


def schedule_by_k(
    client: MlflowClient, result: ExperimentResult, notes: list[str], sources: dict[str, int] | None = None
) -> dict[str, dict[int, list[GrantShare]]]:
    """Algorithm -> K -> the useful grant share (``run_share``) of each run that has one, in seed order;
    ``sources`` counts where they came from."""
    out: dict[str, dict[int, list[GrantShare]]] = {}
    for algo, by_k in by_algo().items():
        out[algo] = {}
        for k in catalog.paper().k_values:
            shares = []
            for run in result.get(by_k[k]).runs:
                share, source = run_share(client, run, notes)
                if share is not None:
                    shares.append(share)
                    if sources is not None:
                        sources[source] = sources.get(source, 0) + 1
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
    return ("no contested step with a grant" if k in data.win[algo] else "no runs"), "-"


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
            "seed order (for the share: each run that has one, then the number of contested steps in each). "
            + USEFUL_DEFINITION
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
    if any(data.share_sources.values()):
        src = data.share_sources
        lines += [
            (
                f"Useful grant shares from a final evaluation: {src.get('evaluation', 0)} runs; from a traced "
                f"episode: {src.get('trace', 0)} runs."
            ),
            "",
        ]
    return "\n".join(lines)


def write(data: KAblation, result: ExperimentResult, out_dir: Path) -> list[Path]:
    """``fig4_k_ablation.md`` in ``out_dir``."""
    path = out_dir / f"{FILE}.md"
    path.write_text(markdown(data, result))
    return [path]
