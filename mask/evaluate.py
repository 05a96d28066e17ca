"""``mask eval``: load a trained policy, evaluate it greedily under the conditions you choose, watch an episode.

``RUN`` is an MLflow run id, a run key (``mask.run_key``), or a path to a ``model.pt`` / ``checkpoint.pt``. The
networks are rebuilt from the run's logged config (``config.json``, or the config inside ``model.pt``) with the
evaluation overrides applied (``--erasure P``, ``--set env.<param>=...``, ``--episodes N``), their weights
loaded, and the policy evaluated greedily with the paper's test protocol by default (100 episodes on Hallway
Group, 10 on MACF), on its own seeds (``--seed S``): training is never resumed and nothing of the training run
changes. The metrics are printed and logged as an evaluation run, a child of the training run
(``mlflow.parentRunId``, tag ``mask.eval_of``), in the training run's experiment, with the rendered episode
(``--render ansi``: a text transcript; ``gif``: an animation showing the agents and, for scheduled channels,
who transmitted at each step) as an artifact.

Evaluating under conditions the policy was not trained on is the point: a MASK policy trained on a perfect
channel evaluated at erasure p = 0.7, 0.5, 0.3; a Hallway Group policy on other corridor lengths.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from unittest import mock
from urllib.parse import unquote, urlparse

import numpy as np
import torch

from mask import config, envs, paths, schema, store, tracking, versions
from mask.checkpoint import CHECKPOINT_NAME, PREVIOUS_NAME, verify
from mask.policy import POLICY_ARTIFACT, POLICY_SUFFIX, PolicyError, read_policy
from mask.tracked_run import episode_trace
from mask.train import Trainer

EVAL_INDEX_BASE = 2 * 10**6  # evaluation indices of `mask eval` (the training grid uses 0.., the trace 10**6)
RENDERS = ("none", "ansi", "gif")


class EvalError(ValueError):
    """Bad input to ``mask eval``: the message is one line naming the problem."""


class NoWeightsError(EvalError):
    """A FINISHED run whose weights the store does not have (imported from a run file that carried none)."""


@dataclass
class Source:
    config: dict[str, Any]
    learner_state: dict[str, Any] | None  # every network of the learner (model.pt, a checkpoint) ...
    run: Any | None  # the MLflow training run, if known
    where: str
    controller_state: dict[str, Any] | None = None  # ... or the acting networks only (a policy file)


def _load_torch(path: Path) -> dict:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises several types for garbage
        raise EvalError(f"{path} is not a readable model or checkpoint ({type(exc).__name__})") from None
    if not isinstance(state, dict) or "learner" not in state:
        raise EvalError(f"{path} holds no trained networks (no 'learner' entry)")
    return state


def _run_by_key(run_key: str):
    c = store.client()
    ids = [e.experiment_id for e in store.retry(c.search_experiments)]
    runs = (
        tracking.search_runs(
            ids,
            f"tags.`{schema.TAG_RUN_KEY}` = '{run_key}' and tags.`{schema.TAG_ROLE}` != 'eval'",
            max_results=50,
        )
        if ids
        else []
    )
    finished = [r for r in runs if r.info.status == "FINISHED"]
    return (finished or runs or [None])[0]


def load_source(ref: str) -> Source:
    """The config and weights of ``ref`` (run id, run key, or a model/checkpoint path)."""
    path = Path(ref)
    if path.name.endswith(POLICY_SUFFIX) or path.name == POLICY_ARTIFACT:
        if not path.is_file():
            raise EvalError(f"no such policy file: {path}")
        return _policy_source(path.read_bytes(), None, str(path))
    if path.suffix == ".pt" or path.exists():
        if not path.is_file():
            raise EvalError(f"no such model or checkpoint file: {path}")
        if (
            path.name in (CHECKPOINT_NAME, PREVIOUS_NAME) and verify(path) is False
        ):  # a checkpoint whose folder records the digests it was written with
            raise EvalError(
                f"checkpoint {path} is corrupt: its SHA-256 is not the one recorded when it was written"
            )
        state = _load_torch(path)
        cfg = state.get("config")
        run = None
        if cfg is None:  # a training checkpoint: the config is the run's (its folder is the run key)
            run = _run_by_key(str(state.get("run_key", path.parent.name)))
            if run is None:
                raise EvalError(
                    f"{path} is a checkpoint of run key {state.get('run_key')!r}, which no MLflow run "
                    "in this store has: its config is unknown"
                )
            cfg = _logged_config(run)
        return Source(cfg, state["learner"], run, str(path))
    c = store.client()
    run = None
    if re.fullmatch(r"[0-9a-f]{32}", ref):
        from mlflow.exceptions import MlflowException

        try:
            run = store.retry(c.get_run, ref)
        except MlflowException:
            run = None
    if run is None and re.fullmatch(r"[0-9a-f]{16}", ref):
        run = _run_by_key(ref)
    if run is None:
        raise EvalError(
            f"unknown run {ref!r}: not an MLflow run id, a run key or a model file in {store.tracking_uri()}"
        )
    names = {f.path for f in store.retry(c.list_artifacts, run.info.run_id)}
    if "model.pt" not in names and POLICY_ARTIFACT in names:  # an imported run: its policy travelled with it
        with tempfile.TemporaryDirectory() as tmp:
            local = Path(store.retry(c.download_artifacts, run.info.run_id, POLICY_ARTIFACT, tmp))
            return _policy_source(local.read_bytes(), run, f"run {run.info.run_id}")
    if "model.pt" not in names:
        if run.info.status == "FINISHED":
            raise NoWeightsError(
                f"run {run.info.run_id} ({run.info.run_name}, FINISHED) has no weights: it was imported from "
                "a run file exported without them (before policies travelled with their runs); train it again "
                "(`mask reproduce`) or import a run file that carries its policy"
            )
        raise EvalError(
            f"run {run.info.run_id} ({run.info.run_name}, {run.info.status}) has no model.pt: "
            "it has not finished training"
        )
    with tempfile.TemporaryDirectory() as tmp:
        local = Path(store.retry(c.download_artifacts, run.info.run_id, "model.pt", tmp))
        state = _load_torch(local)
    return Source(state.get("config") or _logged_config(run), state["learner"], run, f"run {run.info.run_id}")


def _policy_source(data: bytes, run, where: str) -> Source:
    try:
        state = read_policy(data, where)
    except PolicyError as exc:
        raise EvalError(str(exc)) from None
    return Source(state["config"], None, run, where, controller_state=state["controller"])


def _logged_config(run) -> dict:
    c = store.client()
    with tempfile.TemporaryDirectory() as tmp:
        try:
            local = store.retry(c.download_artifacts, run.info.run_id, "config.json", tmp)
        except Exception:  # noqa: BLE001
            raise EvalError(f"run {run.info.run_id} has no config.json artifact") from None
        return json.loads(Path(local).read_text())


def build(source: Source, overrides: dict[str, Any]):
    """A Trainer for the evaluation config with the source's weights loaded; raises EvalError."""
    base = {k: v for k, v in source.config.items() if k in config.RunConfig.__dataclass_fields__}
    env, params = base.get("env", "hallway_group"), dict(base.get("env_params", {}))
    new_params = {**params, **{k[4:]: v for k, v in overrides.items() if k.startswith("env.")}}
    try:
        a, b = envs.spec(env, **params), envs.spec(env, **new_params)
    except (TypeError, ValueError) as exc:
        raise EvalError(f"bad environment parameters for '{env}': {exc}") from None
    for what in ("n_agents", "obs_dim", "n_actions", "state_dim"):
        if getattr(a, what) != getattr(b, what):
            raise EvalError(
                f"the evaluation environment changes {what} ({getattr(a, what)} -> {getattr(b, what)}): "
                "the trained networks cannot act in it"
            )
    try:
        cfg = config.resolve({**base, **overrides})
    except config.ConfigError as exc:
        raise EvalError(str(exc)) from None
    trainer = Trainer(cfg)
    try:
        if source.learner_state is not None:
            trainer.learner.load_state_dict(source.learner_state)
        else:  # acting needs the controller only; the rest of the learner stays as built
            trainer.learner.mac.load_state_dict(source.controller_state)
    except (RuntimeError, KeyError) as exc:
        first = str(exc).strip().splitlines()[0]
        raise EvalError(f"the model in {source.where} does not match its config: {first[:200]}") from None
    return trainer


def evaluate(
    ref: str,
    *,
    episodes: int | None = None,
    seed: int = 0,
    erasure: float | None = None,
    env_overrides: dict[str, Any] | None = None,
    render: str = "none",
    log: bool = True,
    out_dir: Path | None = None,
    experiment: str | None = None,
    tags: dict[str, str] | None = None,
) -> dict[str, Any]:
    """Evaluate ``ref`` greedily; returns {"metrics", "run_id" (the evaluation run), "artifact", "config"}.

    The evaluation run goes to the training run's experiment as its child, or to ``experiment`` when given
    (then linked by the tag ``mask.eval_of`` only: MLflow's parent/child view does not cross experiments);
    ``tags`` are set on it last (a robustness experiment's series, seed, budget and setting)."""
    if render not in RENDERS:
        raise EvalError(f"--render must be one of {', '.join(RENDERS)}, got {render!r}")
    for key in env_overrides or {}:
        if not key.startswith("env."):
            raise EvalError(f"--set takes environment parameters only (env.<name>=value), got {key!r}")
    overrides: dict[str, Any] = dict(env_overrides or {})
    if episodes is not None:
        if episodes < 1:
            raise EvalError(f"--episodes must be >= 1, got {episodes}")
        overrides["test_episodes"] = episodes
    if erasure is not None:
        overrides["erasure_p"] = erasure
    with mock.patch.dict(os.environ, {"MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR": "false"}):
        source = load_source(ref)
    trainer = build(source, overrides)
    cfg = trainer.cfg
    index = EVAL_INDEX_BASE + int(seed)
    result = trainer.evaluate(index=index, trace=render != "none")
    metrics = {k: float(v) for k, v in result.items() if isinstance(v, float)}
    with contextlib.ExitStack() as stack:
        artifact, temporary = None, False
        if render != "none":
            trace = episode_trace(trainer, result["trace_steps"])
            if out_dir is None and log:  # kept as the evaluation run's artifact only: no folder left behind
                out_dir = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="mask-eval-")))
                temporary = True
            elif out_dir is None:
                out_dir = paths.project_home() / "renders"
            out_dir = Path(out_dir)
            out_dir.mkdir(parents=True, exist_ok=True)
            artifact = (render_gif if render == "gif" else render_ansi)(trace, out_dir)
        run_id = None
        if log:
            run_id = _log(source, cfg, overrides, seed, metrics, artifact, experiment, tags)
            if temporary:
                artifact = _stored_artifact(run_id, artifact.name)
    return {"metrics": metrics, "run_id": run_id, "artifact": artifact, "config": cfg}


def _stored_artifact(run_id: str, name: str) -> Path | str:
    """Where the evaluation run keeps its rendered episode: a local path when the artifact store is a folder,
    else its URI."""
    uri = tracking.get_run(run_id).info.artifact_uri.rstrip("/") + f"/render/{name}"
    if uri.startswith("file:"):
        return Path(unquote(urlparse(uri).path))
    return uri


def _log(
    source: Source,
    cfg,
    overrides: dict[str, Any],
    seed: int,
    metrics: dict[str, float],
    artifact: Path | None,
    experiment: str | None = None,
    extra_tags: dict[str, str] | None = None,
) -> str:
    train_run = source.run
    if experiment is not None:
        exp_id = tracking.get_or_create_experiment(experiment)
    else:
        exp_id = train_run.info.experiment_id if train_run else tracking.get_or_create_experiment("eval")
    tags = {
        schema.TAG_ROLE: "eval",
        schema.TAG_ALGO: cfg.algo,
        schema.TAG_ENV: cfg.env,
        schema.TAG_SEED: str(seed),
        schema.TAG_ERASURE: repr(float(cfg.erasure_p)),
        schema.TAG_RUN_KEY: config.run_key(cfg),
        **versions.run_tags(cfg),
        "mask.eval_source": source.where,
    }
    if train_run is not None:
        tags[schema.TAG_EVAL_OF] = train_run.info.run_id
        if exp_id == train_run.info.experiment_id:
            tags["mlflow.parentRunId"] = train_run.info.run_id
        for k in (schema.TAG_SERIES, schema.TAG_EXPERIMENT, schema.TAG_PROFILE, schema.TAG_K):
            if k in train_run.data.tags:
                tags[k] = train_run.data.tags[k]
    tags.update(extra_tags or {})
    name = f"eval-{cfg.algo}-{cfg.env}-p{cfg.erasure_p:g}-s{seed}"
    run_id = tracking.create_run(exp_id, name, tags)
    tracking.log_params(
        run_id,
        {
            "eval.overrides": json.dumps(overrides, sort_keys=True),
            "eval.seed": seed,
            "eval.episodes": cfg.test_episodes,
        },
    )
    tracking.log_metrics(run_id, metrics, step=0)
    if artifact is not None:
        tracking.log_artifact(run_id, artifact, "render")
    tracking.set_terminated(run_id, "FINISHED")
    return run_id


# ---- rendering ------------------------------------------------------------------------------------------


def render_ansi(trace: dict, out_dir: Path) -> Path:
    """A text transcript: one line per step with each agent's observation, action, and channel flags."""
    lines = [
        (
            f"{trace['algo']} on {trace['env']}: {trace['n_steps']} steps, K={trace.get('k')}, "
            f"erasure p={trace.get('erasure_p')}, return {sum(trace['rewards']):.3g}"
        ),
        "legend: agent i = obs / action; [T] transmitted, [s] scheduled but erased, [ ] silent",
    ]
    for t in range(trace["n_steps"]):
        cells = []
        for i in range(trace["n_agents"]):
            flag = " "
            if trace.get("transmit") is not None:
                flag = "T" if trace["transmit"][t][i] else ("s" if trace["scheduled"][t][i] else " ")
            obs = ",".join(f"{x:g}" for x in trace["obs"][t][i])
            cells.append(f"{i}:[{flag}] ({obs}) a={trace['actions'][t][i]}")
        lines.append(f"t={t:3d}  " + "  ".join(cells) + f"  r={trace['rewards'][t]:.3g}")
    path = out_dir / "episode.txt"
    path.write_text("\n".join(lines) + "\n")
    return path


def render_gif(trace: dict, out_dir: Path, fps: int = 4) -> Path:
    """An animated GIF: the agents (Hallway Group: position in their corridor; MACF: the cars on the road),
    filled when they transmitted at that step, ringed when scheduled but erased."""
    from matplotlib.animation import FuncAnimation, PillowWriter
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from mask.reports import style

    n, steps = trace["n_agents"], trace["n_steps"]
    obs = np.asarray(trace["obs"], dtype=float)
    macf = trace["env"] == "macf" and trace.get("positions") is not None
    xs = np.asarray(trace["positions"], dtype=float) if macf else obs[:, :, 0]
    fig = Figure(figsize=(5.0, 0.5 + 0.45 * n))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.set_xlim(min(0.0, xs.min()) - 0.5, xs.max() + 0.5)
    ax.set_ylim(-0.7, n - 0.3)
    ax.set_yticks(range(n))
    ax.set_yticklabels([f"agent {i}" for i in range(n)])
    ax.set_xlabel("position" if macf else "distance to the corridor's end")
    colour = style.color(trace["algo"])
    dots = ax.scatter(xs[0], range(n), s=120, edgecolors=colour, facecolors="none", linewidths=2)
    title = ax.set_title("")

    def frame(t: int):
        face = ["none"] * n
        if trace.get("transmit") is not None:
            face = [colour if trace["transmit"][t][i] else "none" for i in range(n)]
        dots.set_offsets(np.column_stack([xs[t], np.arange(n)]))
        dots.set_facecolors(face)
        sent = sum(bool(x) for x in trace["transmit"][t]) if trace.get("transmit") is not None else 0
        title.set_text(
            f"{trace['algo']} on {trace['env']}  t={t}  transmitted {sent}/{n}  "
            f"reward {trace['rewards'][t]:.3g}"
        )
        return dots, title

    anim = FuncAnimation(fig, frame, frames=steps, blit=False)
    path = out_dir / "episode.gif"
    anim.save(path, writer=PillowWriter(fps=fps))
    return path
