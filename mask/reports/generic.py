"""Figures and tables for any declared experiment (``studies/*.toml``): what a user's own experiment gets.

The paper's three experiments keep their own layouts (``figures.py``); every other experiment file gets, per
profile with runs, under ``reports/<profile>/<experiment>/``:

- one curve figure per metric the file declares (``metrics = [...]``; default: the environment's headline metrics),
  one line per series (the runs' ``mask.series`` label), mean over seeds and a band of +- one std;
- ``summary.md`` / ``summary.tex`` / ``summary.csv``: per series and metric the number of seeds and, over seeds,
  the mean and the 95% Student's t interval of the final value and of the average over training
  (``aggregate`` definitions);
- ``curves.csv``: every per-step value (series, seed, step, metric, value), for plotting in other tools.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

from mask import envs, schema
from mask.reports import style
from mask.reports.aggregate import INTERVAL_METHOD, Series, curve, estimate, test_interval
from mask.reports.catalog import ExperimentSpec
from mask.reports.queries import declare, fetch_runs, numerics_line

SUMMARY_KINDS = ("final", "average")


def metrics_of(exp) -> tuple[str, ...]:
    """The metrics the file names, else its environment's headline metrics (``mask.envs.Facts``)."""
    return tuple(exp.metrics) or envs.facts(exp.env).headline_tests()


def group_by_label(runs) -> list[Series]:
    by_label: dict[str, Series] = {}
    for run in runs:
        label = run.tags.get(schema.TAG_SERIES) or run.tags.get(schema.TAG_ALGO, "?")
        s = by_label.setdefault(label, Series(None))
        (s.failed if run.failed else s.runs).append(run)
    return [by_label[k] for k in sorted(by_label)]


def fmt_estimate(e) -> str:
    """An ``Estimate`` as table text: "mean [lo, hi]", "mean (n=1)" without an interval, "-" without data."""
    if math.isnan(e.value):
        return "-"
    if math.isnan(e.lo):
        return f"{e.value:.3g} (n={e.n[0]})"
    return f"{e.value:.3g} [{e.lo:.3g}, {e.hi:.3g}]"


@style.styled
def _figure(exp, series: list[Series], metric: str, interval: float, profile: str, out: Path) -> list[Path]:
    fig, ax = style.new_figure(6.4, 3.6)
    dashes = ("-", "--", "-.", ":")
    seen: dict[str, int] = {}
    for s in series:
        c = curve(s, metric, interval)
        if c is None:
            continue
        i = seen[s.algo] = seen.get(s.algo, -1) + 1
        colour = style.color(s.algo)
        ax.plot(
            c.steps,
            c.mean,
            color=colour,
            linestyle=dashes[i % 4],
            linewidth=1.4,
            label=f"{s.label} (n={s.n_seeds})",
        )
        style.std_band(ax, c.steps, c.mean, c.std, colour)
    style.steps_axis(ax)
    ax.set_ylabel(metric)
    ax.legend(loc="best", frameon=False, fontsize=7)
    counts = sorted({s.n_seeds for s in series if s.n_seeds})
    seeds = f"{counts[0]}-{counts[-1]} seeds" if len(counts) > 1 else f"{counts[0] if counts else 0} seeds"
    ax.set_title(style.title(f"{exp.name}: {metric}", profile, seeds, "mean ± std over seeds (band)"))
    return style.save(fig, out, metric.replace("/", "_"))


def build(client, exp, profile: str, out_root: Path) -> list[Path]:
    """Every generic figure and table of ``exp`` (a ``mask.experiments.Experiment``) for ``profile``; [] without runs."""
    metrics = metrics_of(exp)
    spec = ExperimentSpec(exp.name, exp.env, metrics, ())
    declare(exp.path)  # its run keys count, also for a file outside studies/
    runs = fetch_runs(client, spec, profile)
    series = [s for s in group_by_label(runs) if s.runs]
    if not series:
        return []
    out = out_root / exp.name
    out.mkdir(parents=True, exist_ok=True)
    interval = test_interval([r for s in series for r in s.runs], metrics[0])
    written: list[Path] = []
    for metric in metrics:
        written += _figure(exp, series, metric, interval, profile, out)
    rows = []
    for s in series:
        for metric in metrics:
            ests = {k: estimate([s.per_seed(metric, k)]) for k in SUMMARY_KINDS}
            rows.append((s.label, metric, ests))
    head = "| series | metric | seeds | final | average over training |"
    md = [
        f"# {exp.name} [profile: {profile}]",
        "",
        exp.description,
        "",
        (
            f"Mean over seeds with a 95% interval ({INTERVAL_METHOD}); final = the last "
            "10% of training steps, average = every evaluation."
        ),
        "",
        numerics_line(r for s in series for r in s.runs),
        "",
        head,
        "|---|---|---|---|---|",
    ]
    tex = ["\\begin{tabular}{llrll}", "series & metric & seeds & final & average \\\\", "\\hline"]
    for label, metric, e in rows:
        md.append(
            f"| {label} | `{metric}` | {e['final'].n[0]} | {fmt_estimate(e['final'])} | {fmt_estimate(e['average'])} |"
        )
        tex.append(
            f"{label} & {metric} & {e['final'].n[0]} & {fmt_estimate(e['final'])} & {fmt_estimate(e['average'])} \\\\".replace(
                "_", "\\_"
            ).replace("%", "\\%")
        )
    tex.append("\\end{tabular}")
    (out / "summary.md").write_text("\n".join(md) + "\n")
    (out / "summary.tex").write_text("\n".join(tex) + "\n")
    with (out / "summary.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["series", "metric", "n_seeds", "summary", "mean", "ci_lo", "ci_hi"])
        for label, metric, e in rows:
            for kind in SUMMARY_KINDS:
                w.writerow(
                    [
                        label,
                        metric,
                        e[kind].n[0],
                        kind,
                        f"{e[kind].value:.6g}",
                        f"{e[kind].lo:.6g}",
                        f"{e[kind].hi:.6g}",
                    ]
                )
    with (out / "curves.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["series", "seed", "step", "metric", "value"])
        for s in series:
            for r in s.runs:
                for metric in metrics:
                    if metric in r.histories:
                        for step, value in zip(*r.histories[metric]):
                            w.writerow([s.label, r.seed, int(step), metric, f"{value:.6g}"])
    return [*written, out / "summary.md", out / "summary.tex", out / "summary.csv", out / "curves.csv"]
