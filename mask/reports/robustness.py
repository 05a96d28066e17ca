"""Figures and tables of the robustness experiments (``kind = "robustness"``, ``mask/robustness.py``).

Per robustness file and profile with evaluation runs, under ``reports/<profile>/<experiment>/``:

- ``<metric>.png/.pdf`` per declared metric: the metric against the axis (for example the score erasure p),
  one line per series; the point is the mean over the training seeds of each seed's evaluation (``episodes``
  greedy episodes), the bar its 95% Student's t interval over seeds (no bar with one seed);
- ``summary.md`` / ``summary.tex`` / ``summary.csv``: the same numbers per series, value and metric;
- ``evaluations.csv``: every evaluation (series, training seed, value, metric, value), one row each.

The interval is over training seeds only: the episode-to-episode noise of one evaluation is inside each seed's
number. An evaluation made twice (same ``mask.eval_key``) counts once, the latest.
"""

from __future__ import annotations

import csv
import json
import math
from collections import defaultdict
from pathlib import Path

import numpy as np

from mask import schema
from mask.reports import style
from mask.reports.aggregate import INTERVAL_METHOD, estimate
from mask.reports.generic import fmt_estimate
from mask.reports.queries import _search, is_current, numerics_line, profile_filter
from mask.robustness import TAG_EVAL_KEY, TAG_VALUE, RobustnessError, plan, series_algos


def evaluations(
    client, rob, profile: str, used: list[dict[str, str]] | None = None
) -> dict[str, dict[str, dict[str, dict[str, float]]]]:
    """series -> axis value (JSON text) -> training seed -> {metric: value}, from the FINISHED evaluation runs
    of ``rob`` (a ``mask.robustness.Robustness``) at ``profile`` of the current results version; the tags of
    those runs are appended to ``used``."""
    exp = client.get_experiment_by_name(rob.name)
    if exp is None:
        return {}
    try:  # the evaluations of the source runs the source file declares now (not of runs at old defaults)
        declared = {t.eval_key for t in plan(rob, profile)}
    except RobustnessError:  # a profile the source file does not have: every current evaluation
        declared = None
    latest: dict[str, object] = {}
    for run in _search(client, exp.experiment_id, profile_filter(profile)):
        tags = run.data.tags
        if run.info.status != "FINISHED" or not is_current(tags, run.data.params) or TAG_VALUE not in tags:
            continue
        if declared is not None and tags.get(TAG_EVAL_KEY) not in declared:
            continue
        key = tags.get(TAG_EVAL_KEY, run.info.run_id)
        if key not in latest or run.info.start_time > latest[key].info.start_time:
            latest[key] = run
    out: dict = defaultdict(lambda: defaultdict(dict))
    for run in latest.values():
        tags = run.data.tags
        if used is not None:
            used.append(dict(tags))
        out[tags.get(schema.TAG_SERIES, "?")][tags[TAG_VALUE]][tags.get(schema.TAG_SEED, "?")] = {
            m: float(v) for m, v in run.data.metrics.items()
        }
    return {s: dict(v) for s, v in out.items()}


def _axis_label(axis: str) -> str:
    if axis == "erasure_p":
        return "score erasure p at test (probability a score reaches the arbiter)"
    return f"test-time {axis}"


def _x(value_text: str) -> float:
    v = json.loads(value_text)
    if isinstance(v, (int, float)):
        return float(v)
    if isinstance(v, list) and v and all(isinstance(x, (int, float)) for x in v):
        return float(sum(v))  # e.g. Hallway Group corridor lengths: their total
    return math.nan


def _rows(rob, data):
    """(series, value text, metric, Estimate) for every series in declared order, values in axis order."""
    order = [json.dumps(v) for v in rob.values]
    rows = []
    for series in [s for s in rob.from_series if s in data] + sorted(set(data) - set(rob.from_series)):
        for value in [v for v in order if v in data[series]] + sorted(set(data[series]) - set(order)):
            per_seed = data[series][value]
            for metric in rob.metrics:
                samples = np.array([m[metric] for m in per_seed.values() if metric in m])
                rows.append((series, value, metric, estimate([samples]), samples))
    return rows


@style.styled
def _figure(rob, rows, metric: str, profile: str, out: Path) -> list[Path]:
    fig, ax = style.new_figure(6.4, 3.6)
    algos = series_algos(rob.source)
    used: set[str] = set()
    spare = [style.OKABE_ITO[k] for k in ("blue", "bluish_green", "reddish_purple", "orange", "black")]
    dashes = ("-", "--", "-.", ":")
    counts = set()
    series_names = list(dict.fromkeys(r[0] for r in rows))
    for i, series in enumerate(series_names):
        pts = sorted(
            (
                (_x(v), e, smp)
                for s, v, m, e, smp in rows
                if s == series and m == metric and not math.isnan(e.value)
            ),
            key=lambda p: p[0],
        )
        if not pts:
            continue
        xs = np.array([p[0] for p in pts])
        span = float(np.ptp(xs)) if xs.size > 1 else 1.0
        xs = xs + (i - (len(series_names) - 1) / 2) * 0.012 * span  # dodge: the bars of two series stay apart
        ys = np.array([p[1].value for p in pts])
        lo = np.array([p[1].lo for p in pts])
        hi = np.array([p[1].hi for p in pts])
        counts.update(p[1].n[0] for p in pts)
        colour = style.color(algos.get(series, "?"))  # the algorithm's colour; a second series of it: another
        if colour in used:
            colour = next((c for c in spare if c not in used), style.OTHER_COLOR)
        used.add(colour)
        for x, p in zip(xs, pts):  # every training seed's evaluation, beside its series' mean
            ax.scatter(np.full(p[2].size, x), p[2], s=10, color=colour, alpha=0.45, linewidths=0, zorder=3)
        ax.plot(
            xs,
            ys,
            color=colour,
            linestyle=dashes[i % 4],
            marker="o",
            markersize=4,
            linewidth=1.4,
            label=series,
        )
        bar = ~np.isnan(lo)
        if bar.any():
            ax.errorbar(
                xs[bar],
                ys[bar],
                yerr=[ys[bar] - lo[bar], hi[bar] - ys[bar]],
                fmt="none",
                ecolor=colour,
                capsize=3,
                linewidth=1,
            )
    ax.set_xlabel(_axis_label(rob.axis))
    ax.set_ylabel(metric)
    shown = [v for s_, _, m, e, smp in rows if m == metric for v in (e.value, *smp) if not math.isnan(v)]
    clipped = False
    if shown:  # a t interval over 2-3 seeds can be many times the data's range: keep the data readable
        lo_d, hi_d = min(shown), max(shown)
        pad = 0.2 * (hi_d - lo_d or 1.0)
        lows = [e.lo for _, _, m, e, _ in rows if m == metric and not math.isnan(e.lo)]
        highs = [e.hi for _, _, m, e, _ in rows if m == metric and not math.isnan(e.hi)]
        if (lows and min(lows) < lo_d - pad) or (highs and max(highs) > hi_d + pad):
            ax.set_ylim(lo_d - pad, hi_d + pad)
            clipped = True
    ax.legend(loc="best", frameon=False, fontsize=7)
    seeds = ("-".join(str(c) for c in sorted(counts)[:: max(1, len(counts) - 1)]) or "0") + " seeds"
    ax.set_title(
        style.title(
            f"{rob.name}: {metric}",
            profile,
            seeds,
            "line: mean over training seeds, bar: 95% t interval"
            + (" (clipped at the axes)" if clipped else "")
            + ", dots: the seeds",
        )
    )
    return style.save(fig, out, metric.replace("/", "_"))


def build(client, rob, profile: str, out_root: Path) -> list[Path]:
    """Every figure and table of the robustness experiment ``rob`` for ``profile``; [] without evaluations."""
    used: list[dict[str, str]] = []
    data = evaluations(client, rob, profile, used)
    if not data:
        return []
    out = out_root / rob.name
    out.mkdir(parents=True, exist_ok=True)
    rows = _rows(rob, data)
    written: list[Path] = []
    for metric in rob.metrics:
        written += _figure(rob, rows, metric, profile, out)
    md = [
        f"# {rob.name} [profile: {profile}]",
        "",
        rob.description,
        "",
        (
            f"Trained runs of `{rob.source.name}` ({rob.source.path.name}) evaluated greedily at each `{rob.axis}` "
            f"(evaluation seed {rob.eval_seed}, the same episodes at every value). Mean over training seeds with a "
            f"95% interval ({INTERVAL_METHOD})."
        ),
        "",
        numerics_line(used),
        "",
        "| series | " + rob.axis + " | metric | seeds | mean [95% interval] |",
        "|---|---|---|---|---|",
    ]
    tex = ["\\begin{tabular}{lllrl}", f"series & {rob.axis} & metric & seeds & mean \\\\", "\\hline"]
    for series, value, metric, e, _ in rows:
        md.append(f"| {series} | {value} | `{metric}` | {e.n[0]} | {fmt_estimate(e)} |")
        tex.append(
            f"{series} & {value} & {metric} & {e.n[0]} & {fmt_estimate(e)} \\\\".replace("_", "\\_").replace(
                "%", "\\%"
            )
        )
    tex.append("\\end{tabular}")
    (out / "summary.md").write_text("\n".join(md) + "\n")
    (out / "summary.tex").write_text("\n".join(tex) + "\n")
    with (out / "summary.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["series", rob.axis, "metric", "n_seeds", "mean", "ci_lo", "ci_hi"])
        for series, value, metric, e, _ in rows:
            w.writerow([series, value, metric, e.n[0], f"{e.value:.6g}", f"{e.lo:.6g}", f"{e.hi:.6g}"])
    with (out / "evaluations.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["series", "seed", rob.axis, "metric", "value"])
        for series in sorted(data):
            for value in sorted(data[series]):
                for seed in sorted(data[series][value]):
                    for metric, v in sorted(data[series][value][seed].items()):
                        w.writerow([series, seed, value, metric, f"{v:.6g}"])
    return [*written, out / "summary.md", out / "summary.tex", out / "summary.csv", out / "evaluations.csv"]
