"""Profiles: named budgets and test protocols, declared once in ``studies/profiles.toml``.

A run is resolved under a profile (``mask train --profile quick``, config key ``profile``; ``NO_PROFILE``
when none), and every declared experiment file runs under each profile (``mask reproduce --profile short``).
The profile is the run's tag ``schema.TAG_PROFILE`` and the folder ``reports/<profile>/`` of its reports and
exported run files; ``mask figures`` builds one folder per profile, in the order of the file.

A profile is a table of config overrides. Its own keys apply to every environment it exists for; a sub-table
named after an environment holds that environment's overrides (over the profile's own keys), and the
sub-table ``[<profile>.other]`` those of every environment without a sub-table of its own. A profile with
environment sub-tables and no ``other`` exists for those environments only (a run never silently gets another
environment's budget). Besides config keys a profile may set

* ``seeds``: the seeds of every series of an experiment file (not a config key);
* ``in_run_key = true``: its name is part of its runs' run keys. The runs of every other profile are keyed as
  those of a run under no profile, so that two profiles with the same settings share their runs;
* ``claims``: what a verdict of the claims check means under it (``CLAIMS``): ``reproduction`` (whether the
  paper's result is reproduced), ``at_budget`` (the default: whether the claim holds at this budget) or
  ``pipeline_check`` (every verdict is "pipeline check": the budget only shows that the pipeline runs).
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mask import envs, tomlfile

FILE = "profiles.toml"
NO_PROFILE = "custom"  # the profile of a run resolved under none
OTHER = "other"  # the sub-table of every environment without one of its own
CLAIMS = ("reproduction", "at_budget", "pipeline_check")
SEEDS = "seeds"


class ProfileError(tomlfile.FileError):
    """A bad profiles file, or a profile that does not exist for an environment."""


@dataclass(frozen=True)
class Profile:
    """A declared profile: config overrides for every environment (``common``, with ``seeds`` if set) and per
    environment (``per_env``, over ``common``; ``OTHER``: every environment without its own)."""

    name: str
    common: dict[str, Any]
    per_env: dict[str, dict[str, Any]]
    in_run_key: bool = False
    claims: str = "at_budget"

    def for_env(self, env: str) -> dict[str, Any] | None:
        """The overrides for ``env`` (``seeds`` included when set); None when the profile does not exist for it."""
        if env in self.per_env:
            return {**self.common, **self.per_env[env]}
        if OTHER in self.per_env:
            return {**self.common, **self.per_env[OTHER]}
        return None if self.per_env else dict(self.common)

    def config_for_env(self, env: str) -> dict[str, Any] | None:
        """``for_env`` without ``seeds``: what a run config takes from the profile."""
        table = self.for_env(env)
        return None if table is None else {k: v for k, v in table.items() if k != SEEDS}


def load(path: str | os.PathLike | None = None) -> dict[str, Profile]:
    """Every declared profile, in the order of the file (``studies/profiles.toml`` unless ``path``)."""
    path = Path(path) if path is not None else tomlfile.studies_dir() / FILE
    stamp = path.stat().st_mtime_ns if path.is_file() else None
    return dict(_load(str(path), stamp, envs.names()))


@functools.lru_cache(maxsize=8)
def _load(path: str, stamp: int | None, env_names: tuple[str, ...]) -> tuple[tuple[str, Profile], ...]:
    data = tomlfile.read(Path(path), ProfileError) if stamp is not None else {}
    sub_tables = {*env_names, OTHER}
    out = []
    for name, table in data.items():
        where = f"{path}: [{name}]"
        if not isinstance(table, dict):
            raise ProfileError(f"{where} must be a table, got {table!r}")
        if name == NO_PROFILE:
            raise ProfileError(f"{where}: '{NO_PROFILE}' names a run under no profile and cannot be declared")
        in_run_key = table.get("in_run_key", False)
        if not isinstance(in_run_key, bool):
            raise ProfileError(f"{where}: 'in_run_key' must be true or false, got {in_run_key!r}")
        claims = table.get("claims", "at_budget")
        if claims not in CLAIMS:
            raise ProfileError(f"{where}: 'claims' must be one of {', '.join(CLAIMS)}, got {claims!r}")
        rest = {k: v for k, v in table.items() if k not in ("in_run_key", "claims")}
        per_env = {k: tomlfile.flatten(v) for k, v in rest.items() if k in sub_tables and isinstance(v, dict)}
        common = tomlfile.flatten({k: v for k, v in rest.items() if k not in per_env})
        out.append((name, Profile(name, common, per_env, in_run_key, claims)))
    return tuple(out)


def names() -> tuple[str, ...]:
    """The declared profiles, in the order of the file."""
    return tuple(load())


def get(name: str) -> Profile | None:
    """The declared profile ``name``; None for ``NO_PROFILE`` and for a profile only an experiment file has."""
    return load().get(name)


def run_key_name(name: str) -> str:
    """What a run of profile ``name`` contributes to its run key: the name if the profile is ``in_run_key``,
    else ``NO_PROFILE``."""
    prof = get(name)
    return name if prof is not None and prof.in_run_key else NO_PROFILE


def claims(name: str) -> str:
    """What a claims verdict means under profile ``name`` (``CLAIMS``; ``at_budget`` for an undeclared one)."""
    prof = get(name)
    return prof.claims if prof is not None else "at_budget"
