"""Optuna studies over Ray: each trial's seeds run as Ray tasks (through ``mask.sweep``), MLflow keeps the
study as one parent run with one child run per trial and seed.

The study file (its format, reading and checks, the trial configs and the storage) is ``mask.study_file``.

Intermediate values: once a trial's seeds are done, the seed-mean curve's running mean (the objective so
far) is reported at each evaluation step, and the trial is pruned if the pruner says so.

Storage: ``study_file.storage_url``. Running the same command again resumes the study
(``load_if_exists``): finished trials count towards ``n_trials``; a trial left RUNNING by a killed driver is
marked FAIL and its parameters are enqueued again, so its runs resume from their checkpoints. On another
machine: ``mask study-export`` there, ``mask study-import`` here, then the same command (``mask.study_transfer``).

At the end: best parameters, parameter importances, and Optuna's optimisation-history and importance plots
under ``reports/`` (``study_<name>_history.png``, ``study_<name>_importances.png``, ``study_<name>.md``).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mask import config, experiments, paths, progress, schema, store, study_file, sweep, throughput, tracking
from mask.reports import aggregate, queries

HEARTBEAT_S = int(os.environ.get("MASK_OPTUNA_HEARTBEAT", "10"))  # Optuna RDB heartbeat of a running trial
RETRY_OF = "retry_of"  # user attr of an enqueued copy of an interrupted trial: the interrupted trial's number


def _redact(url: str) -> str:
    """The storage as reports and tags name it: relative to MASK_HOME, a password masked."""
    return store.shown_uri(url)


def suggest(trial, params: dict[str, dict[str, Any]]) -> dict[str, Any]:
    out = {}
    for key, s in params.items():
        if "choices" in s:
            out[key] = trial.suggest_categorical(key, s["choices"])
        elif s.get("type") == "int" or (
            isinstance(s["low"], int) and isinstance(s["high"], int) and s.get("type") != "float"
        ):
            out[key] = trial.suggest_int(
                key, int(s["low"]), int(s["high"]), step=int(s.get("step", 1)), log=bool(s.get("log", False))
            )
        else:
            out[key] = trial.suggest_float(
                key, float(s["low"]), float(s["high"]), step=s.get("step"), log=bool(s.get("log", False))
            )
    return out


# ---- objective --------------------------------------------------------------------------------------------


# ---- MLflow parent run ------------------------------------------------------------------------------------


def parent_run(study: study_file.StudySpec, exp_id: str, storage: str) -> str:
    import optuna

    flt = (
        f"tags.`{schema.TAG_ROLE}` = 'study_parent' and "
        f"tags.`{schema.TAG_STUDY}` = {tracking.quote(study.name)}"
    )
    runs = tracking.search_runs(exp_id, flt, max_results=1)
    tags = {
        schema.TAG_STUDY: study.name,
        schema.TAG_ROLE: "study_parent",
        schema.TAG_EXPERIMENT: study.experiment,
        schema.TAG_ENV: study.env,
        schema.TAG_ALGO: study.algo,
        schema.TAG_VERSIONS_PREFIX + "optuna": optuna.__version__,
        "mask.optuna.storage": _redact(storage),
        "mask.study_file": paths.shown_path(study.path),
    }
    if runs:
        rid = runs[0].info.run_id
        store.retry(store.client().update_run, rid, status="RUNNING")
        tracking.set_tags(rid, tags)
        return rid
    rid = tracking.create_run(exp_id, f"study {study.name}", tags)
    tracking.log_params(
        rid,
        {
            "study.metric": study.metric,
            "study.direction": study.direction,
            "study.objective": study.objective,
            "study.n_trials": study.n_trials,
            "study.seeds": json.dumps(study.seeds),
            "study.sampler": f"TPESampler(seed={study.sampler_seed}, n_startup_trials={study.n_startup_trials}, "
            f"multivariate=True), {SAMPLER_SCHEME}",
            "study.pruner": json.dumps(study.pruner) if study.pruner is not None else "none",
            "study.space": json.dumps(study.params, sort_keys=True),
            "study.fixed": json.dumps(study.fixed, sort_keys=True),
        },
    )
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
    steps_saved: int = 0
    # each interrupted trial -> the trial that runs its parameters again (reruns)
    reruns: dict[int, int] = field(default_factory=dict)
    # whether the report names the best value (the objective separates the trials and the best trial moved
    # above the untrained level: mask/reports/study.py best_verdict), and why not when it does not
    best_named: bool = False
    best_why_not: str = ""


class _TrialFailed(Exception):
    pass


def trial_seed(sampler_seed: int, number: int) -> int:
    """The sampler's seed for trial ``number``: ``sampler_seed`` itself for trial 0, then a seed drawn from
    ``numpy.random.SeedSequence([sampler_seed, number])``. A sampler seeded once per process would restart its
    random stream in every process that continues the study (Optuna keeps no sampler state but the trials): with
    random start-up trials, each continuation (a resume, ``--n-trials`` a few at a time, another machine after
    ``study-import``) suggested trial 0's parameters again. Seeded per trial, trial n's suggestion depends only on
    the seed, n and the finished trials, so a study run in parts suggests what it would in one go."""
    import numpy as np

    if number == 0:
        return int(sampler_seed)
    return int(np.random.SeedSequence([int(sampler_seed), int(number)]).generate_state(1)[0])


SAMPLER_SCHEME = "per-trial seed (mask.study.trial_seed)"  # on the parent run; the report words it out


def trial_sampler(study: study_file.StudySpec, number: int):
    """The TPE sampler that suggests trial ``number`` (``trial_seed``)."""
    import optuna

    return optuna.samplers.TPESampler(
        seed=trial_seed(study.sampler_seed, number),
        n_startup_trials=study.n_startup_trials,
        multivariate=True,
    )


def _make_study(study: study_file.StudySpec, storage: str):
    """The Optuna study on its storage. An RDB storage (SQLite by default, PostgreSQL on a cluster) records a
    heartbeat of every running trial; a trial whose driver died (no heartbeat for ``3 * HEARTBEAT_S``) is failed
    by Optuna's own mechanism and ``RetryHeartbeatStaleTrialCallback`` enqueues its parameters again, so the study
    re-runs it (its runs resume from their checkpoints)."""
    import optuna

    sampler = trial_sampler(study, 0)  # replaced before each trial (optimize)
    if study.pruner is None or study.pruner is False:
        pruner = optuna.pruners.NopPruner()
    else:
        pr = dict(study.pruner) if isinstance(study.pruner, dict) else {}
        pruner = optuna.pruners.MedianPruner(
            n_startup_trials=int(pr.get("n_startup_trials", 3)),
            n_warmup_steps=int(pr.get("n_warmup_steps", 0)),
        )
    with warnings.catch_warnings():
        # Optuna's heartbeat API (the supported way to recover a killed trial) is marked experimental.
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        rdb = optuna.storages.RDBStorage(
            storage,
            heartbeat_interval=HEARTBEAT_S,
            grace_period=3 * HEARTBEAT_S,
            heartbeat_stale_trial_callback=optuna.storages.RetryHeartbeatStaleTrialCallback(max_retry=3),
        )
    return optuna.create_study(
        study_name=study.name,
        storage=rdb,
        sampler=sampler,
        pruner=pruner,
        direction=study.direction,
        load_if_exists=True,
    )


def _recover_stale(ostudy) -> int:
    """Fail the trials whose heartbeat stopped (their driver was killed) and let the retry callback enqueue
    them again, now rather than at the next ``ask``, so the count of trials left is right. Returns how many."""
    import optuna

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the heartbeat API is marked experimental
        before = _retried(ostudy)
        optuna.storages.fail_stale_trials(ostudy)
        return len(_retried(ostudy) - before)


def reruns(ostudy) -> dict[int, int]:
    """Each interrupted trial's number -> the trial that runs its parameters again: the copy Optuna's heartbeat
    enqueued (``RetryHeartbeatStaleTrialCallback``: the last number of the copy's ``retry_history``), or the copy
    an import enqueued for a trial that was running when its study was exported (user attr ``RETRY_OF`` on a copy
    with no retry history of its own; a heartbeat retry of that copy inherits the attr, and is read by its
    history). A trial interrupted more than once is a chain (0 failed, rerun as 1, which failed, rerun as 2):
    ``{0: 1, 1: 2}``."""
    from optuna.storages import RetryHeartbeatStaleTrialCallback

    out: dict[int, int] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the heartbeat API is marked experimental
        for t in ostudy.get_trials(deepcopy=False):
            history = RetryHeartbeatStaleTrialCallback.retry_history(t)
            if history:
                out[history[-1]] = t.number
            elif isinstance(t.user_attrs.get(RETRY_OF), int):
                out[t.user_attrs[RETRY_OF]] = t.number
    return out


def _retried(ostudy) -> set[int]:
    """Numbers of the trials that were interrupted and enqueued again (``reruns``): every link of a retry chain
    but the last, not only the chain's first trial (Optuna's ``retried_trial_number``)."""
    return set(reruns(ostudy))


def _counted(ostudy) -> int:
    """Trials that count towards n_trials: complete, pruned, or failed on their own (not stale and retried)."""
    from optuna.trial import TrialState

    retried = _retried(ostudy)
    return sum(
        1
        for t in ostudy.get_trials(
            deepcopy=False, states=(TrialState.COMPLETE, TrialState.PRUNED, TrialState.FAIL)
        )
        if t.number not in retried
    )


def estimate_line(study: study_file.StudySpec, remaining: int, cpus: int) -> str:
    """The wall-time bound of the trials left (no pruning), from the measured throughput."""
    cfg = config.resolve(
        study_file.trial_overrides(
            study,
            {k: (s["choices"][0] if "choices" in s else s["low"]) for k, s in study.params.items()},
            study.seeds[0],
        )
    )
    observed = throughput.observed_rates()
    key = throughput.rate_key(study.algo, study.env, observed)
    per_trial = throughput.estimate_seconds(
        [({"algo": study.algo, "env": study.env}, cfg.t_max)] * len(study.seeds), cpus, observed
    )
    source = (
        f"this store's finished {key[0]}/{key[1]} runs" if key in observed else "mask/throughput.py's table"
    )
    return (
        f"[study {study.name}] estimate: {remaining} trial(s) x {len(study.seeds)} seed(s) x "
        f"{cfg.t_max / 1e3:g}k steps, at most {progress.fmt_duration(remaining * per_trial)} on {cpus} CPU(s) "
        f"at {throughput.steps_per_s(study.algo, study.env, observed):.0f} env steps/s per run ({source}; "
        "less when trials are pruned)"
    )


class TrialMonitor:
    """The sweep controller of one trial: reports the objective so far to Optuna as evaluations arrive (from
    the progress board) and, when the pruner says so, asks every seed of the trial to stop."""

    def __init__(self, trial, study: study_file.StudySpec, uids: list[str], t_max: int):
        self.trial, self.study, self.uids, self.t_max = trial, study, uids, t_max
        self.reported: set[int] = set()
        self.pruned_at: int | None = None
        self.steps_saved = 0

    def __call__(self, snapshot: dict[str, dict[str, Any]]) -> dict[str, str] | None:
        if self.pruned_at is not None:
            return None
        curves = [
            {
                t: m[self.study.metric]
                for t, m in snapshot.get(u, {}).get("evals", {}).items()
                if self.study.metric in m
            }
            for u in self.uids
        ]
        for step, value in intermediate_values(curves, self.study.objective):
            if step in self.reported:
                continue
            self.reported.add(step)
            self.trial.report(value, step)
            if self.trial.should_prune():
                self.pruned_at = step
                self.steps_saved = sum(
                    max(0, self.t_max - int(snapshot.get(u, {}).get("t_env", 0))) for u in self.uids
                )
                reason = f"pruned by Optuna (trial {self.trial.number}) at t_env={step}"
                return dict.fromkeys(self.uids, reason)
        return None


def intermediate_values(curves: list[dict[int, float]], objective: str) -> list[tuple[int, float]]:
    """The objective so far at every evaluation step all seeds have: the running mean of the seed-mean curve
    (``mean_over_training``) or its current value (``final``)."""
    mc = aggregate.mean_curve(curves)
    out = []
    for i, (step, value) in enumerate(mc):
        out.append(
            (step, sum(v for _, v in mc[: i + 1]) / (i + 1) if objective == "mean_over_training" else value)
        )
    return out


def optimize(
    study: study_file.StudySpec,
    *,
    address: str | None = None,
    max_retries: int = sweep.DEFAULT_MAX_RETRIES,
    n_trials: int | None = None,
    num_cpus: int | None = None,
    out=None,
) -> StudyOutcome:
    import optuna

    out = out or sys.stdout
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    storage = study_file.storage_url(study)
    ostudy = _make_study(study, storage)
    ostudy.set_user_attr("optuna_version", optuna.__version__)
    ostudy.set_user_attr("study_file", paths.shown_path(study.path))
    stale = _recover_stale(ostudy)
    target = n_trials or study.n_trials
    remaining = max(0, target - _counted(ostudy))
    print(
        f"[study {study.name}] storage {_redact(storage)}; {_counted(ostudy)} trial(s) done, {remaining} to run"
        + (f" ({stale} interrupted trial(s) re-enqueued)" if stale else "")
        + f"; optuna {optuna.__version__}, TPESampler(seed={study.sampler_seed})",
        file=out,
        flush=True,
    )

    store.ensure_store()
    exp_id = tracking.get_or_create_experiment(study.experiment)
    parent = parent_run(study, exp_id, storage)

    def objective(trial) -> float:
        values = suggest(trial, study.params)
        specs = trial_specs(study, trial.number, values, parent)
        shown = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in values.items())
        print(
            f"[study {study.name}] trial {trial.number}: {shown} x seeds {study.seeds}", file=out, flush=True
        )
        monitor = TrialMonitor(trial, study, [s.uid for s in specs], specs[0].t_max)
        res = sweep.run_specs(
            specs,
            title=f"study {study.name} trial {trial.number}",
            address=address,
            max_retries=max_retries,
            num_cpus=num_cpus,
            out=out,
            controller=monitor,
        )
        run_ids = [o.run_id for o in res.outcomes]
        trial.set_user_attr("run_ids", run_ids)
        if res.failed:
            reasons = "; ".join(f"seed {o.spec.seed}: {o.reason}" for o in res.failed)
            trial.set_user_attr("failure", reasons[:2000])
            raise _TrialFailed(reasons)
        if monitor.pruned_at is not None or any(o.status == "STOPPED" for o in res.outcomes):
            raise optuna.TrialPruned(_record_pruned(study, trial, monitor, run_ids, parent, out))
        return _record_complete(study, trial, monitor, run_ids, parent)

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
            import ray

            print(
                estimate_line(study, remaining, int(ray.cluster_resources().get("CPU", 1))),
                file=out,
                flush=True,
            )
            # trials finished by this call: an enqueued trial (WAITING, e.g. one an import brought) is not new to
            # the count of trials, but its run is
            before = {t.number for t in ostudy.get_trials(deepcopy=False) if t.state.is_finished()}
            for _ in range(remaining):
                # the next trial's number: its sampler is seeded for it (trial_seed)
                ostudy.sampler = trial_sampler(study, len(ostudy.get_trials(deepcopy=False)))
                ostudy.optimize(
                    objective, n_trials=1, catch=(_TrialFailed,), callbacks=[after], gc_after_trial=False
                )
            new = sum(
                1
                for t in ostudy.get_trials(deepcopy=False)
                if t.state.is_finished() and t.number not in before
            )
        finally:
            if connected:
                import ray

                ray.shutdown()

    return _finish(study, ostudy, parent, new, storage)


def trial_specs(study: study_file.StudySpec, number: int, values: dict[str, Any], parent: str) -> list:
    """The runs of trial ``number`` (one per seed) at the parameter ``values``, children of the parent run."""
    specs = []
    for seed in study.seeds:
        ov = study_file.trial_overrides(study, values, seed)
        cfg = config.resolve(ov)
        label = f"trial {number}"
        tags = {
            schema.TAG_EXPERIMENT: study.experiment,
            schema.TAG_SERIES: label,
            schema.TAG_STUDY: study.name,
            schema.TAG_TRIAL: str(number),
            schema.TAG_ROLE: "trial",
            "mlflow.parentRunId": parent,
            schema.TAG_PROFILE: cfg.profile,
        }
        specs.append(
            experiments.RunSpec(
                study.experiment,
                str(study.path),
                "study",
                label,
                seed,
                ov,
                config.run_key(cfg),
                int(cfg.t_max),
                tags,
            )
        )
    return specs


def _record_pruned(study, trial, monitor: TrialMonitor, run_ids: list, parent: str, out) -> str:
    """A pruned trial: its runs tagged, the env steps it saved recorded; returns the reason."""
    step = monitor.pruned_at
    reason = f"pruned at t_env={step}: objective so far below the pruner's threshold"
    for rid in filter(None, run_ids):
        tracking.set_tags(rid, {schema.TAG_PRUNED: reason})
    trial.set_user_attr("steps_saved", monitor.steps_saved)
    tracking.log_metrics(
        parent,
        {"study/pruned_at_step": float(step or 0), "study/steps_saved": float(monitor.steps_saved)},
        step=trial.number,
    )
    print(
        f"[study {study.name}] trial {trial.number} pruned at t_env={step}; "
        f"{monitor.steps_saved:,} env steps saved",
        file=out,
        flush=True,
    )
    return reason


def _record_complete(study, trial, monitor: TrialMonitor, run_ids: list, parent: str) -> float:
    """A completed trial: the intermediate values the monitor did not report, the per-seed objectives and
    late metrics as user attributes; returns the objective."""
    curves = queries.seed_curves(run_ids, study.metric)
    if any(not c for c in curves):
        raise _TrialFailed(f"a run has no '{study.metric}' history (wrong metric for {study.env}?)")
    for step, value in intermediate_values(curves, study.objective):  # steps the monitor did not see
        if step not in monitor.reported:
            trial.report(value, step)
    trial.set_user_attr("seed_objectives", [aggregate.objective_value([c], study.objective) for c in curves])
    for m in study.late_metrics:
        trial.set_user_attr(f"late:{m}", aggregate.late_value(queries.seed_curves(run_ids, m)))
    value = aggregate.objective_value(curves, study.objective)
    tracking.log_metrics(parent, {"study/objective": value}, step=trial.number)
    return value


def _finish(study, ostudy, parent: str, new: int, storage: str) -> StudyOutcome:
    """The outcome of the study so far: counts, the best trial (tags on the parent run), importances and the
    report (artifacts of the parent run, which ends FINISHED)."""
    from optuna.trial import TrialState

    trials = ostudy.get_trials(deepcopy=False)
    rerun_as = reruns(ostudy)
    n_complete = sum(t.state == TrialState.COMPLETE for t in trials)
    outcome = StudyOutcome(
        study.name,
        n_complete,
        sum(t.state == TrialState.PRUNED for t in trials),
        sum(t.state == TrialState.FAIL and t.number not in rerun_as for t in trials),
        None,
        None,
        parent_run_id=parent,
        new_trials=new,
        reruns=rerun_as,
    )
    outcome.steps_saved = sum(int(t.user_attrs.get("steps_saved", 0)) for t in trials)
    if n_complete:
        outcome.best_params, outcome.best_value = dict(ostudy.best_params), float(ostudy.best_value)
        tracking.set_tags(
            parent,
            {f"mask.best.{k}": v for k, v in outcome.best_params.items()}
            | {"mask.best.value": outcome.best_value, "mask.best.trial": ostudy.best_trial.number},
        )
    outcome.importances, imp_note = _importances(ostudy)
    from mask.reports import study as study_report  # matplotlib: only when a report is written

    outcome.reports = study_report.write(study, ostudy, outcome, _redact(storage), imp_note, reports_dir())
    if outcome.best_params is not None:
        tracking.set_tags(parent, {"mask.best.named": str(outcome.best_named).lower()})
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
    d = paths.project_home() / "reports"
    d.mkdir(parents=True, exist_ok=True)
    return d


def dashboard(host: str = "127.0.0.1", port: int = 8080, storage: str | None = None) -> int:
    """``mask study-ui``: optuna-dashboard over the study storage, bound to ``host`` (loopback by default);
    stops its server on Ctrl-C or SIGTERM."""
    url = storage or os.environ.get("MASK_OPTUNA_STORAGE", "").strip() or None
    if url is None:
        db = paths.runs_dir() / "optuna" / "optuna.db"
        if not db.exists():
            print(
                f"no Optuna storage at {db}: run a study first (make study STUDY=lambda_repr)",
                file=sys.stderr,
            )
            return 2
        url = f"sqlite:///{db.as_posix()}"
    cmd = [
        sys.executable,
        "-c",
        "from optuna_dashboard._cli import main; main()",
        url,
        "--host",
        host,
        "--port",
        str(port),
    ]
    print(f"optuna-dashboard over {_redact(url)}\n  open http://{host}:{port}  (Ctrl-C to stop)", flush=True)
    proc = subprocess.Popen(cmd)

    def stop(*_):
        proc.terminate()

    old = signal.signal(signal.SIGTERM, stop)
    try:
        return proc.wait()
    except KeyboardInterrupt:
        proc.terminate()
        return proc.wait()
    finally:
        signal.signal(signal.SIGTERM, old)


def run_study(
    path: str | os.PathLike,
    *,
    address: str | None = None,
    max_retries: int = sweep.DEFAULT_MAX_RETRIES,
    n_trials: int | None = None,
    num_cpus: int | None = None,
    profile: str = study_file.DEFAULT_PROFILE,
) -> int:
    """``mask study FILE [--profile P]``: run (or resume) the study; print the best parameters. Exit code 0 if at
    least one trial completed, 1 if none did, 2 for a bad study file."""
    try:
        study = study_file.load_study(path, profile)
    except study_file.StudyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        res = optimize(study, address=address, max_retries=max_retries, n_trials=n_trials, num_cpus=num_cpus)
    except KeyboardInterrupt:
        print(f"[study {study.name}] interrupted: run the same command again to resume", file=sys.stderr)
        return 130
    print(
        f"[study {study.name}] {res.n_complete} complete, {res.n_pruned} pruned "
        f"({res.steps_saved:,} env steps saved), {res.n_failed} failed ({res.new_trials} new this time)"
    )
    if res.best_params is not None and res.best_named:
        print(f"[study {study.name}] best value {res.best_value:.4g} with {res.best_params}")
    elif res.best_params is not None:
        print(
            f"[study {study.name}] highest trial mean {res.best_value:.4g} with {res.best_params}, not named a "
            f"best value: {res.best_why_not}"
        )
    if res.importances:
        print(
            f"[study {study.name}] importances: "
            + ", ".join(f"{k} {v:.3f}" for k, v in res.importances.items())
        )
    for p in res.reports:
        print(f"  wrote {p}")
    return 0 if res.n_complete else 1
