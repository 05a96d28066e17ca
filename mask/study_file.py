"""A study file (``studies/study_*.toml``): its format, reading and checks, the config of each trial's runs and
the Optuna storage. The optimisation loop is ``mask.study``.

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

Storage: ``$MASK_OPTUNA_STORAGE``, else the file's ``storage``, else ``sqlite:///<runs_dir>/optuna/optuna.db``
(an RDB URL such as PostgreSQL for a cluster).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mask import config, paths, schema, tomlfile

DEFAULT_PROFILE = "default"
OBJECTIVES = ("mean_over_training", "final")
PARAM_KEYS = {"type", "low", "high", "log", "step", "choices"}


class StudyError(tomlfile.FileError):
    """A bad study file: the message names the file and the offending entry."""


SCHEMA = tomlfile.Schema(
    "study file",
    frozenset(
        {
            "study",
            "description",
            "experiment",
            "env",
            "algo",
            "seeds",
            "n_trials",
            "metric",
            "direction",
            "objective",
            "sampler_seed",
            "n_startup_trials",
            "pruner",
            "fixed",
            "params",
            "storage",
            "profiles",
            "late_metrics",
        }
    ),
    ("study", "env", "algo", "seeds", "params", "metric"),
    StudyError,
    profile_keys=frozenset({"n_trials", "seeds", "fixed", "pruner"}),
)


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
    profile: str = DEFAULT_PROFILE
    late_metrics: list[str] = field(default_factory=list)  # recorded per trial over late training
    profiles: tuple[str, ...] = ()


def load_study(path: str | os.PathLike, profile: str = DEFAULT_PROFILE) -> StudySpec:
    """Load and validate a study file. ``profile``: ``default`` (the file's top-level settings) or a declared
    ``[profiles.<name>]`` that overrides ``n_trials``, ``seeds``, ``pruner`` and ``[fixed]`` keys; a profile other
    than the default is its own Optuna study (``<study>-<profile>``) and MLflow experiment, so a pipeline check
    never mixes with the real study."""
    p, d = SCHEMA.load(path)
    name = str(d["study"]).strip()
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
        raise StudyError(f"{p}: 'study' must be a simple name (letters, digits, _ . -), got {name!r}")
    profiles = SCHEMA.profiles(d, p)
    experiment = str(d.get("experiment", f"study_{name}"))
    if profile != DEFAULT_PROFILE:
        if profile not in profiles:
            raise StudyError(
                f"{p}: no profile '{profile}' (declared: {', '.join([DEFAULT_PROFILE, *profiles])})"
            )
        prof = profiles[profile]
        d = {
            **d,
            **{k: v for k, v in prof.items() if k != "fixed"},
            "fixed": {**d.get("fixed", {}), **prof.get("fixed", {})},
        }
        name, experiment = f"{name}-{profile}", f"{experiment}_{profile}"
    seeds = SCHEMA.seeds(d["seeds"], str(p))
    direction = d.get("direction", "maximize")
    if direction not in ("maximize", "minimize"):
        raise StudyError(f"{p}: 'direction' must be maximize or minimize, got {direction!r}")
    objective = d.get("objective", "mean_over_training")
    if objective not in OBJECTIVES:
        raise StudyError(f"{p}: 'objective' must be one of {OBJECTIVES}, got {objective!r}")
    n_trials = SCHEMA.integer(d.get("n_trials", 10), f"{p}: 'n_trials'", 1, "a positive integer")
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
    fixed = tomlfile.flatten(d.get("fixed", {}))
    pruner = d.get("pruner")
    late = SCHEMA.test_metrics(d.get("late_metrics", []), "late_metrics", p)
    study = StudySpec(
        name=name,
        path=p,
        experiment=experiment,
        env=str(d["env"]),
        profile=profile,
        late_metrics=list(late),
        profiles=(DEFAULT_PROFILE, *profiles),
        algo=str(d["algo"]),
        seeds=seeds,
        n_trials=n_trials,
        metric=metric,
        direction=direction,
        objective=objective,
        sampler_seed=int(d.get("sampler_seed", 0)),
        n_startup_trials=int(d.get("n_startup_trials", 5)),
        pruner=pruner,
        fixed=fixed,
        params=params,
        storage=d.get("storage"),
        description=str(d.get("description", "")),
    )
    # Validate the whole space now: the bounds of every parameter must resolve to a valid config.
    for corner in ("low", "high"):
        values = {k: (s["choices"][0] if "choices" in s else s[corner]) for k, s in params.items()}
        try:
            config.resolve(trial_overrides(study, values, seeds[0]))
        except config.ConfigError as exc:
            raise StudyError(
                f"{p}: the search space at its '{corner}' corner {values} is not a valid run: {exc}"
            ) from None
    return study


def trial_overrides(study: StudySpec, values: dict[str, Any], seed: int) -> dict[str, Any]:
    return {"env": study.env, "algo": study.algo, **study.fixed, **values, "seed": seed}


def storage_url(study: StudySpec) -> str:
    env = os.environ.get("MASK_OPTUNA_STORAGE", "").strip()
    if env:
        return env
    if study.storage:
        return str(study.storage)
    d = paths.runs_dir() / "optuna"
    d.mkdir(parents=True, exist_ok=True)
    return f"sqlite:///{(d / 'optuna.db').as_posix()}"
