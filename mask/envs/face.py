"""The PettingZoo face: a ``ParallelEnv`` over a core with ``num_envs = 1``.

No dynamics live here (docs/ARCHITECTURE.md section 1): the face only converts between the core's arrays
and PettingZoo's per-agent dicts. Every agent receives the team reward. All actions are always available;
the all-ones mask is in ``infos[agent]["action_mask"]``. At the final step ``infos[agent]["episode"]``
holds the episode metrics. Agents leave only when the whole episode ends (all at once).

The face runs its core with ``autoreset = False`` and resets it explicitly in :meth:`reset`; a reset
without a seed continues the copy's own stream, so ``reset(); step...; reset(); step...`` on a face gives
exactly the episodes that one copy of the batched core gives with automatic resets.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from mask.envs.core import ArrayCore


class ParallelFace(ParallelEnv):
    """A PettingZoo ``ParallelEnv`` over one copy of an :class:`~mask.envs.core.ArrayCore`."""

    metadata: ClassVar[dict] = {
        "render_modes": ["ansi", "rgb_array"],
        "name": "mask_env",
        "is_parallelizable": True,
    }

    def __init__(self, core: ArrayCore, render_mode: str | None = None):
        if core.num_envs != 1:
            raise ValueError(f"ParallelFace: the core must have num_envs=1, got {core.num_envs}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode: must be None, 'ansi' or 'rgb_array', got {render_mode!r}")
        core.autoreset = False
        self.core = core
        self.render_mode = render_mode
        self.episode_limit = core.episode_limit
        self.metadata = {**ParallelFace.metadata, "name": core.name}
        self.possible_agents = [f"agent_{i}" for i in range(core.n_agents)]
        self.agents: list[str] = []
        low, high = core.obs_bounds()
        self._observation_spaces = {
            a: spaces.Box(low[i], high[i], dtype=np.float64) for i, a in enumerate(self.possible_agents)
        }
        self._action_spaces = {a: spaces.Discrete(core.n_actions) for a in self.possible_agents}
        self.state_space = spaces.Box(*core.state_bounds(), dtype=np.float64)
        self._mask = np.ones(core.n_actions, dtype=np.int8)

    def observation_space(self, agent: str) -> spaces.Box:
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Discrete:
        return self._action_spaces[agent]

    def _obs_dict(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        return {a: obs[0, i] for i, a in enumerate(self.possible_agents)}

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs, _ = self.core.reset(seed=seed)
        self.agents = self.possible_agents[:]
        return self._obs_dict(obs), {a: {"action_mask": self._mask.copy()} for a in self.agents}

    def step(self, actions: dict[str, int]):
        if not self.agents:
            raise RuntimeError("step() called on a finished episode: call reset() first")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"actions: no action for {missing}")
        res = self.core.step(np.array([[int(actions[a]) for a in self.possible_agents]], dtype=np.int64))
        reward, term, trunc = float(res.reward[0]), bool(res.terminated[0]), bool(res.truncated[0])
        agents = self.agents
        infos = {a: {"action_mask": self._mask.copy()} for a in agents}
        if term or trunc:
            episode = {m: float(v[0]) for m, v in res.episode.items()}
            for a in agents:
                infos[a]["episode"] = dict(episode)
            self.agents = []
        return (
            self._obs_dict(res.obs),
            dict.fromkeys(agents, reward),
            dict.fromkeys(agents, term),
            dict.fromkeys(agents, trunc),
            infos,
        )

    def state(self) -> np.ndarray:
        return self.core.observations()[1][0].copy()

    def render(self):
        if self.render_mode == "ansi":
            return self.core.render_ansi(0)
        if self.render_mode == "rgb_array":
            return self.core.render_rgb(0)
        return None

    def close(self) -> None:
        pass
