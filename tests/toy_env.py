"""A new environment as a user adds one: this module and its registration (the last lines), nothing else.

``Corridor``: two agents at the ends of a corridor of ``length`` cells walk towards each other (actions: stay,
step in); the episode ends when they meet (reward 1) or after ``episode_limit`` steps. A
PettingZoo ``ParallelEnv`` with discrete actions and a ``state()``, trained through the generic adapter
(``mask.envs.register``). Importing this module registers it as ``corridor``; for the ``mask`` command and Ray
workers name the module in ``MASK_ENV_MODULES``.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from mask import envs

NAME = "corridor"


class Corridor(ParallelEnv):
    metadata: ClassVar[dict] = {"name": NAME}

    def __init__(self, length: int = 4, episode_limit: int = 6):
        if not isinstance(length, int) or length < 2:
            raise ValueError(f"{NAME}: parameter 'length' must be an int >= 2, got {length!r}")
        self.length, self.episode_limit = length, episode_limit
        self.possible_agents = ["left", "right"]
        self.agents: list[str] = []
        self.state_space = spaces.Box(0.0, 1.0, (2,), dtype=np.float64)

    def observation_space(self, agent):
        return spaces.Box(0.0, 1.0, (1,), dtype=np.float64)

    def action_space(self, agent):
        return spaces.Discrete(2)

    def state(self):
        return np.array([self.pos[0], self.pos[1]], dtype=np.float64) / self.length

    def _obs(self):
        return {a: np.array([self.pos[i] / self.length]) for i, a in enumerate(self.possible_agents)}

    def reset(self, seed=None, options=None):
        self.pos, self.t = [0, self.length], 0
        self.agents = self.possible_agents[:]
        return self._obs(), {a: {} for a in self.agents}

    def step(self, actions):
        self.t += 1
        self.pos = [self.pos[0] + int(actions["left"]), self.pos[1] - int(actions["right"])]
        met = self.pos[0] >= self.pos[1]
        reward = 1.0 if met else 0.0
        done = dict.fromkeys(self.agents, met)
        timeout = dict.fromkeys(self.agents, self.t >= self.episode_limit and not met)
        infos = {a: {} for a in self.agents}
        obs = self._obs()
        if met or self.t >= self.episode_limit:
            self.agents = []
        return obs, dict.fromkeys(done, reward), done, timeout, infos


# The registration: what the harness knows about the environment is declared with it.
envs.register(
    NAME,
    Corridor,
    facts=envs.Facts(label="Corridor", paper_t_max=20_000, test_episodes=4, headline_metrics=("return",)),
    episode_limit=6,
)
