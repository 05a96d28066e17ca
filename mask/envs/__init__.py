"""Environments: batched array cores (the only place dynamics live), PettingZoo faces, a generic adapter.

API (docs/ARCHITECTURE.md section 1)::

    ENV_NAMES                                     # ("hallway", "hallway_group", "macf")
    make(name, render_mode=None, **params)        # pettingzoo.ParallelEnv, a thin face over a B = 1 core
    make_batched(name, num_envs, **params)        # BatchedEnv: the core itself
    spec(name, **params)                          # EnvSpec (n_agents, n_actions, dims, limit, metrics)
    PettingZooBatched(env_fns) / from_pettingzoo(env_fn, num_envs)   # any PettingZoo ParallelEnv
    register(name, factory, **adapter_kwargs)     # make a third-party ParallelEnv trainable by name
    names()                                       # built-in and registered names

Bringing your own environment: ``register("my_env", factory)`` with ``factory(**params)`` returning a PettingZoo
``ParallelEnv`` with discrete actions and a ``state()``; then ``mask.config.resolve({"env": "my_env",
"env.<param>": ...})`` and ``mask.train.train`` use it through :class:`PettingZooBatched`. For the ``mask`` command
and Ray workers, put the ``register`` calls in a module and name it in ``MASK_ENV_MODULES`` (comma-separated),
which is imported on first use. Such environments cannot export their state, so a resumed run restarts the
episodes that were in progress (its networks, replay and counters are restored exactly).

Parameters (validated; a bad one raises ``ValueError`` naming it):

* ``hallway_group``: ``lengths=(3,5,4,6,10)``, ``group_ids=(0,0,1,1,1)``, ``reward=1.0``,
  ``episode_limit=20``, ``simultaneous="shipped"|"retry"``, ``penalty_factor=1.5`` (spec section 2).
* ``hallway``: ``lengths=(6,6)``, ``reward=1.0``, ``episode_limit=16`` (spec section 1).
* ``macf``: ``episode_limit=200`` (spec section 3; every other constant is fixed).
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable
from typing import Any

from mask.envs.adapter import PettingZooBatched, from_pettingzoo
from mask.envs.core import ArrayCore, BatchedEnv, EnvSpec, Facts, StepResult
from mask.envs.face import ParallelFace
from mask.envs.hallway import HallwayCore, HallwayGroupCore
from mask.envs.macf import MACFCore

_CORES: dict[str, type[ArrayCore]] = {
    "hallway": HallwayCore,
    "hallway_group": HallwayGroupCore,
    "macf": MACFCore,
}
ENV_NAMES: tuple[str, ...] = tuple(_CORES)  # the built-in environments
_USER: dict[str, tuple[Callable[..., Any], dict[str, Any], Facts]] = {}  # registered third-party environments
_PLUGINS_LOADED: set[str] = set()


def register(name: str, factory: Callable[..., Any], facts: Facts | None = None, **adapter_kwargs) -> None:
    """Make ``factory(**params)`` (a PettingZoo ``ParallelEnv``) trainable as environment ``name``, with what the
    harness knows about it (``facts``: its paper protocol, headline metrics, reference levels); ``adapter_kwargs``
    go to :class:`PettingZooBatched` (e.g. ``episode_limit``, ``reward_reduce``)."""
    if name in _CORES:
        raise ValueError(f"{name!r} is a built-in environment and cannot be registered again")
    _USER[name] = (factory, dict(adapter_kwargs), facts or Facts())


def _load_plugins() -> None:
    for module in filter(None, (m.strip() for m in os.environ.get("MASK_ENV_MODULES", "").split(","))):
        if module not in _PLUGINS_LOADED:
            importlib.import_module(module)
            _PLUGINS_LOADED.add(module)


def names() -> tuple[str, ...]:
    """Built-in and registered environment names."""
    _load_plugins()
    return ENV_NAMES + tuple(_USER)


def _core_class(name: str) -> type[ArrayCore]:
    if name not in _CORES:
        raise ValueError(f"unknown environment {name!r}; known environments are {list(names())}")
    return _CORES[name]


def make_batched(name: str, num_envs: int = 1, **params) -> BatchedEnv:
    """The batched core of ``name`` with ``num_envs`` copies (the adapter for a registered environment)."""
    _load_plugins()
    if name in _USER:
        factory, kwargs, _ = _USER[name]
        return from_pettingzoo(lambda: factory(**params), num_envs, name=name, **kwargs)
    return _core_class(name)(num_envs, **params)


def make(name: str, render_mode: str | None = None, **params):
    """A PettingZoo ``ParallelEnv`` for ``name``: a thin face over a one-copy core (a registered environment's
    own ``factory(**params)``)."""
    _load_plugins()
    if name in _USER:
        return _USER[name][0](**params)
    return ParallelFace(make_batched(name, 1, **params), render_mode=render_mode)


def env_fn(name: str, **params) -> Callable[[], ParallelFace]:
    """A zero-argument constructor of the face (for ``parallel_seed_test`` or :class:`PettingZooBatched`)."""
    _core_class(name).spec_for(**params)  # validate now, not at first call
    return lambda: make(name, **params)


def facts(name: str) -> Facts:
    """What the harness knows about environment ``name`` besides its dynamics (``Facts``)."""
    _load_plugins()
    if name in _USER:
        return _USER[name][2]
    return _core_class(name).facts


def param_docs(name: str) -> dict[str, str]:
    """What each parameter of environment ``name`` means (empty for one that documents none)."""
    _load_plugins()
    if name in _USER:
        return {}
    return dict(getattr(_core_class(name), "param_docs", {}))


def spec(name: str, **params) -> EnvSpec:
    """Validated :class:`EnvSpec` of ``name`` with ``params``, without building the environment (a registered
    environment is built once to read its sizes)."""
    _load_plugins()
    if name in _USER:
        env = make_batched(name, 1, **params)
        return EnvSpec(
            name,
            env.n_agents,
            env.n_actions,
            env.obs_dim,
            env.state_dim,
            env.episode_limit,
            tuple(env.metric_names),
            dict(params),
        )
    return _core_class(name).spec_for(**params)


__all__ = [
    "ENV_NAMES",
    "BatchedEnv",
    "EnvSpec",
    "Facts",
    "ParallelFace",
    "PettingZooBatched",
    "StepResult",
    "env_fn",
    "facts",
    "from_pettingzoo",
    "make",
    "make_batched",
    "names",
    "param_docs",
    "register",
    "spec",
]
