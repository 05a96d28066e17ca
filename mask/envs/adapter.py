"""A :class:`~mask.envs.core.BatchedEnv` over B copies of any PettingZoo ``ParallelEnv``.

Requirements on the wrapped env: discrete (``Discrete``) action spaces and a ``state()`` method. The adapter
loops over its B envs in Python (so it is as fast as those envs, no faster) and maps them onto the array
contract of docs/ARCHITECTURE.md section 1:

* agents are the env's ``possible_agents`` in order; observations are flattened to float64 and zero-padded
  to the largest agent observation size. A dict observation with an ``"action_mask"`` key contributes its
  ``"observation"`` entry;
* ``avail_actions`` comes from ``infos[agent]["action_mask"]`` or the ``"action_mask"`` observation entry,
  else every action of the agent's space; actions beyond an agent's space size are unavailable;
* an agent that has left the episode (not in ``env.agents``) is padded: zero observation, only action 0
  available, and the action the trainer sends for it is not passed on;
* the team reward of a copy is the mean (or ``"sum"``) of the rewards of the agents rewarded in the step;
* a copy ends when ``env.agents`` is empty; it counts as *terminated* if any agent was terminated in its
  last step, else as *truncated*; it is then reset without a seed (continuing the env's own RNG);
* metrics are ``return`` and ``length``.

``get_state``/``set_state`` raise ``NotImplementedError``: a third-party env has no general way to export
its state. Checkpoints of runs on wrapped envs therefore resume with fresh episodes.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from mask.envs import rng
from mask.envs.core import BatchedEnv, StepResult


class PettingZooBatched(BatchedEnv):
    """B PettingZoo ``ParallelEnv`` copies behind the batched interface (see the module docstring)."""

    metric_names = ("return", "length")

    def __init__(
        self,
        env_fns: Sequence[Callable[[], ParallelEnv]],
        episode_limit: int | None = None,
        reward_reduce: str = "mean",
        name: str | None = None,
    ):
        if not env_fns:
            raise ValueError("env_fns: need at least one environment constructor")
        if reward_reduce not in ("mean", "sum"):
            raise ValueError(f"reward_reduce: must be 'mean' or 'sum', got {reward_reduce!r}")
        self.envs = [fn() for fn in env_fns]
        first = self.envs[0]
        self.name = name or first.metadata.get("name", type(first).__name__)
        self.num_envs = len(self.envs)
        self.agents = list(first.possible_agents)
        self.n_agents = len(self.agents)
        self._reduce = np.mean if reward_reduce == "mean" else np.sum
        for a in self.agents:
            if not isinstance(first.action_space(a), spaces.Discrete):
                raise TypeError(
                    f"{self.name}: agent {a!r} has a non-Discrete action space "
                    f"{first.action_space(a)}; the adapter supports discrete actions only"
                )
        self._n_act = [int(first.action_space(a).n) for a in self.agents]
        self.n_actions = max(self._n_act)
        self._obs_spaces = [self._payload_space(first.observation_space(a)) for a in self.agents]
        self._obs_sizes = [spaces.flatdim(s) for s in self._obs_spaces]
        self.obs_dim = max(self._obs_sizes)
        self.episode_limit = self._episode_limit(first, episode_limit)
        self.state_dim = self._state_dim(first)
        self._obs = np.zeros((self.num_envs, self.n_agents, self.obs_dim))
        self._state = np.zeros((self.num_envs, self.state_dim))
        self._avail = np.zeros((self.num_envs, self.n_agents, self.n_actions), dtype=bool)
        self._ret = np.zeros(self.num_envs)
        self._len = np.zeros(self.num_envs, dtype=np.int64)
        self._started = False

    # ---- construction helpers --------------------------------------------------------------------------
    @staticmethod
    def _payload_space(space: spaces.Space) -> spaces.Space:
        if isinstance(space, spaces.Dict) and "action_mask" in space.spaces:
            if "observation" not in space.spaces:
                raise ValueError(
                    "a dict observation with 'action_mask' must carry its data under 'observation'"
                )
            return space.spaces["observation"]
        return space

    def _episode_limit(self, env: ParallelEnv, given: int | None) -> int:
        if given is not None:
            return int(given)
        for attr in ("episode_limit", "max_cycles", "max_steps"):
            value = getattr(env.unwrapped, attr, None)
            if isinstance(value, int) and value > 0:
                return value
        raise ValueError(
            f"{self.name}: cannot find the episode limit (no episode_limit/max_cycles/max_steps "
            "attribute); pass episode_limit=..."
        )

    def _state_dim(self, env: ParallelEnv) -> int:
        space = getattr(env, "state_space", None)
        if space is not None:
            return spaces.flatdim(space)
        env.reset()
        return int(np.asarray(env.state()).size)

    # ---- per-copy conversion -----------------------------------------------------------------------------
    def _write(self, b: int, obs: dict, infos: dict, live: Sequence[str], obs_out: np.ndarray) -> None:
        """Fill row ``b`` of ``obs_out`` and of the availability mask from one env's dicts."""
        obs_out[b] = 0.0
        self._avail[b] = False
        for i, a in enumerate(self.agents):
            if a not in obs:
                continue
            o = obs[a]
            mask = infos.get(a, {}).get("action_mask")
            if isinstance(o, dict) and "action_mask" in o:
                mask = o["action_mask"] if mask is None else mask
                o = o["observation"]
            obs_out[b, i, : self._obs_sizes[i]] = spaces.flatten(self._obs_spaces[i], o)
            if a in live:
                n = self._n_act[i]
                self._avail[b, i, :n] = True if mask is None else np.asarray(mask, dtype=bool)[:n]
        for i, a in enumerate(self.agents):
            if a not in live:  # dropped out: padded
                obs_out[b, i] = 0.0
                self._avail[b, i, 0] = True

    def _reset_one(self, b: int, seed: int | None) -> None:
        env = self.envs[b]
        obs, infos = env.reset(seed=seed)
        self._write(b, obs, infos, env.agents, self._obs)
        self._state[b] = np.asarray(env.state(), dtype=np.float64).ravel()
        self._ret[b], self._len[b] = 0.0, 0

    # ---- the contract ------------------------------------------------------------------------------------
    def reset(self, seed: int | Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        seeds = [None] * self.num_envs if seed is None else rng.copy_seeds(seed, self.num_envs)
        for b, s in enumerate(seeds):
            self._reset_one(b, s)
        self._started = True
        return self._obs.copy(), self._state.copy()

    def step(self, actions: np.ndarray) -> StepResult:
        if not self._started:
            raise RuntimeError("step() before reset()")
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs, self.n_agents):
            raise ValueError(f"actions: expected shape {(self.num_envs, self.n_agents)}, got {actions.shape}")
        B = self.num_envs
        reward = np.zeros(B)
        terminated = np.zeros(B, dtype=bool)
        truncated = np.zeros(B, dtype=bool)
        final_obs = np.zeros_like(self._obs)
        final_state = np.zeros_like(self._state)
        episode = {m: np.zeros(B) for m in self.metric_names}
        for b, env in enumerate(self.envs):
            act = {a: int(actions[b, i]) for i, a in enumerate(self.agents) if a in env.agents}
            obs, rew, term, _trunc, infos = env.step(act)
            reward[b] = float(self._reduce([float(r) for r in rew.values()])) if rew else 0.0
            self._ret[b] += reward[b]
            self._len[b] += 1
            # the final frame of a finished copy shows every agent that received an observation
            live = env.agents if env.agents else [a for a in self.agents if a in obs]
            self._write(b, obs, infos, live, final_obs)
            final_state[b] = np.asarray(env.state(), dtype=np.float64).ravel()
            if env.agents:
                self._obs[b], self._state[b] = final_obs[b], final_state[b]
                continue
            terminated[b] = any(bool(v) for v in term.values())
            truncated[b] = not terminated[b]
            episode["return"][b], episode["length"][b] = self._ret[b], self._len[b]
            self._reset_one(b, None)
        return StepResult(
            self._obs.copy(),
            self._state.copy(),
            reward,
            terminated,
            truncated,
            final_obs,
            final_state,
            self._avail.copy(),
            episode,
        )

    def avail_actions(self) -> np.ndarray:
        return self._avail.copy()

    def get_state(self) -> dict[str, np.ndarray]:
        raise NotImplementedError("PettingZooBatched cannot export the state of third-party environments")

    def set_state(self, state: dict[str, np.ndarray]) -> None:
        raise NotImplementedError("PettingZooBatched cannot restore the state of third-party environments")


def from_pettingzoo(env_fn: Callable[[], ParallelEnv], num_envs: int, **kwargs) -> PettingZooBatched:
    """``num_envs`` copies of ``env_fn()`` behind the batched interface (kwargs go to :class:`PettingZooBatched`)."""
    return PettingZooBatched([env_fn] * num_envs, **kwargs)
