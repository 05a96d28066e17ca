"""Tests of the generic PettingZoo adapter (mask.envs.adapter)."""

from __future__ import annotations

from typing import ClassVar

import numpy as np
import pytest
from gymnasium import spaces
from pettingzoo import ParallelEnv
from pettingzoo.test import parallel_api_test

import mask.envs as E


class ToyEnv(ParallelEnv):
    """A small third-party-style env: unequal obs sizes and action counts, a dict observation with an
    action mask for one agent and an info mask for the other, an agent that leaves early, seeded obs."""

    metadata: ClassVar[dict] = {"name": "toy"}
    max_cycles = 6

    def __init__(self, continuous_actions: bool = False):
        self.possible_agents = ["scout", "runner"]
        self.agents = []
        self.state_space = spaces.Box(-np.inf, np.inf, (2,), dtype=np.float64)
        self._obs_spaces = {
            "scout": spaces.Dict(
                {
                    "observation": spaces.Box(-10, 10, (3,), dtype=np.float64),
                    "action_mask": spaces.MultiBinary(4),
                }
            ),
            "runner": spaces.Box(-10, 10, (2,), dtype=np.float64),
        }
        self._act_spaces = {
            a: spaces.Box(-1, 1, (1,)) if continuous_actions else spaces.Discrete(n)
            for a, n in (("scout", 4), ("runner", 2))
        }

    def observation_space(self, agent):
        return self._obs_spaces[agent]

    def action_space(self, agent):
        return self._act_spaces[agent]

    def _obs(self):
        out = {}
        if "scout" in self.agents:
            out["scout"] = {
                "observation": np.array([self.offset, self.t, 1.0]),
                "action_mask": np.array([1, 0, 1, 1], dtype=np.int8),
            }
        if "runner" in self.agents:
            out["runner"] = np.array([self.offset, -self.t])
        return out

    def _infos(self):
        infos = {a: {} for a in self.agents}
        if "runner" in infos:
            infos["runner"]["action_mask"] = np.array([0, 1] if self.t % 2 else [1, 1], dtype=np.int8)
        return infos

    def reset(self, seed=None, options=None):
        if seed is not None or not hasattr(self, "rng"):
            self.rng = np.random.default_rng(seed)
        self.offset = float(self.rng.random())
        self.t = 0
        self.agents = self.possible_agents[:]
        return self._obs(), self._infos()

    def step(self, actions):
        assert set(actions) == set(self.agents), f"actions for {set(actions)} but live agents {self.agents}"
        self.t += 1
        rewards = {a: (1.0 if a == "scout" else 3.0) for a in self.agents}
        term = dict.fromkeys(self.agents, False)
        trunc = dict.fromkeys(self.agents, False)
        if "scout" in self.agents and self.t == 2:
            term["scout"] = True
        if "runner" in self.agents and self.t >= 3 and actions["runner"] == 0:
            term["runner"] = True
        if self.t >= self.max_cycles:
            trunc = {a: not term[a] for a in self.agents}
        obs = self._obs()
        infos = self._infos()
        self.agents = [a for a in self.agents if not (term[a] or trunc[a])]
        return obs, rewards, term, trunc, infos

    def state(self):
        return np.array([self.t, float("scout" in self.agents)])


def test_toy_env_is_a_valid_parallel_env():
    parallel_api_test(ToyEnv(), num_cycles=50)


def test_adapter_padding_masks_dropout_and_autoreset():
    env = E.from_pettingzoo(ToyEnv, 2)
    assert (env.n_agents, env.n_actions, env.obs_dim, env.state_dim, env.episode_limit) == (2, 4, 3, 2, 6)
    obs, _ = env.reset(seed=[3, 4])
    offsets = [ToyEnv().reset(seed=s)[0]["runner"][0] for s in (3, 4)]
    assert obs[:, 0, 0].tolist() == offsets and obs[:, 1, 0].tolist() == offsets
    assert np.all(obs[:, 1, 2] == 0.0)  # runner's 2-dim obs zero-padded to 3
    avail = env.avail_actions()
    assert avail[:, 0].tolist() == [[True, False, True, True]] * 2
    assert avail[:, 1].tolist() == [[True, True, False, False]] * 2
    res = env.step(np.array([[0, 1], [2, 1]]))
    assert res.reward.tolist() == [2.0, 2.0]  # mean of the live agents' rewards
    assert res.avail[:, 1].tolist() == [[False, True, False, False]] * 2  # info mask at odd t
    res = env.step(np.array([[0, 1], [2, 1]]))  # the scout leaves at t = 2
    assert res.reward.tolist() == [2.0, 2.0] and not (res.terminated.any() or res.truncated.any())
    assert np.all(res.obs[:, 0] == 0.0) and res.avail[:, 0].tolist() == [[True, False, False, False]] * 2
    assert res.state[:, 1].tolist() == [0.0, 0.0]
    res = env.step(np.array([[3, 1], [3, 0]]))  # copy 1's runner ends its episode: terminated
    assert res.reward.tolist() == [3.0, 3.0]
    assert res.terminated.tolist() == [False, True] and not res.truncated.any()
    assert res.episode["return"][1] == 7.0 and res.episode["length"][1] == 3
    assert res.final_obs[1, 1, :2].tolist() == [offsets[1], -3.0] and res.final_state[1].tolist() == [
        3.0,
        0.0,
    ]
    assert res.obs[1, 0, 1] == 0.0 and res.obs[1, 0, 2] == 1.0  # copy 1 was reset: t = 0, scout back
    assert res.obs[1, 0, 0] != offsets[1]  # its RNG continued, not reseeded
    for _ in range(3):
        res = env.step(np.array([[0, 1], [0, 1]]))
    assert res.truncated.tolist() == [True, False] and not res.terminated[0]  # copy 0 hits max_cycles
    assert res.episode["length"][0] == 6 and res.episode["return"][0] == 2 + 2 + 3 * 4
    with pytest.raises(NotImplementedError):
        env.get_state()
    with pytest.raises(NotImplementedError):
        env.set_state({})


def test_adapter_rejects_continuous_actions_and_needs_a_limit():
    with pytest.raises(TypeError, match="Discrete"):
        E.from_pettingzoo(lambda: ToyEnv(continuous_actions=True), 1)

    class NoLimit(ToyEnv):
        max_cycles = None

    with pytest.raises(ValueError, match="episode_limit"):
        E.from_pettingzoo(NoLimit, 1)
    assert E.from_pettingzoo(NoLimit, 1, episode_limit=9).episode_limit == 9


@pytest.mark.parametrize(
    "name,params", [("hallway_group", {}), ("macf", {"episode_limit": 30}), ("hallway", {})]
)
def test_adapter_over_our_face_equals_the_core(name, params):
    B, seeds = 3, [1, 2, 3]
    wrapped = E.from_pettingzoo(E.env_fn(name, **params), B)
    core = E.make_batched(name, B, **params)
    assert (
        wrapped.n_agents,
        wrapped.n_actions,
        wrapped.obs_dim,
        wrapped.state_dim,
        wrapped.episode_limit,
    ) == (core.n_agents, core.n_actions, core.obs_dim, core.state_dim, core.episode_limit)
    for x, y in zip(wrapped.reset(seed=seeds), core.reset(seed=seeds)):
        assert np.array_equal(x, y)
    rng = np.random.default_rng(0)
    finished = 0
    for _ in range(2 * core.episode_limit + 5):
        act = rng.integers(0, core.n_actions, (B, core.n_agents))
        r1, r2 = wrapped.step(act), core.step(act)
        for f in ("obs", "state", "reward", "terminated", "truncated", "final_obs", "final_state", "avail"):
            assert np.array_equal(getattr(r1, f), getattr(r2, f)), f
        done = r2.terminated | r2.truncated
        finished += done.sum()
        for m in ("return", "length"):
            assert np.array_equal(r1.episode[m][done], r2.episode[m][done])
    assert finished >= B
