"""Environments: batched array cores (the only place dynamics live), PettingZoo faces, a generic adapter.

API (docs/ARCHITECTURE.md section 1)::

    ENV_NAMES                                     # ("hallway", "hallway_group", "macf")
    make(name, render_mode=None, **params)        # pettingzoo.ParallelEnv, a thin face over a B = 1 core
    make_batched(name, num_envs, **params)        # BatchedEnv: the core itself
    spec(name, **params)                          # EnvSpec (n_agents, n_actions, dims, limit, metrics)
    PettingZooBatched(env_fns) / from_pettingzoo(env_fn, num_envs)   # any PettingZoo ParallelEnv

Parameters (validated; a bad one raises ``ValueError`` naming it):

* ``hallway_group``: ``lengths=(3,5,4,6,10)``, ``group_ids=(0,0,1,1,1)``, ``reward=1.0``,
  ``episode_limit=20``, ``simultaneous="shipped"|"retry"``, ``penalty_factor=1.5`` (spec section 2).
* ``hallway``: ``lengths=(6,6)``, ``reward=1.0``, ``episode_limit=16`` (spec section 1).
* ``macf``: ``episode_limit=200`` (spec section 3; every other constant is fixed).
"""

from __future__ import annotations

from collections.abc import Callable

from mask.envs.adapter import PettingZooBatched, from_pettingzoo
from mask.envs.core import ArrayCore, BatchedEnv, EnvSpec, StepResult
from mask.envs.face import ParallelFace
from mask.envs.hallway import HallwayCore, HallwayGroupCore
from mask.envs.macf import MACFCore

_CORES: dict[str, type[ArrayCore]] = {
    "hallway": HallwayCore,
    "hallway_group": HallwayGroupCore,
    "macf": MACFCore,
}
ENV_NAMES: tuple[str, ...] = tuple(_CORES)


def _core_class(name: str) -> type[ArrayCore]:
    if name not in _CORES:
        raise ValueError(f"unknown environment {name!r}; known environments are {list(ENV_NAMES)}")
    return _CORES[name]


def make_batched(name: str, num_envs: int = 1, **params) -> ArrayCore:
    """The batched core of ``name`` with ``num_envs`` copies."""
    return _core_class(name)(num_envs, **params)


def make(name: str, render_mode: str | None = None, **params) -> ParallelFace:
    """A PettingZoo ``ParallelEnv`` for ``name``: a thin face over a one-copy core."""
    return ParallelFace(make_batched(name, 1, **params), render_mode=render_mode)


def env_fn(name: str, **params) -> Callable[[], ParallelFace]:
    """A zero-argument constructor of the face (for ``parallel_seed_test`` or :class:`PettingZooBatched`)."""
    _core_class(name).spec_for(**params)  # validate now, not at first call
    return lambda: make(name, **params)


def spec(name: str, **params) -> EnvSpec:
    """Validated :class:`EnvSpec` of ``name`` with ``params``, without building the environment."""
    return _core_class(name).spec_for(**params)


__all__ = [
    "ENV_NAMES",
    "BatchedEnv",
    "EnvSpec",
    "ParallelFace",
    "PettingZooBatched",
    "StepResult",
    "env_fn",
    "from_pettingzoo",
    "make",
    "make_batched",
    "spec",
]
