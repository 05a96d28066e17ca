"""Optuna studies over Ray: each trial's seeds run as Ray tasks (through ``mask.sweep``), MLflow keeps the
study as one parent run with one child run per trial and seed.

A study file (``studies/study_lambda_repr.toml``)::

    study = "lambda_repr"                  # Optuna study name (and MLflow experiment "study_lambda_repr")
    env = "hallway_group"
    algo = "mask"
    seeds = [1, 2]                         # every trial runs all of them, in parallel
    n_trials = 12
    metric = "test/win_group_mean"         # read from the runs' MLflow metric history
    direction = "maximize"
    objective = "mean_over_training"       # or "final": the statistic of each seed's curve, then mean over seeds
    sampler_seed = 7                       # TPESampler(seed=...)
    n_startup_trials = 4                   # random trials before TPE
    [pruner]                               # MedianPruner on the intermediate values (optional)
    n_startup_trials = 3
    n_warmup_steps = 0
    [fixed]                                # config overrides of every trial (budget, K, risk, ...)
    k = 4
    [params.lambda_repr]                   # the search space: float/int (low, high, log, step) or categorical
    low = 1e-3
    high = 10.0
    log = true

Intermediate values: once a trial's seeds are done, the seed-mean curve's running mean (the objective so
far) is reported at each evaluation step, and the trial is pruned if the pruner says so.

Storage: ``$MASK_OPTUNA_STORAGE``, else the file's ``storage``, else ``sqlite:///<runs_dir>/optuna/optuna.db``
(an RDB URL such as PostgreSQL for a cluster). Running the same command again resumes the study
(``load_if_exists``): finished trials count towards ``n_trials``; a trial left RUNNING by a killed driver is
marked FAIL and its parameters are enqueued again, so its runs resume from their checkpoints.

At the end: best parameters, parameter importances, and Optuna's optimisation-history and importance plots
under ``reports/`` (``study_<name>_history.png``, ``study_<name>_importances.png``, ``study_<name>.md``).
"""

from __future__ import annotations

import json
import math
import os
import re
import sys
import tomllib
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mask import schema, sweep, tracking

TOP_KEYS = {"study", "description", "experiment", "env", "algo", "seeds", "n_trials", "metric", "direction",
            "objective", "sampler_seed", "n_startup_trials", "pruner", "fixed", "params", "storage"}
OBJECTIVES = ("mean_over_training", "final")
PARAM_KEYS = {"type", "low", "high", "log", "step", "choices"}


class StudyError(ValueError):
    """A bad study file: the message names the file and the offending entry."""


@dataclass
class StudySpec:
    name: str
    path: Path
    experiment: str
    env: str
    algo: str
    seeds: list[int]
    n_trials: int
    metric: str
    direction: str
    objective: str
    sampler_seed: int
    n_startup_trials: int
    pruner: dict[str, Any] | None
    fixed: dict[str, Any]
    params: dict[str, dict[str, Any]]
    storage: str | None = None
    description: str = ""


def load_study(path: str | os.PathLike) -> StudySpec:
    from mask import config

    try:
        p = sweep.find_file(path)
    except sweep.ExperimentError as exc:
        raise StudyError(str(exc).replace("experiment file", "study file")) from None
    try:
        with open(p, "rb") as fh:
            d = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise StudyError(f"{p}: not valid TOML: {exc}") from None
    unknown = set(d) - TOP_KEYS
    if unknown:
        raise StudyError(f"{p}: unknown key(s) {sorted(unknown)}; allowed: {sorted(TOP_KEYS)}")
    for key in ("study", "env", "algo", "seeds", "params", "metric"):
        if key not in d:
            raise StudyError(f"{p}: missing required key '{key}'")
    name = str(d["study"]).strip()
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
        raise StudyError(f"{p}: 'study' must be a simple name (letters, digits, _ . -), got {name!r}")
    seeds = sweep._int_list(d["seeds"], str(p))
    direction = d.get("direction", "maximize")
    if direction not in ("maximize", "minimize"):
        raise StudyError(f"{p}: 'direction' must be maximize or minimize, got {direction!r}")
    objective = d.get("objective", "mean_over_training")
    if objective not in OBJECTIVES:
        raise StudyError(f"{p}: 'objective' must be one of {OBJECTIVES}, got {objective!r}")
    n_trials = d.get("n_trials", 10)
    if not isinstance(n_trials, int) or n_trials < 1:
        raise StudyError(f"{p}: 'n_trials' must be a positive integer, got {n_trials!r}")
    metric = str(d["metric"])
    if not metric.startswith(schema.TEST_PREFIX):
        raise StudyError(f"{p}: 'metric' must be a test metric ({schema.TEST_PREFIX}...), got {metric!r}")
    params = d["params"]
    if not isinstance(params, dict) or not params:
        raise StudyError(f"{p}: 'params' must have at least one [params.<config key>] table")
    for key, spec in params.items():
        where = f"{p}: [params.{key}]"
        if not isinstance(spec, dict):
            raise StudyError(f"{where} must be a table")
        bad = set(spec) - PARAM_KEYS
        if bad:
            raise StudyError(f"{where}: unknown field(s) {sorted(bad)}; allowed: {sorted(PARAM_KEYS)}")
        if "choices" in spec:
            if not isinstance(spec["choices"], list) or not spec["choices"]:
                raise StudyError(f"{where}: 'choices' must be a non-empty list")
        elif not ("low" in spec and "high" in spec) or not spec["low"] < spec["high"]:
            raise StudyError(f"{where}: needs low < high (or choices)")
        elif spec.get("log") and spec["low"] <= 0:
            raise StudyError(f"{where}: a log-scale range needs low > 0")
    fixed = sweep._flatten(d.get("fixed", {}))
    pruner = d.get("pruner")
    study = StudySpec(
        name=name, path=p, experiment=str(d.get("experiment", f"study_{name}")), env=str(d["env"]),
        algo=str(d["algo"]), seeds=seeds, n_trials=n_trials, metric=metric, direction=direction,
        objective=objective, sampler_seed=int(d.get("sampler_seed", 0)),
        n_startup_trials=int(d.get("n_startup_trials", 5)), pruner=pruner, fixed=fixed, params=params,
        storage=d.get("storage"), description=str(d.get("description", "")),
    )
    # Validate the whole space now: the bounds of every parameter must resolve to a valid config.
    for corner in ("low", "high"):
        values = {k: (s["choices"][0] if "choices" in s else s[corner]) for k, s in params.items()}
        try:
            config.resolve(trial_overrides(study, values, seeds[0]))
        except config.ConfigError as exc:
            raise StudyError(f"{p}: the search space at its '{corner}' corner {values} is not a valid run: {exc}") \
                from None
    return study


def trial_overrides(study: StudySpec, values: dict[str, Any], seed: int) -> dict[str, Any]:
    return {"env": study.env, "algo": study.algo, **study.fixed, **values, "seed": seed}


def storage_url(study: StudySpec) -> str:
    env = os.environ.get("MASK_OPTUNA_STORAGE", "").strip()
    if env:
        return env
    if study.storage:
        return str(study.storage)
    d = tracking.runs_dir() / "optuna"
    d.mkdir(parents=True, exist_ok=True)
    return f"sqlite:///{(d / 'optuna.db').as_posix()}"


def _redact(url: str) -> str:
    return re.sub(r"//([^:/@]+):[^@]*@", r"//\1:***@", url)


def suggest(trial, params: dict[str, dict[str, Any]]) -> dict[str, Any]:
    out = {}
    for key, s in params.items():
        if "choices" in s:
            out[key] = trial.suggest_categorical(key, s["choices"])
        elif s.get("type") == "int" or (isinstance(s["low"], int) and isinstance(s["high"], int)
                                        and s.get("type") != "float"):
            out[key] = trial.suggest_int(key, int(s["low"]), int(s["high"]), step=int(s.get("step", 1)),
                                         log=bool(s.get("log", False)))
        else:
            out[key] = trial.suggest_float(key, float(s["low"]), float(s["high"]), step=s.get("step"),
                                           log=bool(s.get("log", False)))
    return out


# ---- objective --------------------------------------------------------------------------------------------


def seed_curves(run_ids: list[str], metric: str) -> list[dict[int, float]]:
    """Per run: {t_env: value} of ``metric`` (the last value at each step)."""
    curves = []
    for rid in run_ids:
        curves.append({int(m.step): float(m.value) for m in tracking.metric_history(rid, metric)})
    return curves


def mean_curve(curves: list[dict[int, float]]) -> list[tuple[int, float]]:
    """The mean over seeds at every evaluation step that all seeds have."""
    if not curves:
        return []
    steps = sorted(set.intersection(*(set(c) for c in curves)))
    return [(s, sum(c[s] for c in curves) / len(curves)) for s in steps]


def objective_value(curves: list[dict[int, float]], objective: str) -> float:
    """Per seed the statistic of its curve (mean over its evaluations, or the final one), then the mean over
    seeds (with equal evaluation grids this is the mean of the seed-mean curve: Figure 4's statistic)."""
    stats = []
    for c in curves:
        if not c:
            return math.nan
        vals = [c[s] for s in sorted(c)]
        stats.append(sum(vals) / len(vals) if objective == "mean_over_training" else vals[-1])
    return sum(stats) / len(stats) if stats else math.nan


# ---- MLflow parent run ------------------------------------------------------------------------------------


def parent_run(study: StudySpec, exp_id: str, storage: str) -> str:
    import optuna

    flt = (f"tags.`{schema.TAG_ROLE}` = 'study_parent' and "
           f"tags.`{schema.TAG_STUDY}` = {tracking._q(study.name)}")
    runs = tracking.search_runs(exp_id, flt, max_results=1)
    tags = {
        schema.TAG_STUDY: study.name, schema.TAG_ROLE: "study_parent", schema.TAG_EXPERIMENT: study.experiment,
        schema.TAG_ENV: study.env, schema.TAG_ALGO: study.algo,
        schema.TAG_VERSIONS_PREFIX + "optuna": optuna.__version__,
        "mask.optuna.storage": _redact(storage), "mask.study_file": str(study.path),
    }
    if runs:
        rid = runs[0].info.run_id
        tracking.retry(tracking.client().update_run, rid, status="RUNNING")
        tracking.set_tags(rid, tags)
        return rid
    rid = tracking.create_run(exp_id, f"study {study.name}", tags)
    tracking.log_params(rid, {
        "study.metric": study.metric, "study.direction": study.direction, "study.objective": study.objective,
        "study.n_trials": study.n_trials, "study.seeds": json.dumps(study.seeds),
        "study.sampler": f"TPESampler(seed={study.sampler_seed}, n_startup_trials={study.n_startup_trials}, "
                         "multivariate=True)",
        "study.pruner": json.dumps(study.pruner) if study.pruner is not None else "none",
        "study.space": json.dumps(study.params, sort_keys=True), "study.fixed": json.dumps(study.fixed, sort_keys=True),
    })
    return rid


# ---- the study --------------------------------------------------------------------------------------------


@dataclass
class StudyOutcome:
    name: str
    n_complete: int
    n_pruned: int
    n_failed: int
    best_params: dict[str, Any] | None
    best_value: float | None
    importances: dict[str, float] = field(default_factory=dict)
    reports: list[Path] = field(default_factory=list)
    parent_run_id: str | None = None
    new_trials: int = 0


class _TrialFailed(Exception):
    pass


def _make_study(study: StudySpec, storage: str):
    import optuna

    sampler = optuna.samplers.TPESampler(seed=study.sampler_seed, n_startup_trials=study.n_startup_trials,
                                         multivariate=True)
    if study.pruner is None or study.pruner is False:
        pruner = optuna.pruners.NopPruner()
    else:
        pr = dict(study.pruner) if isinstance(study.pruner, dict) else {}
        pruner = optuna.pruners.MedianPruner(n_startup_trials=int(pr.get("n_startup_trials", 3)),
                                             n_warmup_steps=int(pr.get("n_warmup_steps", 0)))
    return optuna.create_study(study_name=study.name, storage=storage, sampler=sampler, pruner=pruner,
                               direction=study.direction, load_if_exists=True)


def _recover_stale(ostudy) -> int:
    """Trials left RUNNING (or WAITING) by a driver that died: fail them and enqueue their parameters again
    (the runs of those parameters resume from their checkpoints). Returns how many."""
    from optuna.trial import TrialState

    n = 0
    for t in ostudy.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        ostudy._storage.set_trial_user_attr(t._trial_id, "stale", True)
        ostudy._storage.set_trial_state_values(t._trial_id, state=TrialState.FAIL)
        if t.params:
            ostudy.enqueue_trial(dict(t.params))
        n += 1
    return n


def _counted(ostudy) -> int:
    from optuna.trial import TrialState

    return sum(1 for t in ostudy.get_trials(deepcopy=False, states=(TrialState.COMPLETE, TrialState.PRUNED,
                                                                     TrialState.FAIL))
               if not t.user_attrs.get("stale"))


def optimize(study: StudySpec, *, address: str | None = None, max_retries: int = sweep.DEFAULT_MAX_RETRIES,
             n_trials: int | None = None, num_cpus: int | None = None, out=None) -> StudyOutcome:
    import optuna
    from optuna.trial import TrialState

    from mask import config

    out = out or sys.stdout
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    storage = storage_url(study)
    ostudy = _make_study(study, storage)
    ostudy.set_user_attr("optuna_version", optuna.__version__)
    ostudy.set_user_attr("study_file", str(study.path))
    stale = _recover_stale(ostudy)
    target = n_trials or study.n_trials
    remaining = max(0, target - _counted(ostudy))
    print(f"[study {study.name}] storage {_redact(storage)}; {_counted(ostudy)} trial(s) done, {remaining} to run"
          + (f" ({stale} interrupted trial(s) re-enqueued)" if stale else "")
          + f"; optuna {optuna.__version__}, TPESampler(seed={study.sampler_seed})", file=out, flush=True)

    tracking.ensure_store()
    exp_id = tracking.get_or_create_experiment(study.experiment)
    parent = parent_run(study, exp_id, storage)

    def objective(trial) -> float:
        values = suggest(trial, study.params)
        specs = []
        for seed in study.seeds:
            ov = trial_overrides(study, values, seed)
            cfg = config.resolve(ov)
            label = f"trial {trial.number}"
            tags = {schema.TAG_EXPERIMENT: study.experiment, schema.TAG_SERIES: label, schema.TAG_STUDY: study.name,
                    schema.TAG_TRIAL: str(trial.number), schema.TAG_ROLE: "trial", "mlflow.parentRunId": parent,
                    schema.TAG_BUDGET: cfg.budget}
            specs.append(sweep.RunSpec(study.experiment, str(study.path), "study", label, seed, ov,
                                       config.run_key(cfg), int(cfg.t_max), tags))
        shown = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in values.items())
        print(f"[study {study.name}] trial {trial.number}: {shown} x seeds {study.seeds}", file=out, flush=True)
        res = sweep.run_specs(specs, title=f"study {study.name} trial {trial.number}", address=address,
                              max_retries=max_retries, num_cpus=num_cpus, out=out)
        trial.set_user_attr("run_ids", [o.run_id for o in res.outcomes])
        if res.failed:
            reasons = "; ".join(f"seed {o.spec.seed}: {o.reason}" for o in res.failed)
            trial.set_user_attr("failure", reasons[:2000])
            raise _TrialFailed(reasons)
        curves = seed_curves([o.run_id for o in res.outcomes], study.metric)
        if any(not c for c in curves):
            raise _TrialFailed(f"a run has no '{study.metric}' history (wrong metric for {study.env}?)")
        mc = mean_curve(curves)
        for i, (step, _) in enumerate(mc):
            trial.report(sum(v for _, v in mc[: i + 1]) / (i + 1) if study.objective == "mean_over_training"
                         else mc[i][1], step)
            if trial.should_prune():
                tracking.log_metrics(parent, {"study/pruned_at_step": float(step)}, step=trial.number)
                raise optuna.TrialPruned(f"pruned at t_env={step}")
        value = objective_value(curves, study.objective)
        tracking.log_metrics(parent, {"study/objective": value}, step=trial.number)
        return value

    def after(ostudy_, frozen) -> None:
        try:
            best = ostudy_.best_trial
            tracking.log_metrics(parent, {"study/best_value": float(best.value)}, step=frozen.number)
        except ValueError:
            pass

    new = 0
    if remaining:
        connected = sweep.connect(address, num_cpus)
        try:
            before = len(ostudy.trials)
            ostudy.optimize(objective, n_trials=remaining, catch=(_TrialFailed,), callbacks=[after],
                            gc_after_trial=False)
            new = len(ostudy.trials) - before
        finally:
            if connected:
                import ray

                ray.shutdown()

    trials = ostudy.get_trials(deepcopy=False)
    n_complete = sum(t.state == TrialState.COMPLETE for t in trials)
    outcome = StudyOutcome(study.name, n_complete, sum(t.state == TrialState.PRUNED for t in trials),
                           sum(t.state == TrialState.FAIL and not t.user_attrs.get("stale") for t in trials),
                           None, None, parent_run_id=parent, new_trials=new)
    if n_complete:
        outcome.best_params, outcome.best_value = dict(ostudy.best_params), float(ostudy.best_value)
        tracking.set_tags(parent, {f"mask.best.{k}": v for k, v in outcome.best_params.items()}
                          | {"mask.best.value": outcome.best_value, "mask.best.trial": ostudy.best_trial.number})
    outcome.importances, imp_note = _importances(ostudy)
    outcome.reports = _write_reports(study, ostudy, outcome, storage, imp_note)
    for p in outcome.reports:
        tracking.log_artifact(parent, p, "reports")
    tracking.set_terminated(parent, "FINISHED")
    return outcome


def _importances(ostudy) -> tuple[dict[str, float], str]:
    import optuna

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return dict(optuna.importance.get_param_importances(ostudy)), ""
    except (RuntimeError, ValueError, ZeroDivisionError) as exc:
        return {}, f"parameter importances unavailable: {exc}"


def reports_dir() -> Path:
    d = tracking.project_home() / "reports"
    d.mkdir(parents=True, exist_ok=True)
    return d


def _write_reports(study: StudySpec, ostudy, outcome: StudyOutcome, storage: str, imp_note: str) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import optuna
    from optuna.visualization import matplotlib as ovm

    d = reports_dir()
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
            p = d / f"study_{study.name}_{kind}.png"
            fig.savefig(p, dpi=120)
            plt.close(fig)
            paths.append(p)
    md = d / f"study_{study.name}.md"
    lines = [f"# Study `{study.name}`", "", study.description, "",
             f"- file: `{study.path.name}`; env `{study.env}`, algo `{study.algo}`, seeds {study.seeds}",
             f"- objective: {study.direction} {study.objective} of `{study.metric}` (mean over seeds)",
             f"- Optuna {optuna.__version__}, TPESampler(seed={study.sampler_seed}, "
             f"n_startup_trials={study.n_startup_trials}, multivariate=True); storage `{_redact(storage)}`",
             f"- trials: {outcome.n_complete} complete, {outcome.n_pruned} pruned, {outcome.n_failed} failed", ""]
    if outcome.best_params is not None:
        lines += [f"Best value: **{outcome.best_value:.4g}** (trial {ostudy.best_trial.number})", "",
                  "| parameter | best |", "|---|---|"]
        lines += [f"| `{k}` | {v:.6g} |" if isinstance(v, float) else f"| `{k}` | {v} |"
                  for k, v in outcome.best_params.items()]
        lines.append("")
    if outcome.importances:
        lines += ["| parameter | importance |", "|---|---|"]
        lines += [f"| `{k}` | {v:.3f} |" for k, v in outcome.importances.items()]
        lines.append("")
    if imp_note:
        lines += [imp_note.strip("; "), ""]
    lines += ["| trial | state | value | " + " | ".join(study.params) + " |",
              "|---|---|---|" + "---|" * len(study.params)]
    for t in ostudy.get_trials(deepcopy=False):
        if t.user_attrs.get("stale"):
            continue
        val = f"{t.value:.4g}" if t.value is not None else ""
        ps = " | ".join(f"{t.params[k]:.4g}" if isinstance(t.params.get(k), float) else str(t.params.get(k, ""))
                        for k in study.params)
        lines.append(f"| {t.number} | {t.state.name} | {val} | {ps} |")
    md.write_text("\n".join(lines) + "\n")
    paths.append(md)
    return paths


def run_study(path: str | os.PathLike, *, address: str | None = None, max_retries: int = sweep.DEFAULT_MAX_RETRIES,
              n_trials: int | None = None, num_cpus: int | None = None) -> int:
    """``mask study FILE``: run (or resume) the study; print the best parameters. Exit code 0 if at least one
    trial completed, 1 if none did, 2 for a bad study file."""
    try:
        study = load_study(path)
    except StudyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        res = optimize(study, address=address, max_retries=max_retries, n_trials=n_trials, num_cpus=num_cpus)
    except KeyboardInterrupt:
        print(f"[study {study.name}] interrupted: run the same command again to resume", file=sys.stderr)
        return 130
    print(f"[study {study.name}] {res.n_complete} complete, {res.n_pruned} pruned, {res.n_failed} failed "
          f"({res.new_trials} new this time)")
    if res.best_params is not None:
        print(f"[study {study.name}] best value {res.best_value:.4g} with {res.best_params}")
    if res.importances:
        print(f"[study {study.name}] importances: " + ", ".join(f"{k} {v:.3f}" for k, v in res.importances.items()))
    for p in res.reports:
        print(f"  wrote {p}")
    return 0 if res.n_complete else 1
