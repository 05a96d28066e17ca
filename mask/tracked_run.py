"""The MLflow run of a training run: ``train(cfg, ...)`` records one ``Trainer`` run (``mask.train``) in MLflow.

`train(cfg, ...)` is idempotent: a FINISHED run with the same run key in the experiment is skipped, an
unfinished one resumes from its last checkpoint into the same MLflow run (metrics it had already logged are
not logged twice), a deterministic failure (divergence) is reported again without rerunning (unless
`retry_failed`). Only one process trains a run key at a time: the run's lease (`leases.lease`) is held while it
trains, and a second process asking for the same run key gets status HELD at once.

A run's MLflow record: tags (``run_tags``: algorithm, environment, K, seed, run key, results version and the
components it is read from, numerics (``mask.versions``; a run resumed under other numerics names both), git
commit, package versions), parameters (``flat_params``: the resolved config, environment parameters as ``env.<name>``),
the ``config.json`` artifact, every metric with step = t_env, and at the end the trained networks
(``model.pt``) and one traced greedy episode (``episode_trace``, the ``mask.traces`` format).

Stopping: ``request_stop(experiment, key, reason)`` writes a file beside the run's checkpoint; the running
trainer checkpoints and ends its MLflow run KILLED with the reason (status STOPPED, resumable).

Signals (``signal_handlers``, installed by ``mask train`` and by every sweep worker): SIGTERM (what a cluster
scheduler or Ray sends before it kills a process) and, in ``mask train``, SIGINT (Ctrl-C) raise ``Terminated``.
While the training loop runs the signal is only noted and raised at the next safe point (between two steps, at
the trainer's progress callback, at most a couple of seconds later), so the checkpoint then written is the
state of a whole step and the run resumes exactly. Anywhere else it is raised at once. Either way the MLflow
run ends KILLED with the signal and t_env as its reason, and the caller exits 128 + the signal number.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mask import envs, leases, schema, store, tracking, versions
from mask.checkpoint import CHECKPOINT_NAME, CHECKPOINT_VERSION, checkpoint_dir, resume_state, save_checkpoint
from mask.config import RunConfig, run_key
from mask.learner import DivergenceError
from mask.provenance import git_commit, package_versions
from mask.registry import get as get_algorithm
from mask.signals import Terminated, deferred_signals, raise_pending
from mask.traces import TRACE_ARTIFACT, make_trace
from mask.train import Callbacks, Progress, Trainer

TRACE_EVAL_INDEX = 10**6  # evaluation index of the traced episode (its own seed, outside the test series)
STOP_NAME = "STOP"  # a stop request beside the run's checkpoint: its text is the reason
STOP_POLL_S = 2.0


@dataclass
class RunResult:
    run_id: str
    run_key: str
    status: str  # FINISHED | FAILED | SKIPPED | STOPPED (the driver asked; KILLED, resumable) | HELD (another process is training this run key)
    metrics: dict[str, float] = field(default_factory=dict)
    reason: str | None = None


class RunStopped(Exception):
    """The driver asked the run to stop (e.g. the seeds of a pruned Optuna trial): see ``request_stop``."""


def request_stop(experiment: str, key: str, reason: str) -> Path:
    """Ask the run (experiment, run key) to stop: it checkpoints, ends its MLflow run KILLED with the reason
    and returns STOPPED (resumable). A file beside its checkpoint (shared storage on a cluster, as retries
    need) rather than a Ray call: a worker never blocks on Ray to learn about it. Requests older than the
    run's start are ignored."""
    path = checkpoint_dir(experiment, key) / STOP_NAME
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(reason)
    os.replace(tmp, path)
    return path


def _stop_watch(path: Path, progress: Callable[[Progress], None] | None) -> Callable[[Progress], None]:
    """The trainer's progress callback, raising RunStopped when a stop request newer than now appears."""
    started, last = time.time(), [0.0]

    def watch(p: Progress) -> None:
        raise_pending()  # a signal noted since the last call: end the run here, between two steps
        if progress is not None:
            progress(p)
        now = time.time()
        if now - last[0] < STOP_POLL_S:
            return
        last[0] = now
        try:
            if path.stat().st_mtime >= started - 1.0:
                reason = path.read_text().strip() or "stop requested"
                path.unlink(missing_ok=True)
                raise RunStopped(reason)
        except FileNotFoundError:
            return

    return watch


# ---- what a run records --------------------------------------------------------------------------------


def run_tags(cfg: RunConfig, key: str) -> dict[str, str]:
    uses_k = get_algorithm(cfg.algo).uses_k
    tags = {
        schema.TAG_ALGO: cfg.algo,
        schema.TAG_ENV: cfg.env,
        schema.TAG_K: str(cfg.k_effective) if uses_k else "n/a",
        schema.TAG_N_AGENTS: str(cfg.n_agents),
        schema.TAG_SEED: str(cfg.seed),
        schema.TAG_ERASURE: repr(float(cfg.erasure_p)),
        schema.TAG_PROFILE: cfg.profile,
        schema.TAG_RUN_KEY: key,
        schema.TAG_GIT_COMMIT: git_commit(),
        schema.TAG_ROLE: "run",
        **versions.run_tags(cfg),
    }
    tags.update({schema.TAG_VERSIONS_PREFIX + k: v for k, v in package_versions().items()})
    return tags


def run_name(cfg: RunConfig) -> str:
    k = f"-k{cfg.k_effective}" if get_algorithm(cfg.algo).uses_k else ""
    p = f"-p{cfg.erasure_p:g}" if cfg.erasure_p < 1 else ""
    return f"{cfg.algo}{k}{p}-{cfg.env}-s{cfg.seed}"


def flat_params(cfg: RunConfig) -> dict[str, str]:
    out = {}
    for k, v in cfg.to_dict().items():
        if k == "env_params":
            spec = envs.spec(cfg.env, **cfg.env_params)
            for pk, pv in spec.params.items():
                out[f"env.{pk}"] = json.dumps(pv) if not isinstance(pv, str) else pv
        else:
            out[k] = v
    return out


def episode_trace(trainer: Trainer, steps: list[dict]) -> dict:
    """The ``mask.traces`` dict of one evaluated episode (``evaluate(..., trace=True)["trace_steps"]``);
    the environment adds its own fields (``BatchedEnv.trace_fields``: MACF's positions, speeds, step length)."""

    cfg = trainer.cfg
    state = np.array([s["state"] for s in steps])
    return make_trace(
        env=cfg.env,
        algo=cfg.algo,
        obs=np.array([s["obs"] for s in steps]),
        actions=np.array([s["actions"] for s in steps]),
        rewards=np.array([s["reward"] for s in steps]),
        scores=None if steps[0]["scores"] is None else np.array([s["scores"] for s in steps]),
        scheduled=np.array([s["scheduled"] for s in steps]),
        transmit=np.array([s["transmit"] for s in steps]),
        t_env=trainer.counters.t_env,
        seed=cfg.seed,
        k=cfg.k_effective if trainer.uses_k else None,
        erasure_p=cfg.erasure_p,
        **trainer.eval_env.trace_fields(state),
    )


# ---- the entry point -----------------------------------------------------------------------------------


def train(
    cfg: RunConfig,
    experiment: str = schema.DEFAULT_EXPERIMENT,
    tags: dict[str, str] | None = None,
    progress: Callable[[Progress], None] | None = None,
    callbacks: Callbacks | None = None,
    retry_failed: bool = False,
    from_checkpoint: str = "latest",
) -> RunResult:
    """Run (or resume, or skip) one training run and record it in MLflow. See the module doc.

    The run is trained under its lease (``leases.lease``: an exclusive lock on ``runs/leases/<run key>.lock``):
    if another process holds it (another sweep is training the same run key), nothing is done and the result
    has status HELD. ``retry_failed``: a run that FAILED by diverging is trained again (resumed from its last
    checkpoint into the same MLflow run, its failure tag removed) instead of being reported as failed.
    ``from_checkpoint``: which checkpoint an unfinished run resumes from (``checkpoint.resume_state``: latest,
    previous, none); a damaged one is a CheckpointError and nothing is changed."""
    key = run_key(cfg)
    ckpt_path = checkpoint_dir(experiment, key) / CHECKPOINT_NAME  # validates the experiment name first
    store.ensure_store()
    client = store.client()
    exp_id = tracking.get_or_create_experiment(experiment)
    with leases.lease(key, note=f"experiment {experiment}") as held:
        if not held:
            return RunResult(
                "",
                key,
                "HELD",
                {},
                f"being trained by another process ({leases.lease_holder(key) or 'unknown'})",
            )
        return _train_leased(
            cfg, key, exp_id, ckpt_path, client, tags, progress, callbacks, retry_failed, from_checkpoint
        )


def _train_leased(
    cfg: RunConfig,
    key: str,
    exp_id: str,
    ckpt_path: Path,
    client,
    tags: dict[str, str] | None,
    progress,
    callbacks,
    retry_failed: bool,
    from_checkpoint: str = "latest",
) -> RunResult:
    run = tracking.find_run(exp_id, key)
    if run is not None and run.info.status == "FINISHED":
        metrics = {k: v for k, v in run.data.metrics.items() if k.startswith(schema.TEST_PREFIX)}
        return RunResult(run.info.run_id, key, "SKIPPED", metrics)
    if run is not None and run.info.status == "FAILED" and not retry_failed:
        reason = run.data.tags.get(schema.TAG_FAILURE, "")
        if reason.startswith("diverged"):
            return RunResult(run.info.run_id, key, "FAILED", {}, reason)

    trainer = Trainer(cfg, callbacks)  # validates the environment before anything is recorded
    floor: dict[str, int] = {}  # per metric: the last step already in MLflow (resume: never log twice)
    if run is not None:
        run_id = run.info.run_id
        state = resume_state(ckpt_path, from_checkpoint)  # a damaged file: one line, nothing changed
        if state is not None:
            trainer.load_state_dict(state)
        for k in run.data.metrics:
            steps = tracking.metric_steps(run_id, k, c=client)
            if steps:
                floor[k] = max(steps)
        if schema.TAG_FAILURE in run.data.tags:  # a failed run tried again: the old reason no longer holds
            store.retry(client.delete_tag, run_id, schema.TAG_FAILURE)
        numerics = versions.resumed_numerics(run.data.tags.get(schema.TAG_NUMERICS))
        tracking.set_tags(run_id, {**versions.run_tags(cfg), schema.TAG_NUMERICS: numerics}, c=client)
        store.retry(client.update_run, run_id, status="RUNNING")
    else:
        all_tags = run_tags(cfg, key)
        all_tags.update(tags or {})
        run_id = tracking.create_run(exp_id, run_name(cfg), all_tags, c=client)
        tracking.log_params(run_id, flat_params(cfg), c=client)
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "config.json"
            path.write_text(json.dumps(cfg.to_dict(), indent=2, sort_keys=True))
            tracking.log_artifact(run_id, path, c=client)
    if tags:
        tracking.set_tags(run_id, tags, c=client)

    def log(metrics: dict[str, Any], step: int) -> None:
        clean = {
            k: float(v) for k, v in metrics.items() if isinstance(v, (int, float)) and step > floor.get(k, -1)
        }
        if clean:
            tracking.log_metrics(run_id, clean, step, c=client)

    def checkpoint() -> None:
        save_checkpoint(trainer.state_dict(), ckpt_path)

    try:
        with deferred_signals():
            final = trainer.run(log, checkpoint, _stop_watch(ckpt_path.parent / STOP_NAME, progress))
            raise_pending()
        checkpoint()
        _log_final_artifacts(trainer, run_id, client)
    except DivergenceError as exc:
        reason = f"diverged at t_env={trainer.counters.t_env}: {exc}"
        tracking.set_terminated(run_id, "FAILED", reason, c=client)
        return RunResult(run_id, key, "FAILED", {}, reason)
    except RunStopped as exc:  # the driver asked for it (a pruned trial): keep what was done, resumable
        checkpoint()
        reason = f"stopped at t_env={trainer.counters.t_env}: {exc}"
        tracking.set_tags(run_id, {schema.TAG_STOPPED_AT: str(trainer.counters.t_env)}, c=client)
        tracking.set_terminated(run_id, "KILLED", reason, c=client)
        return RunResult(run_id, key, "STOPPED", {"t_env": float(trainer.counters.t_env)}, reason)
    except Terminated as exc:
        at = trainer.counters.t_env
        with deferred_signals():  # a second signal must not cut the checkpoint or the status short
            if exc.safe:
                checkpoint()
                tracking.set_tags(run_id, {schema.TAG_STOPPED_AT: str(at)}, c=client)
            kept = "checkpoint written" if exc.safe else "last checkpoint kept"
            tracking.set_terminated(
                run_id, "KILLED", f"terminated by {exc.name} at t_env={at} ({kept})", c=client
            )
        raise
    except KeyboardInterrupt:
        tracking.set_terminated(run_id, "KILLED", "interrupted", c=client)
        raise
    except BaseException as exc:
        tracking.set_terminated(run_id, "FAILED", f"{type(exc).__name__}: {exc}", c=client)
        raise
    tracking.set_terminated(run_id, "FINISHED", c=client)
    return RunResult(run_id, key, "FINISHED", {k: v for k, v in final.items() if isinstance(v, float)})


def _log_final_artifacts(trainer: Trainer, run_id: str, client) -> None:
    """The trained networks (no buffer) and one traced greedy episode (`mask.traces` format)."""

    cfg = trainer.cfg
    with tempfile.TemporaryDirectory() as tmp:
        model = Path(tmp) / "model.pt"
        torch.save(
            {"version": CHECKPOINT_VERSION, "config": cfg.to_dict(), "learner": trainer.learner.state_dict()},
            model,
        )
        tracking.log_artifact(run_id, model, c=client)
    steps = trainer.evaluate(index=TRACE_EVAL_INDEX, trace=True)["trace_steps"]
    store.retry(client.log_dict, run_id, episode_trace(trainer, steps), TRACE_ARTIFACT)
