"""Whether a recorded run is current: the components of a run in the store and the results version the code gives
them now (``mask.versions`` holds the rule and the history). A run made before the ``mask.components`` tag is read
off its logged config, else its algorithm's defaults on its environment, which this module resolves (hence it
sits above ``mask.config``, not in ``mask.versions``)."""

from __future__ import annotations

from collections.abc import Mapping
from functools import lru_cache

from mask import config, schema
from mask.versions import HARNESS, SLOTS, components, version_of


@lru_cache(maxsize=256)
def _default_components(algo: str | None, env: str | None) -> tuple[str, ...]:
    overrides = {k: v for k, v in (("algo", algo), ("env", env)) if v is not None}
    try:
        return components(config.resolve(overrides))
    except config.ConfigError:  # an algorithm or environment this code does not register
        return (HARNESS, f"env.{env}", f"algo.{algo}")


def run_components(tags: Mapping[str, str], params: Mapping[str, str] | None = None) -> tuple[str, ...]:
    """The components of a recorded run: its ``mask.components`` tag; for a run made before that tag, its
    logged config (``params``), else its algorithm's defaults on its environment (an evaluation run has no config
    params)."""
    if schema.TAG_COMPONENTS in tags:
        return tuple(tags[schema.TAG_COMPONENTS].split())
    if params and all(k in params for k in ("algo", "env", "encoder", "repr_loss", *SLOTS)):
        return components(params)
    return _default_components(tags.get(schema.TAG_ALGO), tags.get(schema.TAG_ENV))


def current_version(tags: Mapping[str, str], params: Mapping[str, str] | None = None) -> str:
    """The results version the code gives the recorded run's config, as a tag value."""
    return str(version_of(run_components(tags, params)))


def is_current(tags: Mapping[str, str], params: Mapping[str, str] | None = None) -> bool:
    """True for a run whose ``mask.results_version`` is the one the code gives its config now."""
    return tags.get(schema.TAG_RESULTS_VERSION) == current_version(tags, params)
