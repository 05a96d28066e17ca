"""The component ladders (``studies/ablation_mask_components.toml`` on Hallway Group,
``studies/ablation_mask_components_macf.toml`` on MACF): series that walk from MASIA to MASK one change at a
time, so that the change that costs MASK the optimum (if one does) shows as a rung.

Per ladder file with finished runs of the profile, ``<experiment>.md`` and a figure ``<experiment>.png`` / ``.pdf``:
the rungs in the order the file declares its series (a series without finished runs is listed as not run yet,
with its declared seed count), per seed and per series the numbers the verdict rule reads, and per rung a
verdict against the rung above it and against the series "MASK as it was (...)", once both have at least
``MIN_SEEDS`` (3) finished seeds (or every seed they declare, if fewer).

The verdict rule is the one written in the Hallway Group file's header before any run:

- Hallway Group: "better" when more seeds first reach a test group-win >= ``THRESHOLD`` AND the mean over
  training is not lower; "worse" when fewer seeds reach it AND the mean over training is lower; else "no
  separation". Series of 3 and 5 seeds are compared, so "more seeds" is read as a larger fraction of the seeds
  run (with equal seed counts: more seeds).
- MACF: "better" when the test return averaged over training is higher AND the final crashes are not higher;
  "worse" when the return is lower AND the final crashes are higher; else "no separation".

Per seed, "final" and "mean over training" are ``aggregate.summarize``'s "final" (the evaluations in the last
10% of the run's steps) and "average" (every evaluation); per series they are averaged over its seeds. With 3-5
seeds this is a count rule: it says which way the seeds lean, not that a difference is significant.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from matplotlib.lines import Line2D
from mlflow.entities import RunStatus

from mask import experiments, schema, tomlfile
from mask.reports import style
from mask.reports.ablation import THRESHOLD, first_reach
from mask.reports.aggregate import Series, curve, summarize, test_interval
from mask.reports.queries import RunRecord, history, numerics_line, profile_runs

LADDER_FILES = ("ablation_mask_components.toml", "ablation_mask_components_macf.toml")
REFERENCE_PREFIX = (
    "MASK as it was"  # the series every rung is also compared with (the defaults before the fixes)
)
ENV_LABELS = {"hallway_group": "Hallway Group", "macf": "MACF"}
METRICS = {
    "hallway_group": (schema.M_TEST_WIN_GROUP,),
    "macf": (schema.M_TEST_RETURN, schema.M_TEST_CRASHES),
}
PANEL_COLUMNS = 3  # small multiples per row on Hallway Group (MACF: one column per series, a row per metric)

BETTER, WORSE, NO_SEPARATION = "better", "worse", "no separation"
MISSING = "no comparison (missing runs)"
# A verdict needs at least this many finished seeds on each side (the "at least 3 seeds per series";
# outcomes on Hallway Group are bimodal, so one or two seeds say nothing about a count rule)
MIN_SEEDS = 3
TOO_FEW = f"no verdict yet (fewer than {MIN_SEEDS} finished seeds)"
SUPPORTED = "supported as a new default"
NOT_SUPPORTED = "not supported"


# ---- data --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SeedResult:
    """One finished run of a rung: the numbers the rule reads (crashes: MACF only, None when not logged)."""

    seed: str
    last_step: int
    first_reach: int | None
    final: float
    average: float
    final_crashes: float | None = None


@dataclass
class Rung:
    """One declared series of a ladder and its finished runs (``records`` keep the histories for the figure)."""

    label: str
    algo: str
    declared_seeds: tuple[int, ...]
    seeds: list[SeedResult] = field(default_factory=list)
    records: list[RunRecord] = field(default_factory=list)
    unfinished: list[tuple[str, str]] = field(default_factory=list)  # (seed, status) of runs left out

    @property
    def n(self) -> int:
        return len(self.seeds)

    @property
    def reached(self) -> int:
        return sum(1 for s in self.seeds if s.first_reach is not None)

    @property
    def mean_final(self) -> float:
        return float(np.mean([s.final for s in self.seeds])) if self.seeds else math.nan

    @property
    def mean_average(self) -> float:
        return float(np.mean([s.average for s in self.seeds])) if self.seeds else math.nan

    @property
    def mean_final_crashes(self) -> float | None:
        crashes = [s.final_crashes for s in self.seeds]
        if not crashes or any(c is None for c in crashes):
            return None
        return float(np.mean(crashes))


def seed_result(
    seed: str, histories: dict[str, tuple[np.ndarray, np.ndarray]], env: str
) -> SeedResult | None:
    """The per-seed numbers of one run from its metric histories; None when it logged no main metric."""
    main = METRICS.get(env, (schema.M_TEST_RETURN,))[0]
    if main not in histories or not histories[main][0].size:
        return None
    steps, values = histories[main]
    crashes = None
    if env == "macf" and schema.M_TEST_CRASHES in histories and histories[schema.M_TEST_CRASHES][0].size:
        crashes = summarize(*histories[schema.M_TEST_CRASHES], "final")
    return SeedResult(
        seed=seed,
        last_step=int(steps[-1]),
        first_reach=first_reach(steps, values) if env == "hallway_group" else None,
        final=summarize(steps, values, "final"),
        average=summarize(steps, values, "average"),
        final_crashes=crashes,
    )


def _seed_order(seed: str) -> tuple[int, str]:
    return (int(seed), "") if seed.lstrip("-").isdigit() else (0, seed)


def declared_rungs(exp: experiments.Experiment, profile: str) -> list[Rung]:
    """The file's series in its order, each with the seeds it declares under ``profile`` (the series' own
    ``seeds``, else the profile's, else the file's)."""
    prof_seeds = exp.profiles.get(profile, {}).get("seeds")
    default = (
        experiments.int_list(prof_seeds, f"{exp.path} [profiles.{profile}]") if prof_seeds else exp.seeds
    )
    rungs = []
    for i, raw in enumerate(exp.series):
        for entry in experiments.series_variants(raw, f"{exp.path}: series[{i}]"):
            seeds = entry.get("seeds")
            seeds = experiments.int_list(seeds, entry["label"]) if seeds is not None else default
            rungs.append(Rung(entry["label"].strip(), str(entry["algo"]), tuple(seeds)))
    return rungs


def fetch(
    client, exp: experiments.Experiment, profile: str, current_only: bool = True
) -> tuple[list[Rung], list[str]]:
    """The declared rungs filled with the experiment's runs of ``profile`` (``queries.profile_runs``: of the
    current results version unless ``current_only`` is false); finished runs make the numbers, the others are
    named. Also returns the labels of runs outside the declared series."""
    rungs = declared_rungs(exp, profile)
    runs = profile_runs(client, exp.name, profile, current_only)
    by_label = {r.label: r for r in rungs}
    extra: set[str] = set()
    finished = RunStatus.to_string(RunStatus.FINISHED)
    metrics = METRICS.get(exp.env, (schema.M_TEST_RETURN,))
    for run in runs:
        tags = dict(run.data.tags)
        label = tags.get(schema.TAG_SERIES, tags.get(schema.TAG_ALGO, "?"))
        seed = tags.get(schema.TAG_SEED, "?")
        rung = by_label.get(label)
        if rung is None:
            extra.add(label)
            continue
        if run.info.status != finished:
            rung.unfinished.append((seed, run.info.status))
            continue
        histories = {m: history(client, run.info.run_id, m) for m in metrics if m in run.data.metrics}
        result = seed_result(seed, histories, exp.env)
        if result is None:
            rung.unfinished.append((seed, f"{run.info.status}, no {metrics[0]}"))
            continue
        rung.seeds.append(result)
        rung.records.append(
            RunRecord(run.info.run_id, run.info.run_name or "", run.info.status, tags, histories)
        )
    for rung in rungs:
        rung.seeds.sort(key=lambda s: _seed_order(s.seed))
        rung.records.sort(key=lambda r: _seed_order(r.seed))
        rung.unfinished.sort(key=lambda u: _seed_order(u[0]))
    return rungs, sorted(extra)


# ---- the rule ----------------------------------------------------------------------------------------


def _too_few(rung: Rung) -> bool:
    """Fewer finished seeds than a verdict needs: ``MIN_SEEDS``, or every declared seed if it declares fewer."""
    return rung.n < min(MIN_SEEDS, len(rung.declared_seeds))


def compare(before: Rung | None, after: Rung, env: str) -> str:
    """The verdict on ``after`` against ``before`` by the file's rule (module docstring); none while either
    rung has fewer finished seeds than ``MIN_SEEDS``."""
    if before is None or not before.n or not after.n:
        return MISSING
    if _too_few(before) or _too_few(after):
        return TOO_FEW
    if env == "hallway_group":
        share_before, share_after = before.reached / before.n, after.reached / after.n
        if share_after > share_before and after.mean_average >= before.mean_average:
            return BETTER
        if share_after < share_before and after.mean_average < before.mean_average:
            return WORSE
        return NO_SEPARATION
    crashes_before, crashes_after = before.mean_final_crashes, after.mean_final_crashes
    known = crashes_before is not None and crashes_after is not None
    if after.mean_average > before.mean_average and (not known or crashes_after <= crashes_before):
        return BETTER
    if after.mean_average < before.mean_average and (not known or crashes_after > crashes_before):
        return WORSE
    return NO_SEPARATION


def against_reference(reference: Rung | None, rung: Rung, env: str) -> str:
    """Whether ``rung`` is supported as a new default of MASK: the same rule against "MASK as it was"."""
    if rung is reference:
        return "(the reference)"
    verdict = compare(reference, rung, env)
    if verdict in (MISSING, TOO_FEW):
        return verdict
    return SUPPORTED if verdict == BETTER else f"{NOT_SUPPORTED} ({verdict})"


def reference_of(rungs: Sequence[Rung]) -> Rung | None:
    return next((r for r in rungs if r.label.startswith(REFERENCE_PREFIX)), None)


# ---- the report --------------------------------------------------------------------------------------


def _fmt(value: float | None, env: str, crashes: bool = False) -> str:
    if value is None or math.isnan(value):
        return "-"
    if crashes:
        return f"{value:.1f}"
    return f"{value:.2f}" if env == "hallway_group" else f"{value:.0f}"


def _unfinished_text(rung: Rung) -> str:
    """'seed 4 RUNNING, seed 5 RUNNING': the runs of the rung left out of its numbers."""
    return ", ".join(f"seed {s} {status}" for s, status in rung.unfinished)


def _seeds_text(rung: Rung) -> str:
    text = f"{rung.n} of {len(rung.declared_seeds)}"
    return text + (f" ({_unfinished_text(rung)})" if rung.unfinished else "")


def _rule_text(env: str) -> list[str]:
    if env == "hallway_group":
        return [
            (
                f'Rule (declared in the file before the runs), each rung against the one above it: "better" when more '
                f"seeds first reach a test group-win >= {THRESHOLD} AND the mean over training is not lower; "
                f'"worse" when fewer seeds reach {THRESHOLD} AND the mean over training is lower; else "no '
                'separation". Series of 3 and 5 seeds meet, so "more seeds" compares the fraction of the '
                "finished seeds that reached the threshold (with equal seed counts: the count)."
            ),
        ]
    return [
        (
            "Rule (the Hallway Group ladder's, on MACF's metrics), each rung against the one above it: \"better\" "
            "when the test return averaged over training is higher AND the final crashes per episode are not "
            'higher; "worse" when the return is lower AND the final crashes are higher; else "no separation". '
            "Where a series logged no crashes the return decides alone."
        ),
    ]


def _file_label(exp: experiments.Experiment) -> str:
    """``studies/<file>`` for a declared file, else the path as it is."""
    return (
        f"studies/{exp.path.name}" if exp.path.parent == tomlfile.studies_dir().resolve() else str(exp.path)
    )


def markdown(exp: experiments.Experiment, rungs: list[Rung], extra: list[str], profile: str) -> str:
    env = exp.env
    reference = reference_of(rungs)
    ref_label = reference.label if reference else None
    hg = env == "hallway_group"
    env_label = ENV_LABELS.get(env, env)
    lines = [
        f"# Component ladder, {env_label} [profile: {profile}]",
        "",
        f"{exp.description.rstrip('.')}. Declared in `{_file_label(exp)}`; the rungs are its series in the file's order.",
        "",
        *_rule_text(env),
        "",
        (
            f'Against "{ref_label}": a series is "{SUPPORTED}" when the same rule calls it better than '
            f'{ref_label}, else "{NOT_SUPPORTED}" (with the rule\'s verdict).'
            if ref_label
            else f'The file declares no series "{REFERENCE_PREFIX} (...)": no comparison with the defaults.'
        ),
        "",
        (
            f"With {_seed_span(rungs)} seeds per series this is a count rule, not a significance test: it says which "
            "way the seeds lean. Final = mean of a seed's evaluations in the last 10% of its steps; mean over "
            "training = mean of all its evaluations; per series, the mean over its finished seeds. Only finished "
            "runs count; unfinished ones are named beside their series. A verdict waits until both rungs have "
            f"at least {MIN_SEEDS} finished seeds (or every seed they declare, if fewer)."
        ),
        "",
        numerics_line(r for rung in rungs for r in rung.records),
        "",
        "## Rungs",
        "",
    ]
    if hg:
        head = (
            f"| # | series | seeds finished / declared | seeds reaching {THRESHOLD} | mean of finals | "
            "mean over training | against the rung above |"
        )
    else:
        head = (
            "| # | series | seeds finished / declared | mean of final returns | mean return over training | "
            "mean of final crashes | against the rung above |"
        )
    if ref_label:
        head += f" against {ref_label} |"
    lines += [head, "|" + "---|" * (head.count("|") - 1)]
    for i, rung in enumerate(rungs):
        if not rung.n:
            status = f"not run yet ({len(rung.declared_seeds)} seeds declared)"
            if rung.unfinished:
                status += f"; {_unfinished_text(rung)}"
            cells = [str(i + 1), rung.label, status, "", "", ""]
        elif hg:
            cells = [
                str(i + 1),
                rung.label,
                _seeds_text(rung),
                f"{rung.reached} of {rung.n}",
                _fmt(rung.mean_final, env),
                _fmt(rung.mean_average, env),
            ]
        else:
            cells = [
                str(i + 1),
                rung.label,
                _seeds_text(rung),
                _fmt(rung.mean_final, env),
                _fmt(rung.mean_average, env),
                _fmt(rung.mean_final_crashes, env, crashes=True),
            ]
        cells.append("(first rung)" if i == 0 else compare(rungs[i - 1], rung, env))
        if ref_label:
            cells.append(against_reference(reference, rung, env))
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "## Per seed", ""]
    if hg:
        lines += [
            f"| series | seed | first step with test group-win >= {THRESHOLD} | final | mean over training | last step |",
            "|---|---|---|---|---|---|",
        ]
    else:
        lines += [
            "| series | seed | final return | mean return over training | final crashes | last step |",
            "|---|---|---|---|---|---|",
        ]
    for rung in rungs:
        for s in rung.seeds:
            if hg:
                reach = style.steps_label(s.first_reach) if s.first_reach is not None else "never"
                cells = [rung.label, s.seed, reach, _fmt(s.final, env), _fmt(s.average, env)]
            else:
                cells = [
                    rung.label,
                    s.seed,
                    _fmt(s.final, env),
                    _fmt(s.average, env),
                    _fmt(s.final_crashes, env, crashes=True),
                ]
            lines.append("| " + " | ".join([*cells, style.steps_label(s.last_step)]) + " |")
    not_run = [r for r in rungs if not r.n]
    if not_run:
        lines += [
            "",
            "Not run yet: "
            + "; ".join(f"{r.label} ({len(r.declared_seeds)} seeds declared)" for r in not_run)
            + f". Make them with `mask reproduce --profile {profile} {_file_label(exp)}`.",
        ]
    if extra:
        lines += ["", "Runs outside the declared series (not in the ladder): " + ", ".join(extra) + "."]
    return "\n".join(lines) + "\n"


def _seed_span(rungs: Sequence[Rung]) -> str:
    counts = sorted({len(r.declared_seeds) for r in rungs})
    return str(counts[0]) if len(counts) == 1 else f"{counts[0]}-{counts[-1]}"


# ---- the figure --------------------------------------------------------------------------------------


def _panel(ax, rung: Rung, metric: str, interval: float) -> None:
    colour = style.color(rung.algo)
    drawn = [r for r in rung.records if metric in r.histories]
    for rec in drawn:
        ax.plot(*rec.histories[metric], color=colour, linewidth=0.7, alpha=0.55)
    c = curve(Series(None, drawn), metric, interval) if drawn else None
    if c is not None:
        ax.plot(c.steps, c.mean, color=colour, linewidth=2.0)
    else:
        why = f"{len(rung.declared_seeds)} seeds declared" if not rung.n else f"no {metric} logged"
        ax.text(0.5, 0.5, why, ha="center", va="center", transform=ax.transAxes, color="0.35", fontsize=8)


def _panel_title(i: int, rung: Rung, env: str) -> str:
    head = f"{i + 1}. {rung.label}"
    if not rung.n:
        return f"{head}\nnot run yet"
    seeds = f"{rung.n} of {len(rung.declared_seeds)} seeds"
    return (
        f"{head}\n{seeds}, {rung.reached} reach {THRESHOLD}" if env == "hallway_group" else f"{head}\n{seeds}"
    )


@style.styled
def figure(exp: experiments.Experiment, rungs: list[Rung], profile: str, out_dir: Path) -> list[Path]:
    """Small multiples: one panel per rung (shared axes), each seed thin, the mean over seeds thick."""
    env = exp.env
    metrics = METRICS.get(env, (schema.M_TEST_RETURN,))
    records = [r for rung in rungs for r in rung.records]
    interval = test_interval(records, metrics[0])
    if env == "hallway_group":
        ncols = min(PANEL_COLUMNS, len(rungs))
        nrows = math.ceil(len(rungs) / ncols)
        fig, axes = style.new_figure(
            3.1 * ncols, 2.3 * nrows + 0.7, nrows=nrows, ncols=ncols, sharex=True, sharey=True, squeeze=False
        )
        cells = [(axes.flat[i], rung, metrics[0], i) for i, rung in enumerate(rungs)]
        for ax in list(axes.flat)[len(rungs) :]:
            ax.set_visible(False)
        for row in range(nrows):
            axes[row, 0].set_ylabel("test group-win (0-2)")
    else:
        ncols, nrows = len(rungs), len(metrics)
        fig, axes = style.new_figure(
            2.9 * ncols, 2.3 * nrows + 0.7, nrows=nrows, ncols=ncols, sharex=True, sharey="row", squeeze=False
        )
        cells = [(axes[j, i], rung, m, i) for i, rung in enumerate(rungs) for j, m in enumerate(metrics)]
        axes[0, 0].set_ylabel("test return")
        if len(metrics) > 1:
            axes[1, 0].set_ylabel("test crashes per episode")
    for ax, rung, metric, i in cells:
        _panel(ax, rung, metric, interval)
        if metric == metrics[0]:
            ax.set_title(_panel_title(i, rung, env), fontsize=8, loc="left")
        if env == "hallway_group":
            ax.axhline(THRESHOLD, color="0.4", linestyle=":", linewidth=1)
    for ax in axes[-1]:
        if ax.get_visible():
            style.steps_axis(ax)
    if (
        env == "hallway_group" and len(rungs) % ncols
    ):  # a short last row: the panels above its gaps get x labels
        for ax in axes.flat[len(rungs) - ncols : len(rungs)]:
            style.steps_axis(ax)
            ax.xaxis.set_tick_params(labelbottom=True)
    handles = [
        Line2D([], [], color="0.3", linewidth=0.7, alpha=0.55, label="one seed"),
        Line2D([], [], color="0.3", linewidth=2.0, label="mean over seeds"),
    ]
    if env == "hallway_group":
        handles.append(
            Line2D([], [], color="0.4", linestyle=":", linewidth=1, label=f"threshold {THRESHOLD}")
        )
    fig.legend(handles=handles, loc="outside lower center", ncols=len(handles), frameon=False)
    fig.suptitle(
        style.title(
            f"Component ladder, {ENV_LABELS.get(env, env)}: one panel per series, in the file's order",
            profile,
            f"{_seed_span(rungs)} seeds declared",
        )
    )
    return style.save(fig, out_dir, exp.name)


# ---- entry point -------------------------------------------------------------------------------------


def write(
    client, profile: str, out_dir: Path, current_only: bool = True, files: Sequence[str] = LADDER_FILES
) -> list[Path]:
    """The report and figure of every ladder file with finished runs of ``profile``; returns the files."""
    written: list[Path] = []
    for file in files:
        exp = experiments.load_experiment(file)
        rungs, extra = fetch(client, exp, profile, current_only)
        if not any(r.n for r in rungs):
            continue
        out_dir.mkdir(parents=True, exist_ok=True)
        written += figure(exp, rungs, profile, out_dir)
        path = out_dir / f"{exp.name}.md"
        path.write_text(markdown(exp, rungs, extra, profile))
        written.append(path)
    return written
