"""The MASK-losses ablation (``studies/ablation_mask_losses.toml``): the default MASK against the paper's literal
equations (``mask_paper``), per seed: the first step at which the test group-win reached ``THRESHOLD``, the value
at the end and the mean of the last ``LAST_EVALS`` evaluations; and a figure with every seed's curve.

What is reported is decided before any data: no interval over 3 seeds is turned into a verdict here; the table
says per seed what each form learned, so a reader sees the spread.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mask import schema
from mask.reports import style
from mask.reports.queries import history, numerics_line, profile_runs

EXPERIMENT = "ablation_mask_losses"
METRIC = schema.M_TEST_WIN_GROUP
THRESHOLD = 1.9
LAST_EVALS = 5


def fetch(
    client, profile: str, current_only: bool = True
) -> tuple[dict[str, dict[str, tuple[np.ndarray, np.ndarray]]], list[dict[str, str]]]:
    """series label -> seed -> (steps, values) of the finished runs (``queries.profile_runs``), and their tags."""
    data: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]] = {}
    tags = []
    for run in profile_runs(client, EXPERIMENT, profile, current_only, finished_only=True):
        label = run.data.tags.get(schema.TAG_SERIES, run.data.tags.get(schema.TAG_ALGO, "?"))
        steps, values = history(client, run.info.run_id, METRIC)
        if steps.size:
            data.setdefault(label, {})[run.data.tags.get(schema.TAG_SEED, "?")] = (steps, values)
            tags.append(dict(run.data.tags))
    return data, tags


def first_reach(steps: np.ndarray, values: np.ndarray, threshold: float = THRESHOLD) -> int | None:
    hit = np.flatnonzero(values >= threshold)
    return int(steps[hit[0]]) if hit.size else None


@style.styled
def write(client, profile: str, out_dir: Path, current_only: bool = True) -> list[Path]:
    data, tags = fetch(client, profile, current_only)
    if not data:
        return []
    rows = []
    fig, ax = style.new_figure(6.4, 3.4)
    dashes = ("-", "--", ":", "-.")
    for j, (label, seeds) in enumerate(sorted(data.items())):
        colour = style.color("mask") if j == 0 else style.OKABE_ITO["blue"]
        for i, seed in enumerate(sorted(seeds, key=lambda s: (len(s), s))):
            steps, values = seeds[seed]
            reach = first_reach(steps, values)
            rows.append(
                f"| {label} | {seed} | {style.steps_label(reach) if reach is not None else 'never'} | "
                f"{values[-1]:.2f} (at {style.steps_label(steps[-1])}) | "
                f"{values[-LAST_EVALS:].mean():.2f} |"
            )
            ax.plot(
                steps,
                values,
                color=colour,
                linestyle=dashes[i % 4],
                linewidth=1.1,
                label=f"{label}, seed {seed}",
            )
    style.steps_axis(ax)
    ax.set_ylabel("test group-win (0-2)")
    ax.legend(loc="best", frameon=False, fontsize=7)
    n = max(len(s) for s in data.values())
    ax.set_title(style.title("MASK: default losses vs the paper's literal equations", profile, f"{n} seeds"))
    written = style.save(fig, out_dir, "ablation_mask_losses")
    text = "\n".join(
        [
            f"# MASK's default losses vs the paper's literal equations [profile: {profile}]",
            "",
            (
                "Default: RiskQ's TD(lambda = 0.6) target with the CVaR argmax on the online network, MASIA's L_repr. "
                "Literal (`mask_paper`): one-step target, argmax on the target network, L_AE + latent-space L_pred "
                "(k = 1..H), no reward term. Hallway Group, K = 4, greedy test of 100 episodes every 10k steps."
            ),
            "",
            numerics_line(tags),
            "",
            (
                f"| series | seed | first step with test group-win >= {THRESHOLD} | value at the end | "
                f"mean of the last {LAST_EVALS} evaluations |"
            ),
            "|---|---|---|---|---|",
            *rows,
            "",
        ]
    )
    path = out_dir / "ablation_mask_losses.md"
    path.write_text(text)
    return [*written, path]
