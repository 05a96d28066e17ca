"""Our baselines beside the original codes' learning curves: one figure per baseline and a table saying where
ours falls outside the original seeds' spread.

The reference curves (``reference_curves/``, with a README saying how each was made) are the original public
codes run unmodified on this kind of machine: QMIX and MASIA on Hallway Group
(chenf-ai/MASIA@0106fea; QMIX with three seeds), QMIX and RiskQ on MACF (xmu-rl-3dv/RiskQ@5d7bcc1; one seed).

The comparison, stated before any data: both sides are smoothed with a centred moving average over
``SMOOTH_STEPS`` environment steps (test curves are noisy evaluations of 5-100 episodes); at every evaluation
step up to the shorter horizon the range of our seeds and the range of the reference seeds are compared. A step
where the two ranges do not overlap is *separated*. Verdict per baseline: "inside the spread" when at most
``MAX_SEPARATED`` of the compared steps are separated, else "outside", with the steps where it happens. With a
single reference seed its range is one curve: then the question is whether our seeds' range contains it. With a
single seed on *each* side there is no spread to be inside of (two noisy curves are never equal, so every step
would be "separated"): the verdict is then "undecided (one seed each)", with the separated steps still listed;
it takes a second seed of ours.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mask import schema
from mask.reports import style
from mask.reports.queries import history, is_current, numerics_line

REFERENCE_DIR = Path(__file__).with_name("reference_curves")
SMOOTH_STEPS = 50_000
MAX_SEPARATED = 0.25
UNDECIDED = "undecided (one seed each)"


@dataclass(frozen=True)
class Reference:
    algo: str
    env: str
    metric: str  # ours
    ref_metric: str  # the original code's name
    files: tuple[str, ...]  # one per original seed
    label: str


REFERENCES = (
    Reference(
        "qmix",
        "hallway_group",
        schema.M_TEST_WIN_GROUP,
        "test_win_group_mean",
        ("qmix_hallway_group.csv", "qmix_hallway_group_seed2.csv", "qmix_hallway_group_seed3.csv"),
        "test group-win (0-2)",
    ),
    Reference(
        "masia",
        "hallway_group",
        schema.M_TEST_WIN_GROUP,
        "test_win_group_mean",
        ("masia_hallway_group.csv",),
        "test group-win (0-2)",
    ),
    Reference("qmix", "macf", schema.M_TEST_RETURN, "test_return_mean", ("qmix_macf.csv",), "test return"),
    Reference("riskq", "macf", schema.M_TEST_RETURN, "test_return_mean", ("riskq_macf.csv",), "test return"),
)


@dataclass
class Comparison:
    ref: Reference
    ours: list[tuple[str, np.ndarray, np.ndarray]] = field(default_factory=list)  # (seed, steps, values)
    theirs: list[tuple[str, np.ndarray, np.ndarray]] = field(default_factory=list)
    compared: int = 0
    separated_steps: list[int] = field(default_factory=list)

    @property
    def verdict(self) -> str:
        if not self.ours:
            return "no runs of ours"
        if not self.compared:
            return "no overlapping steps"
        if len(self.ours) == 1 and len(self.theirs) == 1:
            return UNDECIDED
        share = len(self.separated_steps) / self.compared
        return "inside the spread" if share <= MAX_SEPARATED else "outside the spread"


def load_reference(name: str, metric: str, directory: Path = REFERENCE_DIR) -> tuple[np.ndarray, np.ndarray]:
    """(steps, values) of one metric of one reference file, sorted by step."""
    steps, values = [], []
    with open(directory / name, newline="") as fh:
        for row in csv.DictReader(fh):
            if row["metric"] == metric:
                steps.append(int(row["t_env"]))
                values.append(float(row["value"]))
    order = np.argsort(steps)
    return np.asarray(steps, np.int64)[order], np.asarray(values, np.float64)[order]


def smooth_at(
    steps: np.ndarray, values: np.ndarray, at: np.ndarray, window: float = SMOOTH_STEPS
) -> np.ndarray:
    """Centred moving average of (steps, values) evaluated at ``at`` (NaN where no point is within the window)."""
    out = np.full(at.shape, np.nan)
    for i, s in enumerate(at):
        near = np.abs(steps - s) <= window / 2
        if near.any():
            out[i] = values[near].mean()
    return out


def compare(
    ref: Reference, ours: list[tuple[str, np.ndarray, np.ndarray]], directory: Path = REFERENCE_DIR
) -> Comparison:
    cmp = Comparison(ref, ours=ours)
    for i, name in enumerate(ref.files, 1):
        steps, values = load_reference(name, ref.ref_metric, directory)
        cmp.theirs.append((f"original seed {i}", steps, values))
    if not ours:
        return cmp
    horizon = min(max(s[-1] for _, s, _ in ours), min(s[-1] for _, s, _ in cmp.theirs))
    grid = np.unique(np.concatenate([s for _, s, _ in ours]))
    grid = grid[(grid >= SMOOTH_STEPS / 2) & (grid <= horizon - SMOOTH_STEPS / 2)]
    mine = np.array([smooth_at(s, v, grid) for _, s, v in ours])
    theirs = np.array([smooth_at(s, v, grid) for _, s, v in cmp.theirs])
    valid = ~np.isnan(mine).any(0) & ~np.isnan(theirs).any(0)
    lo_m, hi_m = mine.min(0), mine.max(0)
    lo_t, hi_t = theirs.min(0), theirs.max(0)
    separated = valid & ((hi_m < lo_t) | (hi_t < lo_m))
    cmp.compared = int(valid.sum())
    cmp.separated_steps = [int(s) for s in grid[separated]]
    return cmp


def fetch_ours(
    client, ref: Reference, profile: str, current_only: bool = True
) -> tuple[list, list[dict[str, str]]]:
    """The finished runs of the baseline on the environment for ``profile``, in any experiment (of the current
    results version unless ``current_only`` is false), one per seed and all at one budget (``pick_runs``):
    (label, steps, values) each, and their tags."""
    filt = (
        f"tags.`{schema.TAG_ALGO}` = '{ref.algo}' and tags.`{schema.TAG_ENV}` = '{ref.env}' and "
        f"tags.`{schema.TAG_PROFILE}` = '{profile}' and attributes.status = 'FINISHED'"
    )
    exps = [e.experiment_id for e in client.search_experiments()]
    runs = client.search_runs(exps, filt, max_results=1000) if exps else []
    usable = [
        r
        for r in runs
        if ref.metric in r.data.metrics and (not current_only or is_current(r.data.tags, r.data.params))
    ]
    chosen = pick_runs(usable)
    ours = [(f"ours seed {s}", *history(client, r.info.run_id, ref.metric)) for s, r in chosen]
    return ours, [dict(r.data.tags) for _, r in chosen]


def pick_runs(runs: list) -> list[tuple[str, object]]:
    """(seed, run) pairs, one run per seed, every one at the same budget (``t_max``): the budget with the most
    seeds, the longer one on a tie. A profile can hold runs at two budgets (an experiment file's own budget, or
    runs made ahead of a profile's new budget), and one seed at 500k steps beside two at 1M would make a spread
    of different experiments. Within a budget the first run of a seed wins (the same config may sit in several
    experiments, with identical numbers). Seeds in their natural order."""
    by_budget: dict[int, dict[str, object]] = {}
    for run in runs:
        budget = int(float(run.data.params.get("t_max", 0) or 0))
        seed = run.data.tags.get(schema.TAG_SEED, "?")
        by_budget.setdefault(budget, {}).setdefault(seed, run)
    if not by_budget:
        return []
    best = by_budget[max(by_budget, key=lambda b: (len(by_budget[b]), b))]
    return [(s, best[s]) for s in sorted(best, key=lambda x: (len(x), x))]


@style.styled
def figure(cmp: Comparison, profile: str, out_dir: Path) -> list[Path]:
    ref = cmp.ref
    fig, ax = style.new_figure(6.4, 3.4)
    horizon = max([s[-1] for _, s, _ in cmp.ours], default=None)
    for i, (label, s, v) in enumerate(cmp.theirs):
        keep = s <= 1.5 * horizon if horizon else slice(None)
        ax.plot(
            s[keep],
            v[keep],
            color="0.45",
            linewidth=1.0,
            linestyle=("-", "--", ":")[i % 3],
            label=label,
            alpha=0.8,
        )
    for i, (label, s, v) in enumerate(cmp.ours):
        ax.plot(
            s,
            v,
            color=style.color(ref.algo),
            linewidth=1.2,
            linestyle=("-", "--", ":", "-.")[i % 4],
            alpha=0.85,
            label=label,
        )
    style.steps_axis(ax)
    ax.set_ylabel(ref.label)
    ax.legend(loc="best", frameon=False)
    note = (
        f"{cmp.verdict}: {len(cmp.separated_steps)}/{cmp.compared} compared steps separated"
        if cmp.ours
        else ""
    )
    ax.set_title(
        style.title(
            f"{ref.algo.upper() if ref.algo != 'masia' else 'MASIA'} on {ref.env}: ours vs the original code",
            profile,
            f"{len(cmp.ours)} seeds of ours",
            note,
        )
    )
    return style.save(fig, out_dir, f"fidelity_{ref.algo}_{ref.env}")


def write(client, profile: str, out_dir: Path, current_only: bool = True) -> list[Path]:
    """The fidelity figures and ``fidelity.md`` for ``profile``."""
    rows, written, used = [], [], []
    for ref in REFERENCES:
        ours, tags = fetch_ours(client, ref, profile, current_only)
        used += tags
        cmp = compare(ref, ours)
        written += figure(cmp, profile, out_dir)
        where = ", ".join(style.steps_label(s) for s in cmp.separated_steps[:12])
        more = " ..." if len(cmp.separated_steps) > 12 else ""
        rows.append(
            f"| {ref.algo} | {ref.env} | {ref.metric} | {len(cmp.theirs)} | {len(cmp.ours)} | "
            f"{cmp.compared} | {len(cmp.separated_steps)} | {cmp.verdict} | {where}{more} |"
        )
    text = "\n".join(
        [
            f"# Baselines against the original codes [profile: {profile}]",
            "",
            __doc__.split("\n\n", 2)[2].strip(),
            "",
            (
                "| baseline | env | metric | original seeds | our seeds | compared steps | separated | verdict | "
                "separated at |"
            ),
            "|---|---|---|---|---|---|---|---|---|",
            *rows,
            "",
            numerics_line(used),
            "",
            (
                "Figures: `fidelity_<algo>_<env>.png`. The original curves: "
                "`mask/reports/reference_curves/README.md`."
            ),
            "",
        ]
    )
    path = out_dir / "fidelity.md"
    path.write_text(text)
    return [*written, path]
