"""Declared experiments (TOML files in ``studies/``) -> run configs -> Ray tasks, one CPU each.

Reading, validating and expanding the experiment files (``studies/*.toml``, profiles in
``studies/profiles.toml``) is ``mask.experiments``.

Running (``run_specs``): the MLflow store and experiments are created first; runs whose run key already has a
FINISHED run in their experiment are skipped without starting anything; the others fan out as Ray tasks
(``num_cpus=1``) that call ``mask.tracked_run.train`` (which resumes an unfinished run from its checkpoint into the
same MLflow run). A task whose worker dies (killed, out of memory, node lost) is submitted again, up to
``max_retries`` times, and resumes from its checkpoint. A run that diverges is marked FAILED by the trainer and
the sweep goes on. At the end a summary lists what failed and why; the exit code is 1 if anything failed.

Laptop vs cluster: ``address`` (or ``RAY_ADDRESS``) selects an existing Ray cluster, ``MLFLOW_TRACKING_URI``
an MLflow server; the driver passes ``MASK_HOME`` and the resolved tracking URI to every task.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import signal
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mask import leases, paths, progress, robustness, schema, signals, store, throughput, tracking
from mask.experiments import ExperimentError, RunSpec, expand_files, manifest
from mask.signals import Terminated, signal_handlers
from mask.tomlfile import source_root

STOP_GRACE_S = 30.0  # interrupted sweep: how long the runs in flight get to checkpoint and end KILLED
DEFAULT_MAX_RETRIES = 3  # retries of a run whose worker died: `mask reproduce`, `mask study` and the API
RAY_NAMESPACE = "mask"

# Worker failures that are worth a retry from the checkpoint (the process or node died, not the code).
_RETRYABLE = (
    "WorkerCrashedError",
    "NodeDiedError",
    "OutOfMemoryError",
    "ObjectLostError",
    "OwnerDiedError",
    "LocalRayletDiedError",
    "RaySystemError",
)


# ---- the Ray task ----------------------------------------------------------------------------------------


def execute(spec: dict[str, Any], board=None, attempt: int = 1, retry_failed: bool = False) -> dict[str, Any]:
    """Run one declared run in this process (the body of the Ray task). Never raises for a run's own failure:
    the trainer marks divergence FAILED; any other exception is returned as status ERROR with its traceback.
    Status HELD: another process holds the run's lease (it is training that run key now)."""
    t0 = time.time()
    uid = f"{spec['experiment']}/{spec['run_key']}"
    out: dict[str, Any] = {"run_key": spec["run_key"], "pid": os.getpid(), "attempt": attempt}
    try:
        import torch

        torch.set_num_threads(1)  # Ray sets OMP_NUM_THREADS per task; torch needs it explicitly
        from mask import config, tracked_run, train

        cfg = config.resolve(spec["overrides"])
        reporter = progress.Reporter(board, uid, attempt=attempt)
        reporter.send(t_max=int(cfg.t_max))
        callbacks = train.Callbacks(on_evaluation=[reporter.evaluation])
        try:
            # SIGTERM (Ray stopping the worker, a node draining): checkpoint, the run KILLED with the reason,
            # then the worker ends as a killed one would, so that the driver retries the run from there
            with signal_handlers((signal.SIGTERM,)):
                res = tracked_run.train(
                    cfg,
                    experiment=spec["experiment"],
                    tags=dict(spec["tags"]),
                    progress=reporter,
                    callbacks=callbacks,
                    retry_failed=retry_failed,
                )
        except Terminated as exc:
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(exc.exit_code)
        out.update(
            run_id=res.run_id,
            status=res.status,
            reason=res.reason,
            metrics={k: float(v) for k, v in (res.metrics or {}).items()},
        )
        reporter.send(state="done", status=res.status, t_env=int(cfg.t_max))
    except Exception as exc:  # noqa: BLE001 - reported to the driver, which goes on
        out.update(
            status="ERROR", reason=f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc(limit=20)
        )
    out["seconds"] = time.time() - t0
    return out


# ---- Ray connection ---------------------------------------------------------------------------------------


def task_runtime_env() -> dict[str, Any]:
    """What every task needs to see: where the project's runs live and where to log (resolved on the driver:
    workers of a cluster do not inherit the driver's environment)."""
    env_vars = {
        "MASK_HOME": str(paths.project_home()),
        "MLFLOW_TRACKING_URI": store.tracking_uri(),
        "MLFLOW_DISABLE_TELEMETRY": os.environ.get("MLFLOW_DISABLE_TELEMETRY", "true"),
        "DO_NOT_TRACK": os.environ.get("DO_NOT_TRACK", "true"),
    }
    for k in ("MASK_ARTIFACT_ROOT", "MASK_MLFLOW_TELEMETRY", "MASK_SQLITE_WAL", "MASK_ENV_MODULES"):
        if k in os.environ:
            env_vars[k] = os.environ[k]
    return {"env_vars": env_vars}


def job_runtime_env() -> dict[str, Any]:
    """On a cluster a source checkout is shipped as the job's working_dir (Ray allows local directories only at
    the job level) unless MASK_RAY_WORKING_DIR=0 (nodes share this checkout and virtualenv); an installed
    package is not shipped (the nodes need ``pip install mask-repro`` of the same version)."""
    renv = task_runtime_env()
    root = (
        source_root()
    )  # an installed package is not shipped (site-packages): the nodes must have it installed
    if root is not None and os.environ.get("MASK_RAY_WORKING_DIR", "1") not in ("0", "false", "no"):
        renv["working_dir"] = str(root)
        renv["excludes"] = [
            ".venv/",
            ".git/",
            "runs/",
            "reports/",
            "mlruns/",
            "*.db",
            "__pycache__/",
            ".ruff_cache/",
            ".pytest_cache/",
            "*.egg-info/",
            "benchmarks/",
        ]
    return renv


CLIENT_CONNECT_TRIES = 3  # Ray Client (ray://) connections: a per-client server that died at start is retried


def connect(address: str | None = None, num_cpus: int | None = None) -> bool:
    """Connect to Ray; returns True if this call started/connected it (and should shut it down).
    Without an address (nor RAY_ADDRESS): a local instance over this machine's CPUs, bound to 127.0.0.1."""
    import ray

    if ray.is_initialized():
        return False
    address = address or os.environ.get("RAY_ADDRESS") or None
    log_to_driver = os.environ.get("MASK_RAY_LOG_TO_DRIVER", "0") in ("1", "true", "yes")
    if address:
        print(f"Connecting to the Ray cluster at {address}", flush=True)
        for attempt in range(1, CLIENT_CONNECT_TRIES + 1):
            try:
                ray.init(
                    address=address,
                    namespace=RAY_NAMESPACE,
                    log_to_driver=log_to_driver,
                    runtime_env=job_runtime_env(),
                )
                break
            except ConnectionAbortedError as exc:
                # Ray Client's proxy starts one server process per client; under load that process can die at
                # start (seen here: grpc "epoll_wait error: Bad file descriptor"), which the proxy reports as
                # "Starting Ray client server failed". A fresh connection gets a fresh server.
                if not address.startswith("ray://") or attempt == CLIENT_CONNECT_TRIES:
                    raise
                print(
                    f"Ray Client connection failed ({exc}); retrying ({attempt}/{CLIENT_CONNECT_TRIES})",
                    flush=True,
                )
                time.sleep(2.0 * attempt)
    else:
        # "local": always a new instance of our own, never a cluster some earlier `ray start` left running
        # (ray.init() without an address would connect to the latter).
        ray.init(
            address="local",
            num_cpus=num_cpus,
            include_dashboard=False,
            _node_ip_address="127.0.0.1",
            namespace=RAY_NAMESPACE,
            log_to_driver=log_to_driver,
        )
    return True


# ---- the driver -------------------------------------------------------------------------------------------


@dataclass
class Outcome:
    spec: RunSpec
    status: str  # FINISHED | SKIPPED | COPIED | STOPPED (asked by the driver) | HELD | FAILED | ERROR | DIED
    reason: str | None = None
    run_id: str | None = None
    attempts: int = 0
    seconds: float = 0.0
    metrics: dict[str, float] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """Not a failure. HELD: another process (another sweep on this store) holds the run's lease and is
        training it; this sweep leaves it alone. STOPPED: the driver asked (a pruned trial)."""
        return self.status in ("FINISHED", "SKIPPED", "COPIED", "STOPPED", "HELD")


@dataclass
class SweepResult:
    outcomes: list[Outcome]
    seconds: float

    @property
    def failed(self) -> list[Outcome]:
        return [o for o in self.outcomes if not o.ok]

    @property
    def exit_code(self) -> int:
        return 1 if self.failed else 0


def remaining_steps(s: RunSpec, run) -> int:
    """Environment steps left for a run: its budget minus the last step its unfinished MLflow run logged."""
    if run is None:
        return s.t_max
    done = max(tracking.metric_steps(run.info.run_id, schema.M_EPSILON) or {0})
    return max(s.t_max - done, 0)


def _is_retryable(exc: BaseException) -> bool:
    return any(cls.__name__ in _RETRYABLE for cls in type(exc).__mro__)


def prepare_tracking(specs: Sequence[RunSpec]) -> dict[str, str]:
    """Create the store and every experiment before fan-out; return experiment name -> id."""
    store.ensure_store()
    return {
        name: tracking.get_or_create_experiment(name) for name in dict.fromkeys(s.experiment for s in specs)
    }


class _Plan:
    """What the sweep does with each run before anything starts: skipped (FINISHED in its experiment), left to
    the process holding its lease (HELD), copied from an identical FINISHED run elsewhere, trained, or waiting for
    the identical run of another experiment that this sweep trains (the same run key is the same config, seed and
    results version, hence the same numbers: trained once, copied into the other experiments)."""

    def __init__(self, specs: Sequence[RunSpec]):
        self.exp_ids = prepare_tracking(specs)
        self.outcomes: dict[str, Outcome] = {}
        self.todo: list[RunSpec] = []
        self.primary: dict[str, RunSpec] = {}
        self.waiting: dict[str, list[RunSpec]] = {}
        self.existing: dict[
            str, Any
        ] = {}  # uid -> the run's MLflow run (None: not started), for the estimate
        for s in specs:
            run = self.existing[s.uid] = tracking.find_run(self.exp_ids[s.experiment], s.run_key)
            if run is not None and run.info.status == "FINISHED":
                self.outcomes[s.uid] = Outcome(s, "SKIPPED", "already finished", run.info.run_id)
                continue
            if not leases.lease_free(s.run_key):
                self.outcomes[s.uid] = self.held(s)
                continue
            source = tracking.find_finished_anywhere(s.run_key)
            if source is not None:
                self.outcomes[s.uid] = self.copy_into(s, source.info.run_id)
            elif s.run_key in self.primary:
                self.waiting.setdefault(s.run_key, []).append(s)
            else:
                self.primary[s.run_key] = s
                self.todo.append(s)

    @staticmethod
    def held(s: RunSpec) -> Outcome:
        return Outcome(
            s, "HELD", f"being trained by another process ({leases.lease_holder(s.run_key) or '?'})"
        )

    def copy_into(self, s: RunSpec, source_id: str) -> Outcome:
        with leases.lease(
            s.run_key, note=f"copy into {s.experiment}"
        ) as got:  # one copy, even with two sweeps
            if not got:
                return self.held(s)
            run = tracking.find_run(self.exp_ids[s.experiment], s.run_key)
            if run is not None and run.info.status == "FINISHED":
                return Outcome(s, "SKIPPED", "already finished", run.info.run_id)
            rid = tracking.copy_run(source_id, self.exp_ids[s.experiment], s.tags)
        return Outcome(s, "COPIED", f"identical run {source_id} (same run key) copied", rid)

    def line(self, title: str, n_specs: int) -> str:
        copied = sum(1 for o in self.outcomes.values() if o.status == "COPIED")
        n_held = sum(1 for o in self.outcomes.values() if o.status == "HELD")
        finished = len(self.outcomes) - copied - n_held
        dup = sum(len(v) for v in self.waiting.values())
        return (
            f"[{title}] {n_specs} runs: {finished} already finished, "
            + (f"{copied} copied from an identical run, " if copied else "")
            + (f"{n_held} being trained by another process, " if n_held else "")
            + f"{len(self.todo)} to run"
            + (f" ({dup} more copied from those when they finish)" if dup else "")
            + f" (tracking: {store.tracking_uri()})"
        )


class _Tasks:
    """The runs in flight as Ray tasks: submitted, retried from their checkpoint when their worker died, their
    results recorded in the plan's outcomes (and the identical runs waiting for them released), stopped on
    request."""

    def __init__(self, plan: _Plan, board, max_retries: int, retry_failed: bool, say: Callable[[str], None]):
        import ray

        self.plan, self.board, self.max_retries, self.retry_failed, self.say = (
            plan,
            board,
            max_retries,
            retry_failed,
            say,
        )
        self.remote = ray.remote(execute)
        self.renv = task_runtime_env()
        self.inflight: dict[Any, tuple[RunSpec, int, float]] = {}
        self.attempts: dict[str, int] = {}
        self.stopping: dict[str, str] = {}  # uid -> reason, asked by the controller

    def submit(self, s: RunSpec) -> None:
        self.attempts[s.uid] = self.attempts.get(s.uid, 0) + 1
        ref = self.remote.options(
            num_cpus=1,
            max_retries=0,
            retry_exceptions=False,
            runtime_env=self.renv,
            name=f"mask:{s.experiment}:{s.series}:s{s.seed}"[:100],
        ).remote(dataclasses.asdict(s), self.board, self.attempts[s.uid], self.retry_failed)
        self.inflight[ref] = (s, self.attempts[s.uid], time.time())

    def collect(self, ref) -> None:
        """Record the result of the finished task ``ref`` (or retry it)."""
        import ray

        s, attempt, t_sub = self.inflight.pop(ref)
        try:
            res = ray.get(ref)
        except Exception as exc:  # noqa: BLE001
            self._died(s, attempt, t_sub, exc)
            return
        self._finished(s, attempt, res)

    def _died(self, s: RunSpec, attempt: int, t_sub: float, exc: BaseException) -> None:
        outcomes, name = self.plan.outcomes, type(exc).__name__
        if s.uid in self.stopping:  # a queued task cancelled on request
            outcomes[s.uid] = Outcome(s, "STOPPED", self.stopping[s.uid], attempts=attempt)
            return
        if _is_retryable(exc) and attempt <= self.max_retries:
            self.say(
                f"  worker died: {s.label} ({name}); retrying from its checkpoint "
                f"(attempt {attempt + 1}/{self.max_retries + 1})"
            )
            self.submit(s)
            return
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        outcomes[s.uid] = Outcome(
            s,
            "DIED",
            f"{name} after {attempt} attempt(s): {first}"[:500],
            attempts=attempt,
            seconds=time.time() - t_sub,
        )
        self.say(f"  FAILED  {s.label}: {outcomes[s.uid].reason}")

    def _finished(self, s: RunSpec, attempt: int, res: dict[str, Any]) -> None:
        plan, say = self.plan, self.say
        status = res.get("status", "ERROR")
        oc = Outcome(
            s,
            status,
            res.get("reason"),
            res.get("run_id"),
            attempt,
            res.get("seconds", 0.0),
            res.get("metrics") or {},
        )
        plan.outcomes[s.uid] = oc
        waiting = plan.waiting.pop(s.run_key, [])
        if status == "STOPPED":
            say(f"  stopped {s.label}: {oc.reason}")
            for w in waiting:
                plan.outcomes[w.uid] = Outcome(w, "STOPPED", oc.reason)
        elif status == "HELD":  # another sweep took it between our check and the task's start
            say(f"  held    {s.label}: {oc.reason}")
            for w in waiting:
                plan.outcomes[w.uid] = plan.held(w)
        elif oc.ok:
            say(
                f"  done    {s.label}: {status} in {progress.fmt_duration(oc.seconds)}"
                + (f" (attempt {attempt})" if attempt > 1 else "")
            )
            for w in waiting:
                plan.outcomes[w.uid] = plan.copy_into(w, oc.run_id)
                say(f"  copied  {w.label}: identical to {s.label}")
        else:
            for w in waiting:  # train the duplicates themselves
                self.submit(w)
            say(f"  FAILED  {s.label}: {status}: {oc.reason}")
            if res.get("traceback"):
                say("    " + res["traceback"].strip().replace("\n", "\n    "))

    def snapshot(self) -> dict[str, dict[str, Any]]:
        import ray

        try:
            return ray.get(self.board.snapshot.remote(), timeout=10)
        except Exception:  # noqa: BLE001
            return {}

    def stop(self, requests: dict[str, str], full: dict[str, dict[str, Any]]) -> None:
        """Stop the runs ``requests`` names (uid -> reason): a running one checkpoints and ends KILLED with the
        reason, a queued one is cancelled (never starts)."""
        import ray

        from mask.tracked_run import request_stop  # torch: imported where a run is stopped, not by the driver

        for uid, reason in requests.items():
            if uid in self.stopping:
                continue
            self.stopping[uid] = reason
            for ref, (s, _, _) in list(self.inflight.items()):
                if s.uid != uid:
                    continue
                if full.get(uid, {}).get("state") == "running":
                    request_stop(s.experiment, s.run_key, reason)
                else:
                    ray.cancel(ref)

    def interrupt(self, why: str) -> None:
        """The runs in flight are asked to stop as a pruned trial is (checkpoint, KILLED with the reason) and
        given a moment to do it before Ray is shut down under them; the queued ones are cancelled (``stop``). A
        stop request older than a run's start is ignored, so a queued task that Ray started on a core freed by a
        stopping run would otherwise open its MLflow run and be shut down under it, left RUNNING. (Ray's cancel
        of a task that started since the snapshot raises KeyboardInterrupt in it: KILLED, "interrupted".)"""
        import ray

        reason = f"sweep interrupted ({why})"
        with contextlib.suppress(Exception):
            self.stop({s.uid: reason for s, _, _ in self.inflight.values()}, self.snapshot())
        if self.inflight:
            with contextlib.suppress(BaseException):
                ray.wait(list(self.inflight), num_returns=len(self.inflight), timeout=STOP_GRACE_S)


def run_specs(
    specs: Sequence[RunSpec],
    *,
    title: str = "sweep",
    address: str | None = None,
    max_retries: int = DEFAULT_MAX_RETRIES,
    num_cpus: int | None = None,
    interval_s: float | None = None,
    monitor: Callable[[dict[str, dict[str, Any]]], None] | None = None,
    controller: Callable[[dict[str, dict[str, Any]]], dict[str, str] | None] | None = None,
    out=None,
    retry_failed: bool = False,
) -> SweepResult:
    """Run ``specs`` (skipping finished ones) as Ray tasks; print progress; return every outcome.
    Runs whose lease another process holds (another sweep on the same store is training them) are left to it
    (status HELD), before submission and again by the task itself, so two sweeps on one store share the work and
    never train a run twice. ``retry_failed``: runs that diverged are trained again (``tracked_run.train``).
    ``monitor(snapshot)`` is called on each poll with the progress board's entries of the runs in flight
    (key -> {t_env, t_max, steps_per_s, pid, node, attempt, ...}); tests use it to inject faults.
    ``controller(snapshot)`` is called on each poll with the board's entries of every run of the sweep
    (including ``evals``: {t_env: test metrics} as they arrive) and returns {uid: reason} of runs to stop:
    running ones checkpoint and end KILLED with the reason, queued ones are cancelled; both are STOPPED."""
    out = out or sys.stdout
    t0 = time.time()
    interval_s = progress.default_interval() if interval_s is None else interval_s

    def say(msg: str) -> None:
        print(msg, file=out, flush=True)

    plan = _Plan(specs)
    outcomes = plan.outcomes
    say(plan.line(title, len(specs)))
    if not plan.todo:
        return SweepResult([outcomes[s.uid] for s in specs], time.time() - t0)

    import ray

    started = connect(address, num_cpus)
    signals.reinstall()  # Ray's own SIGTERM handler in the driver would abort the process
    deferring = contextlib.ExitStack()
    tasks = None
    try:
        cpus = int(ray.cluster_resources().get("CPU", 1))
        say(
            throughput.estimate_line(
                title,
                [(s.overrides, s.t_max, remaining_steps(s, plan.existing[s.uid])) for s in plan.todo],
                cpus,
                copies=sum(len(v) for v in plan.waiting.values()),
            )
        )
        tasks = _Tasks(plan, progress.make_board(), max_retries, retry_failed, say)
        labels = {s.uid: s.label for s in specs}
        for s in plan.todo:
            tasks.submit(s)
        last_line = 0.0
        # a signal is raised between two polls, never inside Ray's own calls (which cannot pass it on)
        deferring.enter_context(signals.deferred_signals())
        while tasks.inflight:
            signals.raise_pending()
            ready, _ = ray.wait(list(tasks.inflight), num_returns=len(tasks.inflight), timeout=1.0)
            for ref in ready:
                tasks.collect(ref)
            now = time.time()
            if controller is not None and tasks.inflight:
                full = tasks.snapshot()
                tasks.stop(controller(full) or {}, full)
            if monitor is not None or now - last_line >= interval_s or not tasks.inflight:
                snap = tasks.snapshot()
                inflight_keys = {s.uid for s, _, _ in tasks.inflight.values()}
                running = {
                    k: v for k, v in snap.items() if k in inflight_keys and v.get("state") == "running"
                }
                if monitor is not None:
                    monitor(running)
                if now - last_line >= interval_s and tasks.inflight:
                    pending = sum(s.t_max for s, _, _ in tasks.inflight.values() if s.uid not in running)
                    failed = sum(1 for o in outcomes.values() if not o.ok)
                    st = progress.summarize(
                        title, len(specs), len(outcomes), failed, running, pending, labels, now - t0
                    )
                    say(st.line)
                    last_line = now
    except (KeyboardInterrupt, Terminated) as exc:
        why = exc.name if isinstance(exc, Terminated) else "Ctrl-C"
        if tasks is not None:
            tasks.interrupt(why)
        say(
            f"[{title}] interrupted ({why}): run the same command again to resume (finished runs are skipped, "
            "unfinished ones resume from their checkpoints)"
        )
        raise
    finally:
        deferring.close()
        if started:
            ray.shutdown()
    return SweepResult([outcomes[s.uid] for s in specs], time.time() - t0)


def print_summary(result: SweepResult, title: str, out=None) -> None:
    out = out or sys.stdout
    counts: dict[str, int] = {}
    for o in result.outcomes:
        counts[o.status] = counts.get(o.status, 0) + 1
    parts = ", ".join(f"{n} {k.lower()}" for k, n in sorted(counts.items()))
    print(
        f"[{title}] summary: {len(result.outcomes)} runs in {progress.fmt_duration(result.seconds)}: {parts}",
        file=out,
    )
    for o in result.failed:
        rid = f" (MLflow run {o.run_id})" if o.run_id else ""
        print(f"  {o.status:<8} {o.spec.label}{rid}: {o.reason}", file=out)
    n_held = counts.get("HELD", 0)
    if n_held:
        print(
            f"[{title}] {n_held} run(s) were being trained by another process on this store and were left to "
            "it; run the same command again once it is done to pick them up here",
            file=out,
        )
    if result.failed:
        print(
            f"[{title}] {len(result.failed)} run(s) failed; fix the cause and run the same command again "
            "(finished runs are skipped; `--retry-failed` trains diverged runs again)",
            file=out,
        )
    out.flush()


@dataclass(frozen=True)
class Selection:
    """A part of the declared runs (``mask reproduce --series ... --seeds ...``): the runs of the named series
    (their labels as the plan prints them, e.g. ``MASK (K=2)``) and seeds, so that one experiment's runs can be
    split between machines or sessions with the run keys of the file itself. The runs train in the order the
    series are named (the order of priority), not the files' order. Empty: every run. A selection trains runs
    only; the robustness evaluations are left to a command without one."""

    NOTE = "selected runs only (--series/--seeds): the robustness evaluations are not made"

    series: tuple[str, ...] = ()
    seeds: tuple[int, ...] = ()

    def __bool__(self) -> bool:
        return bool(self.series or self.seeds)

    def apply(self, specs: list[RunSpec]) -> list[RunSpec]:
        """The specs selected; ``ExperimentError`` for a series or seed that no file declares (nothing runs)."""
        if self.series:
            declared = list(dict.fromkeys(s.series for s in specs))
            missing = [x for x in self.series if x not in declared]
            if missing:
                raise ExperimentError(f"no series {missing} in the files; their series: {declared}")
            # in the order the series are named (a user lists them by priority; Ray starts tasks in the order
            # they are submitted), each series' runs in the files' order
            rank = {x: i for i, x in enumerate(dict.fromkeys(self.series))}
            specs = sorted((s for s in specs if s.series in rank), key=lambda s: rank[s.series])
        if self.seeds:
            declared_seeds = sorted({s.seed for s in specs})
            missing_seeds = [x for x in self.seeds if x not in declared_seeds]
            if missing_seeds:
                raise ExperimentError(
                    f"seed(s) {missing_seeds} not declared by the selected series; their seeds: {declared_seeds}"
                )
            specs = [s for s in specs if s.seed in self.seeds]
        return specs


def read_files(
    files: Sequence[str | os.PathLike], profile: str, selection: Selection | None = None
) -> tuple[list[RunSpec], list[Path]]:
    """(the runs of the training files, the robustness files) among ``files`` under ``profile``, every file
    read and checked (``ExperimentError`` names the first bad one) before anything starts. With a
    ``selection``, only the runs it selects and no robustness files."""
    kinds = {Path(f): robustness.file_kind(f) for f in files}
    unknown = {str(f): k for f, k in kinds.items() if k not in ("training", robustness.KIND)}
    if unknown:
        raise ExperimentError(f"unknown experiment kind(s) {unknown}; known: training, {robustness.KIND}")
    evaluations = [f for f, k in kinds.items() if k == robustness.KIND]
    specs = expand_files([f for f, k in kinds.items() if k == "training"], profile)
    for f in evaluations:
        robustness.plan(robustness.load(f), profile)
    if selection:
        return selection.apply(specs), []
    return specs, evaluations


def sweep(
    files: Sequence[str | os.PathLike],
    profile: str,
    *,
    address: str | None = None,
    max_retries: int = DEFAULT_MAX_RETRIES,
    num_cpus: int | None = None,
    title: str | None = None,
    retry_failed: bool = False,
    selection: Selection | None = None,
) -> int:
    """Run the declared experiment files under ``profile`` (only the runs of ``selection``, if given); returns
    the exit code (0 ok, 1 a run failed, 2 bad input)."""
    title = title or f"{profile}"
    try:
        specs, evaluations = read_files(files, profile, selection)
    except ExperimentError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if selection:
        print(f"[{title}] {Selection.NOTE}", flush=True)
    code = 0
    if specs:
        try:
            with signal_handlers((signal.SIGTERM,)):  # the driver: stop the runs in flight, then end
                result = run_specs(
                    specs,
                    title=title,
                    address=address,
                    max_retries=max_retries,
                    num_cpus=num_cpus,
                    retry_failed=retry_failed,
                )
        except KeyboardInterrupt:
            return 130
        except Terminated as exc:
            return exc.exit_code
        except store.TrackingError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print_summary(result, title)
        code = result.exit_code
    if evaluations:
        code = max(code, robustness.run_files(evaluations, profile))
    return code


def reproduce(
    profile: str = "quick",
    address: str | None = None,
    max_retries: int = DEFAULT_MAX_RETRIES,
    files: Sequence[str | os.PathLike] | None = None,
    num_cpus: int | None = None,
    retry_failed: bool = False,
    selection: Selection | None = None,
) -> int:
    """``mask reproduce``: the paper's manifest (``experiments.manifest``: the experiment files, then the
    evaluations of their trained runs) under ``profile`` (quick | short | paper | ...); with a ``selection``,
    only its runs."""
    files = list(files) if files else [e.path for e in manifest()]
    return sweep(
        files,
        profile,
        address=address,
        max_retries=max_retries,
        num_cpus=num_cpus,
        title=f"reproduce {profile}",
        retry_failed=retry_failed,
        selection=selection,
    )
