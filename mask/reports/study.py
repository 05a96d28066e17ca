"""The report of an Optuna study: ``reports/study_<name>.md`` and its plots.

Plots: Optuna's optimisation history and parameter importances; the objective against each searched parameter
with every trial's seeds (pruned trials at their last intermediate value); and, when the study records late
training metrics (``late_metrics``, e.g. MACF crashes), the objective against each of them.

Whether the objective separates the trials is decided by a rule fixed before any data: the best trial is
*separated* from another completed trial when its worst seed scored above that trial's best seed; the study
*separates* the trials when the best trial is separated from at least half of the other completed trials.
Otherwise the differences are within the seed spread and the report names no best value. Nor does it name one
when the best trial did not move above the untrained level (``learning``): a comparison of runs that never left
the untrained level is inconclusive, whatever the spread says (``best_verdict``).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mask import config, envs, schema
from mask.reports import aggregate, queries, style


def separation(trials: list[Any], direction: str) -> tuple[bool, str]:
    """(separates, sentence) for the completed trials (each with user attr ``seed_objectives``)."""
    done = [t for t in trials if t.state.name == "COMPLETE" and t.user_attrs.get("seed_objectives")]
    if len(done) < 2:
        return False, "fewer than two completed trials: nothing to separate"
    sign = 1.0 if direction == "maximize" else -1.0
    best = max(done, key=lambda t: sign * t.value)
    worst_of_best = min(sign * v for v in best.user_attrs["seed_objectives"])
    others = [t for t in done if t.number != best.number]
    beaten = sum(1 for t in others if worst_of_best > max(sign * v for v in t.user_attrs["seed_objectives"]))
    ok = beaten >= math.ceil(len(others) / 2)
    close = [
        str(t.number)
        for t in others
        if worst_of_best <= max(sign * v for v in t.user_attrs["seed_objectives"])
    ]
    text = (
        f"the best trial ({best.number}) has every seed above every seed of {beaten} of the {len(others)} "
        "other completed trials"
        + (f" (not of trial(s) {', '.join(close)}: within the seed spread of the best)" if close else "")
    )
    return ok, text + (
        ": the objective separates the trials"
        if ok
        else ": the differences are within the seed spread, so no best value is named"
    )


def first_and_late(trial, metric: str) -> tuple[list[float], float] | None:
    """A trial's first evaluation of ``metric`` per seed (step 0, before any update) and its late value (mean
    over seeds of the last ``aggregate.TRIAL_LATE_FRACTION`` of evaluations); None when its runs logged no ``metric``."""
    run_ids = [r for r in trial.user_attrs.get("run_ids", []) if r]
    curves = [c for c in queries.seed_curves(run_ids, metric) if c] if run_ids else []
    if not curves:
        return None
    return [c[min(c)] for c in curves], aggregate.late_value(curves)


def num(v: float) -> str:
    """A value for the tables: four significant digits, whole numbers from 10,000 on (MACF returns), no
    exponent."""
    return f"{v:.0f}" if abs(v) >= 1e4 else f"{v:.4g}"


@dataclass
class Learning:
    """Whether the trials learned (``learning``)."""

    per_trial: dict[int, tuple[float, float]]  # trial -> (first evaluation, late value), means over its seeds
    lines: list[str]  # the report's lines on it
    moved: set[int] | None  # completed trials that moved above the untrained level; None: level unknown
    level: float | None  # the untrained level; None when no run has an evaluation


def learning(study, trials: list[Any]) -> Learning:
    """Whether the trials learned: per trial with runs, (first evaluation, late value) of the study's metric,
    mean over its seeds; the report's lines on it; the completed trials that moved above the untrained level.
    The untrained level is the mean of every run's first evaluation (step 0, before any update); uniform random
    play (``mask/reports/reference.py``) is shown beside it where it is known. A completed trial *moved above
    the untrained level* when its objective and its late value both exceed it (for a minimised metric: both
    below it)."""
    per_trial: dict[int, tuple[float, float]] = {}
    firsts: list[float] = []
    for t in trials:
        fl = first_and_late(t, study.metric)
        if fl is None:
            continue
        first, late = fl
        firsts += first
        per_trial[t.number] = (sum(first) / len(first), late)
    if not firsts:
        return Learning(per_trial, [], None, None)
    level = sum(firsts) / len(firsts)
    sign = 1.0 if study.direction == "maximize" else -1.0
    done = [t for t in trials if t.state.name == "COMPLETE" and t.number in per_trial]
    above = [t for t in done if sign * (t.value - level) > 0 and sign * (per_trial[t.number][1] - level) > 0]
    rand = envs.facts(study.env).random_play.get(schema.episode_metric(study.metric) or "")
    lines = [
        (
            f"Learning: the untrained level of `{study.metric}` (every run's first evaluation, at step 0 "
            f"before any update, mean over {len(firsts)} runs) is {level:.4g}"
            + (f"; uniform random play scores {rand:.4g}" if rand is not None else "")
            + f". {len(above)} of {len(done)} completed trials moved above it (objective and late value, the "
            f"mean over the last {int(100 * aggregate.TRIAL_LATE_FRACTION)}% of evaluations, both beyond it)."
        ),
        "",
    ]
    return Learning(per_trial, lines, {t.number for t in above}, level)


def best_verdict(separates: bool, best_number: int, moved_above: set[int] | None) -> tuple[bool, str]:
    """(name the best value, why not when it is not named): a best value is named only when the objective
    separates the trials and the best trial moved above the untrained level (unknown level: not held against)."""
    moved = moved_above is None or best_number in moved_above
    if separates and moved:
        return True, ""
    why = []
    if not separates:
        why.append("see the separation above")
    if not moved:
        why.append(
            "the best trial did not move above the untrained level, so the comparison is inconclusive "
            "(runs that never left the untrained level decide nothing)"
        )
    return False, "; ".join(why)


def _level_line(ax, level: float | None) -> None:
    """The untrained level (step-0 evaluation) as a dashed line, in the objective's units."""
    if level is not None:
        ax.axhline(level, color="0.35", lw=0.8, ls="--", label="untrained level (step-0 evaluation)")
        ax.legend(fontsize=6, loc="best")


@style.styled
def _param_plot(study, trials: list[Any], out_dir: Path, level: float | None) -> list[Path]:
    names = list(study.params)
    fig, axes = style.new_figure(max(6.0, 4.0 * len(names)), 3.6, ncols=len(names), squeeze=False)
    for ax, name in zip(axes[0], names):
        for t in trials:
            if name not in t.params:
                continue
            x = t.params[name]
            if t.state.name == "COMPLETE":
                seeds = t.user_attrs.get("seed_objectives", [])
                ax.scatter([x] * len(seeds), seeds, s=10, color=style.color(study.algo), alpha=0.6)
                ax.scatter([x], [t.value], s=40, marker="D", color=style.color(study.algo))
            elif t.state.name == "PRUNED" and t.intermediate_values:
                step = max(t.intermediate_values)
                ax.scatter([x], [t.intermediate_values[step]], s=30, marker="x", color="0.4")
        _level_line(ax, level)
        if study.params[name].get("log"):
            ax.set_xscale("log")
        ax.set_xlabel(name)
        ax.set_ylabel(f"objective\n({study.objective} of {study.metric})", fontsize=7)
    fig.suptitle(
        f"study {study.name}: objective per trial\n(diamond: mean, dots: seeds, x: pruned at its last "
        "intermediate value)",
        fontsize=8,
    )
    return style.save(fig, out_dir, f"study_{study.name}_params")


@style.styled
def _late_plot(
    study, trials: list[Any], out_dir: Path, level: float | None, firsts: dict[str, dict[int, list[float]]]
) -> list[Path]:
    """``firsts``: per late metric, per trial, its seeds' step-0 values (``late_firsts``)."""
    done = [t for t in trials if t.state.name == "COMPLETE"]
    fig, axes = style.new_figure(
        4.2 * len(study.late_metrics), 3.4, ncols=len(study.late_metrics), squeeze=False
    )
    pname = next(iter(study.params))
    values = np.array([t.params.get(pname, np.nan) for t in done], dtype=float)
    for ax, metric in zip(axes[0], study.late_metrics):
        x = np.array([t.user_attrs.get(f"late:{metric}", np.nan) for t in done], dtype=float)
        y = np.array([t.value for t in done], dtype=float)
        sc = ax.scatter(x, y, c=values, cmap=style.SCORE_CMAP, s=30)
        for t, xi, yi in zip(done, x, y):
            ax.annotate(str(t.number), (xi, yi), fontsize=6, xytext=(3, 3), textcoords="offset points")
        ax.set_xlabel(
            f"{metric}, last {int(100 * aggregate.TRIAL_LATE_FRACTION)}% of evaluations (mean over seeds)"
        )
        ax.set_ylabel(f"objective\n({study.objective} of {study.metric})", fontsize=7)
        at0 = [v for t in done for v in firsts[metric].get(t.number, [])]
        if at0:  # where the metric stood at step 0, before any update
            ax.axvline(sum(at0) / len(at0), color="0.35", lw=0.8, ls=":", label=f"{metric} at step 0")
        _level_line(ax, level)
        fig.colorbar(sc, ax=ax, label=pname)
    fig.suptitle(
        f"study {study.name}: objective against late-training metrics,\none point per completed trial",
        fontsize=8,
    )
    return style.save(fig, out_dir, f"study_{study.name}_late")


def _pruner_text(study) -> str:
    if study.pruner is None or study.pruner is False:
        return "none"
    pr = dict(study.pruner) if isinstance(study.pruner, dict) else {}
    return (
        f"MedianPruner(n_startup_trials={int(pr.get('n_startup_trials', 3))}, "
        f"n_warmup_steps={int(pr.get('n_warmup_steps', 0))})"
    )


def write(study, ostudy, outcome, storage: str, imp_note: str, out_dir: Path) -> list[Path]:
    """Write the report and its plots to ``out_dir``; return the files. Sets ``outcome.best_named`` and
    ``outcome.best_why_not`` (whether the report names a best value), so that the CLI's summary agrees."""
    import matplotlib  # pyplot (for Optuna's plots) only here, after choosing the Agg backend

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import optuna
    from optuna.visualization import matplotlib as ovm

    out_dir.mkdir(parents=True, exist_ok=True)
    trials = list(ostudy.get_trials(deepcopy=False))
    rerun_as = outcome.reruns
    paths: list[Path] = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # optuna's matplotlib backend is marked experimental
        plots = [("history", lambda: ovm.plot_optimization_history(ostudy))]
        if outcome.importances:
            plots.append(("importances", lambda: ovm.plot_param_importances(ostudy)))
        for kind, make in plots:
            try:
                ax = make()
            except (ValueError, RuntimeError) as exc:
                imp_note += f"; {kind} plot unavailable: {exc}"
                continue
            fig = ax.figure if hasattr(ax, "figure") else ax.flat[0].figure
            fig.set_size_inches(7, 4.5)
            fig.tight_layout()
            p = out_dir / f"study_{study.name}_{kind}.png"
            fig.savefig(p, dpi=120)
            plt.close(fig)
            paths.append(p)
    learned = learning(study, trials)
    late_firsts = {  # per late metric, per trial with runs: its seeds' step-0 values (read once)
        m: {t.number: fl[0] for t in trials if (fl := first_and_late(t, m)) is not None}
        for m in study.late_metrics
    }
    if any(t.state.name in ("COMPLETE", "PRUNED") for t in trials):
        paths += [p for p in _param_plot(study, trials, out_dir, learned.level) if p.suffix == ".png"]
        if study.late_metrics and any(t.state.name == "COMPLETE" for t in trials):
            paths += [
                p
                for p in _late_plot(study, trials, out_dir, learned.level, late_firsts)
                if p.suffix == ".png"
            ]
    cfg = config.resolve({"env": study.env, "algo": study.algo, **study.fixed, "seed": study.seeds[0]})
    separates, sep_text = separation(trials, study.direction)
    md = out_dir / f"study_{study.name}.md"
    lines = [
        f"# Study `{study.name}`",
        "",
        study.description,
        "",
        f"- file: `{study.path.name}` (profile `{study.profile}`); env `{study.env}`, algo `{study.algo}`",
        (
            f"- budget: {cfg.t_max:,} env steps per run, greedy test every {cfg.test_interval:,} steps over "
            f"{cfg.test_episodes} episodes; {len(study.seeds)} seeds per trial ({study.seeds})"
        ),
        f"- objective: {study.direction} {study.objective} of `{study.metric}` (mean over seeds)",
        (
            f"- Optuna {optuna.__version__}, TPESampler(seed={study.sampler_seed}, "
            f"n_startup_trials={study.n_startup_trials}, multivariate=True) seeded per trial (trial 0: the seed; "
            "trial n: `SeedSequence([seed, n])`, `mask.study.trial_seed`); pruner "
            f"{_pruner_text(study)}; "
            f"storage `{storage}`"
        ),
        "- defaults of the searched parameters in MASK's config: "
        + ", ".join(f"`{k}` = {getattr(cfg, k, '?')}" for k in study.params),
        (
            f"- trials: {outcome.n_complete} complete, {outcome.n_pruned} pruned "
            f"({outcome.steps_saved:,} env steps saved by stopping their seeds), {outcome.n_failed} failed"
            + (
                f", {len(rerun_as)} interrupted (their driver stopped) and run again as another trial"
                if rerun_as
                else ""
            )
        ),
        "",
        f"Separation (rule in `mask/reports/study.py`): {sep_text}.",
        "",
    ]
    per_trial = learned.per_trial
    lines += learned.lines
    name_best, why_not = (
        best_verdict(separates, ostudy.best_trial.number, learned.moved)
        if outcome.best_params is not None
        else (False, "")
    )
    outcome.best_named, outcome.best_why_not = name_best, why_not  # the CLI's summary line says the same
    if outcome.best_params is not None and name_best:
        lines += [
            f"Best value: **{outcome.best_value:.4g}** (trial {ostudy.best_trial.number})",
            "",
            "| parameter | best |",
            "|---|---|",
        ]
        lines += [
            f"| `{k}` | {v:.6g} |" if isinstance(v, float) else f"| `{k}` | {v} |"
            for k, v in outcome.best_params.items()
        ]
        lines.append("")
    elif outcome.best_params is not None:
        lines += [
            (
                f"Highest trial mean: {outcome.best_value:.4g} (trial {ostudy.best_trial.number}), not named "
                f"a best value: {why_not}."
            ),
            "",
        ]
    if outcome.importances:
        lines += ["| parameter | importance |", "|---|---|"]
        lines += [f"| `{k}` | {v:.3f} |" for k, v in outcome.importances.items()]
        lines.append("")
        if len(outcome.importances) == 1:
            lines += ["(One searched parameter: its importance is 1 by construction, not a finding.)", ""]
    if imp_note:
        lines += [imp_note.strip("; "), ""]
    late = [f"first / late {m}" for m in study.late_metrics]
    lines += [
        "| trial | state | value | seeds | "
        + " | ".join([*study.params, *late])
        + f" | first / late {study.metric} |",
        "|---|---|---|---|" + "---|" * (len(study.params) + len(late) + 1),
    ]
    for t in trials:
        val = num(t.value) if t.value is not None else ""
        if t.state.name == "PRUNED" and t.intermediate_values:
            val = f"pruned at {style.steps_label(max(t.intermediate_values))}"
        seeds = ", ".join(num(v) for v in t.user_attrs.get("seed_objectives", []))
        ps = [
            f"{t.params[k]:.4g}" if isinstance(t.params.get(k), float) else str(t.params.get(k, ""))
            for k in study.params
        ]
        ls = []
        for m in study.late_metrics:
            at0 = late_firsts[m].get(t.number)
            first = num(sum(at0) / len(at0)) if at0 else "?"
            ls.append(f"{first} / {num(t.user_attrs[f'late:{m}'])}" if f"late:{m}" in t.user_attrs else "")
        fl = per_trial.get(t.number)
        ls.append(f"{num(fl[0])} / {num(fl[1])}" if fl else "")
        state = t.state.name + (
            f" (interrupted; run again as trial {rerun_as[t.number]})" if t.number in rerun_as else ""
        )
        lines.append(f"| {t.number} | {state} | {val} | {seeds} | " + " | ".join(ps + ls) + " |")
    lines += ["", "Plots: " + ", ".join(f"`{p.name}`" for p in paths), ""]
    md.write_text("\n".join(lines) + "\n")
    paths.append(md)
    return paths
