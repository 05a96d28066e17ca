"""Robustness experiments: trained runs x evaluation settings (``kind = "robustness"`` in ``studies/*.toml``).

A robustness file names a *source* experiment file (for example ``fig2_hallway_group.toml``), the series of it
whose trained policies are evaluated, and one *axis*: a setting the policies were not necessarily trained on,
with the values to evaluate at. Either the channel's ``erasure_p`` (probability that a score reaches the
arbiter) or one environment parameter ``env.<name>`` (for example a Hallway Group corridor length)::

    kind = "robustness"
    experiment = "robustness_erasure"
    source = "fig2_hallway_group.toml"
    from_series = ["MASK (K=4)", "MASK (K=4, p=0.7)"]   # labels of the source file (default: every series)
    metrics = ["test/win_group_mean"]                   # default: the environment's test metrics
    eval_seed = 0                                       # seed of the evaluation episodes (default 0)

    [axis]
    erasure_p = [1.0, 0.9, 0.7, 0.5, 0.3]

    [profiles.short]        # optional: the file runs under every profile of its source (studies/profiles.toml)
    episodes = 100          # greedy episodes per evaluation (default: the source run's test_episodes)

``mask reproduce --profile P FILE`` evaluates, for every FINISHED training run of the source experiment at
profile ``P`` (current results version) and every axis value, the run's final model greedily
(``mask.evaluate``), and logs one evaluation run per (training run, value) into the MLflow experiment named
``experiment``: tags ``mask.eval_of`` (the training run), ``mask.series`` / ``mask.seed`` (the training run's
series and seed), ``mask.budget`` (``P``), ``mask.robustness.axis`` / ``mask.robustness.value`` and
``mask.eval_key`` (a hash of the training run key, the setting, the episode count, the evaluation seed and the
results version; also its ``mask.run_key``, by which ``mask export`` / ``mask import`` know it). An evaluation whose key is already FINISHED is skipped, so the command resumes. Every value of
the axis is evaluated on the same episode seeds (common random numbers): the differences between values are
not diluted by different episode draws.

Evaluations cost seconds (greedy acting, no learning), so they run in the driver process, one after the
other, on a laptop and on a cluster alike; the training runs they need are trained by the same
``mask reproduce`` (training files first). An evaluation whose training run has not finished is not made and
the command exits 1 ("incomplete"), naming what it waits for.

``make figures`` draws each robustness experiment (``mask/reports/robustness.py``): metric against the axis,
one line per series, mean over training seeds with a 95% Student's t interval.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mask import config, currency, envs, experiments, schema, store, tomlfile, tracking, versions

KIND = "robustness"
TAG_AXIS = "mask.robustness.axis"
TAG_VALUE = "mask.robustness.value"
TAG_EVAL_KEY = "mask.eval_key"
TAG_EVAL_SEED = "mask.eval_seed"
TAG_SOURCE_RUN_KEY = "mask.robustness.source_run_key"  # run key of the evaluated training run


class RobustnessError(experiments.ExperimentError):
    """A bad robustness file or request: the message names the file and the offending entry."""


SCHEMA = tomlfile.Schema(
    "experiment file",  # of kind "robustness"
    frozenset(
        {
            "kind",
            "experiment",
            "description",
            "source",
            "from_series",
            "metrics",
            "eval_seed",
            "axis",
            "profiles",
            "reproduce",
        }
    ),
    ("experiment", "source", "axis"),
    RobustnessError,
    profile_keys=frozenset({"episodes"}),
)


@dataclass
class Robustness:
    name: str
    path: Path
    source: experiments.Experiment
    from_series: list[str]
    axis: str  # "erasure_p" or "env.<param>"
    values: list[Any]
    metrics: list[str]
    eval_seed: int
    profiles: dict[str, dict[str, Any]]
    description: str = ""

    @property
    def env(self) -> str:
        return self.source.env


@dataclass
class Task:
    """One evaluation: a training run of the source (by run key) at one axis value."""

    series: str
    seed: int
    run_key: str
    value: Any
    overrides: dict[str, Any]  # what mask.evaluate applies
    episodes: int | None
    eval_key: str

    @property
    def label(self) -> str:
        return f"{self.series} | seed {self.seed} | {self.value!r}"


@dataclass
class Result:
    done: int = 0  # evaluated now
    skipped: int = 0  # already evaluated
    waiting: list[Task] = field(default_factory=list)  # training run not finished
    errors: list[tuple[Task, str]] = field(default_factory=list)
    no_weights: list[Task] = field(default_factory=list)  # training run imported without its weights

    @property
    def exit_code(self) -> int:
        return 2 if self.errors else (1 if self.waiting or self.no_weights else 0)


# ---- files --------------------------------------------------------------------------------------------


def file_kind(path: str | os.PathLike) -> str:
    """``kind`` of a declared experiment file: "training" (the default) or "robustness"."""
    _, data = SCHEMA.read(path)
    return str(data.get("kind", "training"))


def is_robustness(path: str | os.PathLike) -> bool:
    return file_kind(path) == KIND


def declared() -> list[Path]:
    """Every robustness file in ``studies/``."""
    return [p for p in sorted(tomlfile.studies_dir().glob("*.toml")) if is_robustness(p)]


def load(path: str | os.PathLike) -> Robustness:
    path, data = SCHEMA.read(path)
    where = str(path)
    if data.get("kind") != KIND:
        raise RobustnessError(
            f"{where}: not a robustness file (kind = {data.get('kind')!r}, expected {KIND!r})"
        )
    SCHEMA.check(data, path)
    name = SCHEMA.name(data, "experiment", path)
    try:
        beside = path.parent / str(data["source"])  # a source beside the file, else a declared experiment
        source_path = (
            beside.resolve()
            if beside.is_file()
            else tomlfile.find_file(str(data["source"]), experiments.ExperimentError)
        )
        if is_robustness(source_path):
            raise RobustnessError(
                f"{where}: 'source' must be a training experiment file, {source_path} is a robustness file"
            )
        source = experiments.load_experiment(source_path)
    except RobustnessError:
        raise
    except experiments.ExperimentError as exc:
        raise RobustnessError(f"{where}: bad 'source': {exc}") from None
    if source.name == name:
        raise RobustnessError(
            f"{where}: 'experiment' must differ from the source's experiment name ({name!r})"
        )
    labels = source_labels(source)
    chosen = data.get("from_series", labels)
    if not isinstance(chosen, list) or not chosen or not all(isinstance(s, str) for s in chosen):
        raise RobustnessError(
            f"{where}: 'from_series' must be a non-empty list of series labels of the source"
        )
    missing = [s for s in chosen if s not in labels]
    if missing:
        raise RobustnessError(
            f"{where}: 'from_series' names series the source {source.path.name} does not declare: "
            f"{missing}; declared: {labels}"
        )
    axis_table = data["axis"]
    if not isinstance(axis_table, dict):
        raise RobustnessError(
            f"{where}: 'axis' must be a table ([axis] with one key: erasure_p or env.<param>)"
        )
    axis_flat = tomlfile.flatten(axis_table)
    if len(axis_flat) != 1:
        raise RobustnessError(
            f"{where}: [axis] must have exactly one key (erasure_p or env.<param>), got "
            f"{sorted(axis_flat) or 'none'}"
        )
    ((axis, values),) = axis_flat.items()
    if axis != "erasure_p" and not axis.startswith("env."):
        raise RobustnessError(f"{where}: [axis] key must be erasure_p or env.<param>, got {axis!r}")
    if not isinstance(values, list) or not values:
        raise RobustnessError(f"{where}: [axis] {axis} must be a non-empty list of values")
    if len({json.dumps(v, sort_keys=True) for v in values}) != len(values):
        raise RobustnessError(f"{where}: [axis] {axis} has duplicate values: {values}")
    if axis == "erasure_p":
        bad = [
            v for v in values if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 1.0
        ]
        if bad:
            raise RobustnessError(f"{where}: [axis] erasure_p values are probabilities in [0, 1], got {bad}")
        values = [float(v) for v in values]
    metrics = SCHEMA.test_metrics(data.get("metrics", []), "metrics", path)
    if not metrics:
        metrics = list(envs.facts(source.env).headline_tests())
    SCHEMA.reproduce(data, path)
    eval_seed = SCHEMA.integer(data.get("eval_seed", 0), f"{where}: 'eval_seed'", 0, "a non-negative integer")
    profiles = SCHEMA.profiles(data, path)
    for pname, prof in profiles.items():
        if prof.get("episodes") is not None:
            SCHEMA.integer(prof["episodes"], f"{where}: [profiles.{pname}] episodes", 1, "a positive integer")
        if pname not in source.profiles:
            raise RobustnessError(
                f"{where}: [profiles.{pname}] has no counterpart in the source {source.path.name} "
                f"(declared: {', '.join(sorted(source.profiles))})"
            )
    return Robustness(
        name,
        path,
        source,
        list(chosen),
        axis,
        list(values),
        metrics,
        int(eval_seed),
        {k: dict(v) for k, v in profiles.items()},
        str(data.get("description", "")),
    )


def series_algos(source: experiments.Experiment) -> dict[str, str]:
    """label -> algorithm of every series the source file declares (after ``k`` lists expand), in order."""
    out = {}
    for i, raw in enumerate(source.series):
        for e in experiments.series_variants(raw, f"{source.path}: series[{i}]"):
            out[e["label"].strip()] = str(e["algo"])
    return out


def source_labels(source: experiments.Experiment) -> list[str]:
    """The series labels the source file declares (after ``k`` lists expand)."""
    return list(series_algos(source))


def eval_key(run_key: str, axis: str, value: Any, episodes: int | None, eval_seed: int, version: int) -> str:
    """The key of one evaluation; ``version``: the results version of the evaluated config."""
    payload = {
        "run_key": run_key,
        "axis": axis,
        "value": value,
        "episodes": episodes,
        "eval_seed": eval_seed,
        "results_version": version,
    }
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def plan(rob: Robustness, profile: str) -> list[Task]:
    """Every evaluation of ``rob`` at ``profile``; each evaluation config is resolved (and so validated) now."""
    if profile not in rob.source.profiles:
        raise RobustnessError(
            f"{rob.path}: no profile '{profile}' (the source {rob.source.path.name} runs under: "
            f"{', '.join(sorted(rob.source.profiles)) or 'none'})"
        )
    episodes = rob.profiles.get(profile, {}).get("episodes")
    specs = [s for s in experiments.expand(rob.source, profile) if s.series in rob.from_series]
    tasks = []
    for spec in specs:
        for value in rob.values:
            overrides: dict[str, Any] = {rob.axis: value}
            try:
                cfg = config.resolve({**spec.overrides, **overrides})
            except config.ConfigError as exc:
                raise RobustnessError(
                    f"{rob.path}: series '{spec.series}' at {rob.axis} = {value!r}: {exc}"
                ) from None
            if rob.axis == "erasure_p" and cfg.channel not in ("asig", "random"):
                raise RobustnessError(
                    f"{rob.path}: series '{spec.series}' ({cfg.algo}, channel {cfg.channel}) has no "
                    "scheduled channel: erasure_p does not apply to it"
                )
            n = int(episodes or cfg.test_episodes)  # the key holds the effective count, however it was given
            tasks.append(
                Task(
                    spec.series,
                    spec.seed,
                    spec.run_key,
                    value,
                    overrides,
                    n,
                    eval_key(spec.run_key, rob.axis, value, n, rob.eval_seed, versions.results_version(cfg)),
                )
            )
    return tasks


# ---- running ------------------------------------------------------------------------------------------


def finished_sources(rob: Robustness, profile: str) -> dict[str, Any]:
    """run key -> the FINISHED training run of the source experiment at ``profile`` (current version)."""
    c = store.client()
    exp = store.retry(c.get_experiment_by_name, rob.source.name)
    if exp is None:
        return {}
    runs = tracking.search_runs(
        [exp.experiment_id], f"tags.`{schema.TAG_PROFILE}` = '{profile}' and attributes.status = 'FINISHED'"
    )
    out = {}
    for run in runs:
        tags = run.data.tags
        if tags.get(schema.TAG_ROLE) == "eval" or not currency.is_current(tags, run.data.params):
            continue
        out.setdefault(tags.get(schema.TAG_RUN_KEY, ""), run)
    return out


def done_keys(rob: Robustness) -> set[str]:
    """The evaluation keys of ``rob`` already FINISHED in its experiment."""
    c = store.client()
    exp = store.retry(c.get_experiment_by_name, rob.name)
    if exp is None:
        return set()
    runs = tracking.search_runs([exp.experiment_id], "attributes.status = 'FINISHED'")
    return {r.data.tags.get(TAG_EVAL_KEY, "") for r in runs}


def run(path: str | os.PathLike, profile: str, echo: Callable[[str], None] = print) -> Result:
    """Make every missing evaluation of the robustness file ``path`` at ``profile``."""
    import torch

    from mask import evaluate

    rob = load(path)
    tasks = plan(rob, profile)
    tracking.get_or_create_experiment(rob.name)
    sources = finished_sources(rob, profile)
    done = done_keys(rob)
    result = Result()
    todo = []
    for t in tasks:
        if t.eval_key in done:
            result.skipped += 1
        elif t.run_key not in sources:
            result.waiting.append(t)
        else:
            todo.append(t)
    title = f"[robustness {rob.name} {profile}]"
    echo(
        f"{title} {len(tasks)} evaluations ({len(rob.from_series)} series x seeds x {len(rob.values)} values of "
        f"{rob.axis}): {result.skipped} already made, {len(todo)} to make, {len(result.waiting)} wait for "
        "training runs not finished"
    )
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    t0 = time.time()
    try:
        for i, t in enumerate(todo):
            src = sources[t.run_key]
            tags = {
                schema.TAG_EXPERIMENT: rob.name,
                schema.TAG_SERIES: t.series,
                schema.TAG_SEED: str(t.seed),
                schema.TAG_PROFILE: profile,
                TAG_AXIS: rob.axis,
                TAG_VALUE: json.dumps(t.value),
                TAG_EVAL_KEY: t.eval_key,
                TAG_EVAL_SEED: str(rob.eval_seed),
                # an evaluation's identity is its eval key (export files and imports key runs by run key)
                schema.TAG_RUN_KEY: t.eval_key,
                TAG_SOURCE_RUN_KEY: t.run_key,
                "mask.robustness.source": rob.source.name,
            }
            env_overrides = {k: v for k, v in t.overrides.items() if k.startswith("env.")}
            try:
                res = evaluate.evaluate(
                    src.info.run_id,
                    episodes=t.episodes,
                    seed=rob.eval_seed,
                    erasure=t.overrides.get("erasure_p"),
                    env_overrides=env_overrides,
                    experiment=rob.name,
                    tags=tags,
                )
            except evaluate.NoWeightsError:
                result.no_weights.append(t)
                continue
            except evaluate.EvalError as exc:
                result.errors.append((t, str(exc)))
                echo(f"{title} error: {t.label}: {exc}")
                continue
            result.done += 1
            shown = ", ".join(
                f"{m.split('/', 1)[1]} {res['metrics'][m]:.3g}" for m in rob.metrics if m in res["metrics"]
            )
            elapsed = time.time() - t0
            eta = elapsed / (i + 1) * (len(todo) - i - 1)
            echo(f"{title} {i + 1}/{len(todo)} {t.label}: {shown} | {elapsed:.0f}s elapsed, ETA {eta:.0f}s")
    finally:
        torch.set_num_threads(threads)
    if result.no_weights:
        runs = sorted({f"{t.series} seed {t.seed}" for t in result.no_weights})
        echo(
            f"{title} incomplete: {len(result.no_weights)} evaluations need the weights of {len(runs)} training "
            f"run(s) imported without them (exported before policies travelled): {'; '.join(runs)}; train them "
            "(`mask reproduce` of the source) or import run files that carry their policies"
        )
    if result.waiting:
        runs = sorted({f"{t.series} seed {t.seed} (run key {t.run_key})" for t in result.waiting})
        echo(
            f"{title} incomplete: {len(result.waiting)} evaluations wait for training runs of "
            f"{rob.source.name} [{profile}] that have not finished: {'; '.join(runs)}"
        )
    return result


def run_files(files: Sequence[str | os.PathLike], profile: str) -> int:
    """``mask reproduce`` for robustness files; returns the exit code (0 ok, 1 incomplete, 2 bad input)."""
    codes = [0]
    try:
        robs = [load(f) for f in files]
        for rob in robs:
            plan(rob, profile)  # validate every file before the first evaluation
    except experiments.ExperimentError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for rob in robs:
        try:
            codes.append(run(rob.path, profile).exit_code)
        except store.TrackingError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    return max(codes)


__all__ = [
    "KIND",
    "Result",
    "Robustness",
    "RobustnessError",
    "Task",
    "declared",
    "eval_key",
    "file_kind",
    "is_robustness",
    "load",
    "plan",
    "run",
    "run_files",
]
