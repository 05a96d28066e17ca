"""Hallway (NDQ/MASIA ``join1``) and Hallway Group (MASIA ``hallway_group``, class ``JoinNEnv``).

Rules follow docs/ENVIRONMENTS.md sections 1 and 2 (cited below as "spec 2.2" etc.).
Both envs share one core: the two-agent Hallway is Hallway Group with a single group and a position-only
observation (spec 1.3 equals spec 2.2 with G = 1: the only group wins or fails, either of which ends the
episode, and no simultaneous arrival is possible).

Quirks reproduced "as shipped" (spec 2.2 step 5, 2.5, 4.1-4.2):

* two or more groups completing in the same step net ``-0.5*k*R`` (factor ``penalty_factor = 1.5``); their
  members are reactivated but stay where they are (at the goal) because the original's position restore
  operates on an alias; their groups stay closed, so the episode idles to the limit;
* ``win_group`` is recorded *before* that correction, so a simultaneous arrival on the limit step reports
  the uncorrected count;
* one group winning and the other failing does not end the episode early.

``simultaneous="retry"`` is the alternative reading (spec 2.2 "intended reading"): the penalty is the same,
but the penalised groups' members go back to their pre-step positions, the groups reopen, the wins are not
counted (``win_group`` is recorded after the correction), and the groups may try again.

Deliberate departures from the original: randomness comes from each copy's own
counter-based stream (spec 4.4: the original reseeds NumPy's global RNG and ignores the seed); a time-out
is a truncation, not a termination (spec 4.5), unless the limit step is itself a terminal step.
"""

from __future__ import annotations

import numpy as np

from mask.envs import params as P
from mask.envs.core import ArrayCore, EnvSpec, Facts

# Action index -> position change (spec 1.2): 0 stay, 1 toward the goal, 2 away from the goal.
_MOVE = np.array([0, -1, 1], dtype=np.int64)

HALLWAY_GROUP_DEFAULTS = {  # MASIA hallway_group.yaml (spec 2.1)
    "lengths": (3, 5, 4, 6, 10),
    "group_ids": (0, 0, 1, 1, 1),
    "reward": 1.0,
    "episode_limit": 20,
    "simultaneous": "shipped",
    "penalty_factor": 1.5,
}
HALLWAY_DEFAULTS = {"lengths": (6, 6), "reward": 1.0, "episode_limit": 16}  # MASIA hallway.yaml (spec 1.1)
# What each parameter means (`mask train --help` lists them with their defaults).
HALLWAY_GROUP_DOCS = {
    "lengths": "corridor length of each agent (one entry per agent: N = len(lengths))",
    "group_ids": "group of each agent, 0..G-1 (a group wins when all its members reach the goal together)",
    "reward": "reward R of a group's win",
    "episode_limit": "steps before the episode is cut off (a truncation)",
    "simultaneous": "two groups completing in one step: shipped (as released) | retry (the intended reading)",
    "penalty_factor": "penalty factor of a simultaneous completion (-0.5 * k * R as shipped)",
}
HALLWAY_DOCS = {k: HALLWAY_GROUP_DOCS[k] for k in HALLWAY_DEFAULTS}
_HINTS = {
    "n_agents": "the number of agents is len(lengths)",
    "n_groups": "groups are given by group_ids",
    "state_numbers": "this parameter is called 'lengths' here",
    "reward_win": "use 'reward'",
}


def hallway_group_params(**given) -> dict:
    """Validated Hallway Group parameters (defaults: spec 2.1)."""
    env = "hallway_group"
    p = P.merge(env, HALLWAY_GROUP_DEFAULTS, given, _HINTS)
    lengths = P.int_list(env, "lengths", p["lengths"], minimum=1)
    group_ids = P.int_list(env, "group_ids", p["group_ids"], minimum=0)
    if len(group_ids) != len(lengths):
        raise ValueError(
            f"{env}: parameter 'group_ids' must give one group per agent: {len(group_ids)} ids "
            f"for {len(lengths)} agents (len(lengths))"
        )
    n_groups = max(group_ids) + 1
    if set(group_ids) != set(range(n_groups)):
        raise ValueError(f"{env}: parameter 'group_ids' must use every group id 0..G-1, got {group_ids}")
    return {
        "lengths": tuple(lengths),
        "group_ids": tuple(group_ids),
        "reward": P.finite_float(env, "reward", p["reward"]),
        "episode_limit": P.positive_int(env, "episode_limit", p["episode_limit"]),
        "simultaneous": P.choice(env, "simultaneous", p["simultaneous"], ("shipped", "retry")),
        "penalty_factor": P.finite_float(env, "penalty_factor", p["penalty_factor"]),
    }


def hallway_params(**given) -> dict:
    """Validated Hallway parameters (defaults: spec 1.1, MASIA column)."""
    env = "hallway"
    p = P.merge(env, HALLWAY_DEFAULTS, given, _HINTS)
    return {
        "lengths": tuple(P.int_list(env, "lengths", p["lengths"], minimum=1)),
        "reward": P.finite_float(env, "reward", p["reward"]),
        "episode_limit": P.positive_int(env, "episode_limit", p["episode_limit"]),
    }


def useful_agents(obs: np.ndarray) -> np.ndarray:
    """Hallway Group: [..., N, 2] observations ``[position, active]`` -> [..., N] whether agent i is *useful*:
    its group is still open (active = 1) and it is not at the goal (position > 0), so that its observation says
    something the team can still act on. A group that closed (won or failed) reads active = 0; the members of
    groups that arrived in the same step are reopened at the goal as shipped (position 0)."""
    return (obs[..., 0] > 0) & (obs[..., 1] > 0)


class HallwayGroupCore(ArrayCore):
    """B copies of Hallway Group. Observation ``[position_i, active_i]``, state ``[pos_0, act_0, ...]`` (spec 2.4)."""

    name = "hallway_group"
    param_docs = HALLWAY_GROUP_DOCS
    # The paper's protocol is MASIA's (spec 2.6). Throughput: benchmark rates per run (QMIX 460, RiskQ 345, MASIA
    # 260, MASK 215 env steps/s) scaled by 74/215, the rate MASK (K=4) achieved per run over whole short-profile
    # runs on two cores (a run's episodes shorten as it learns, one update per episode, and the greedy tests count).
    facts = Facts(
        label="Hallway Group",
        paper_t_max=2_050_000,
        test_episodes=100,
        headline_metrics=("win_group", "return"),
        random_play={"win_group": 0.029},  # mask/reports/reference.py
        optimum={"win_group": 2.0},  # both groups win (spec 2.5)
        steps_per_s={"qmix": 158.3, "riskq": 118.7, "masia": 89.5, "mask": 74.0, "random_k": 74.0},
        useful_agents=useful_agents,
    )
    n_actions = 3
    metric_names = ("return", "length", "win_group", "battle_won")
    STATE_FIELDS = ("pos", "agent_active", "group_active", "wins", "fails", "t", "ret")

    def __init__(self, num_envs: int = 1, **params):
        self.params = self._validate(**params)
        self.lengths = np.array(self.params["lengths"], dtype=np.int64)
        self.group_ids = np.array(self.params.get("group_ids", (0,) * len(self.lengths)), dtype=np.int64)
        self.n_agents = len(self.lengths)
        self.n_groups = int(self.group_ids.max()) + 1
        self.reward_win = self.params["reward"]
        self.episode_limit = self.params["episode_limit"]
        self.retry = self.params.get("simultaneous", "shipped") == "retry"
        self.penalty = self.params.get("penalty_factor", 1.5) * self.reward_win
        # membership[i, g] = 1.0 if agent i is in group g; group sizes
        self._membership = (self.group_ids[:, None] == np.arange(self.n_groups)).astype(np.float64)
        self._group_size = self._membership.sum(0)
        self._lengths_f = self.lengths.astype(np.float64)
        self.obs_dim, self.state_dim = self._dims(self.n_agents)
        super().__init__(num_envs)

    _validate = staticmethod(hallway_group_params)

    @staticmethod
    def _dims(n_agents: int) -> tuple[int, int]:
        return 2, 2 * n_agents

    @classmethod
    def spec_for(cls, **params) -> EnvSpec:
        p = cls._validate(**params)
        n = len(p["lengths"])
        obs_dim, state_dim = cls._dims(n)
        return EnvSpec(
            cls.name, n, cls.n_actions, obs_dim, state_dim, p["episode_limit"], cls.metric_names, p
        )

    def obs_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-agent ``(low, high)`` of the observation, each [N, d_o]."""
        high = np.stack([self._lengths_f, np.ones(self.n_agents)], axis=1)
        return np.zeros_like(high), high

    def state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """``(low, high)`` of the state, each [d_s] (the state is the concatenated observations)."""
        low, high = self.obs_bounds()
        return low.ravel(), high.ravel()

    def _allocate(self) -> None:
        B, N, G = self.num_envs, self.n_agents, self.n_groups
        self.pos = np.zeros((B, N), dtype=np.int64)
        self.agent_active = np.ones((B, N), dtype=bool)
        self.group_active = np.ones((B, G), dtype=bool)
        self.wins = np.zeros(B, dtype=np.int64)
        self.fails = np.zeros(B, dtype=np.int64)
        self.t = np.zeros(B, dtype=np.int64)
        self.ret = np.zeros(B, dtype=np.float64)
        self._win_group_info = np.zeros(B, dtype=np.int64)

    def _reset_copies(self, mask: np.ndarray) -> None:
        # spec 1.2 / 2.1: positions uniform on {1..L_i}, everything active, counters zero.
        u = self._draw(self.n_agents, mask)
        fresh = (u * self._lengths_f).astype(np.int64) + 1
        self.pos[mask] = fresh[mask]
        self.agent_active[mask] = True
        self.group_active[mask] = True
        for counter in (self.wins, self.fails, self.t, self.ret):
            counter[mask] = 0

    def _advance(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        # spec 2.2 steps 1-2: count the step; active agents move, clamped to [0, L_i].
        self.t += 1
        before = self.pos
        moved = np.minimum(np.maximum(before + _MOVE[actions] * self.agent_active, 0), self.lengths)
        # step 3: a group wins if all its members are at 0, fails if some (not all) are; only open groups.
        at_goal = (moved == 0).astype(np.float64) @ self._membership  # [B, G] members at the goal
        won = self.group_active & (at_goal == self._group_size)
        failed = self.group_active & (at_goal > 0) & ~won
        closed = won | failed
        k = won.sum(1)
        reward = self.reward_win * k
        self.wins += k
        self.fails += failed.sum(1)
        self.group_active &= ~closed
        self.agent_active &= ~closed[:, self.group_ids]
        # step 4: info.win_group is read before the correction (spec 2.5 edge case).
        self._win_group_info = self.wins.copy()
        # step 5: simultaneous arrival of k > 1 groups.
        simultaneous = k > 1
        if np.count_nonzero(simultaneous):
            penalised = won & simultaneous[:, None]
            members = penalised[:, self.group_ids]
            reward = np.where(simultaneous, reward - self.penalty * k, reward)
            self.wins -= np.where(simultaneous, k, 0)
            self.agent_active |= members  # reactivated; "as shipped" they stay at the goal
            if self.retry:
                moved = np.where(members, before, moved)
                self.group_active |= penalised
                self._win_group_info = self.wins.copy()
        self.pos = moved
        self.ret += reward
        # step 6: win, all failed, or the limit (a truncation unless the step is also terminal).
        terminated = (self.wins == self.n_groups) | (self.fails == self.n_groups)
        truncated = ~terminated & (self.t >= self.episode_limit)
        return reward, terminated, truncated

    def _observe(self) -> tuple[np.ndarray, np.ndarray]:
        obs = np.empty((self.num_envs, self.n_agents, 2))
        obs[:, :, 0] = self.pos
        obs[:, :, 1] = self.agent_active
        return obs, obs.reshape(self.num_envs, -1).copy()

    def _metrics(self) -> dict[str, np.ndarray]:
        return {
            "return": self.ret.copy(),
            "length": self.t.astype(np.float64),
            "win_group": self._win_group_info.astype(np.float64),
            "battle_won": (self.wins == self.n_groups).astype(np.float64),
        }

    # ---- pictures (used by the PettingZoo face) --------------------------------------------------------
    def render_ansi(self, b: int = 0) -> str:
        """One line per agent: ``G`` the goal cell, ``A``/``a`` the agent (active/frozen), ``.`` a cell."""
        lines = [
            f"{self.name}  t={self.t[b]}/{self.episode_limit}  return={self.ret[b]:g}"
            + (f"  wins={self.wins[b]} fails={self.fails[b]}" if self.n_groups > 1 else "")
        ]
        for i in range(self.n_agents):
            cells = ["G"] + ["."] * int(self.lengths[i])
            cells[self.pos[b, i]] = "A" if self.agent_active[b, i] else "a"
            g = self.group_ids[i]
            state = "open" if self.group_active[b, g] else "closed"
            lines.append(f"agent_{i:<3d} g{g} {state:<6s} |{''.join(cells)}|")
        return "\n".join(lines)

    def render_rgb(self, b: int = 0, cell: int = 8) -> np.ndarray:
        """A [N*cell, (max L + 1)*cell, 3] uint8 picture: goal column green, agents coloured by group."""
        palette = np.array(
            [
                [31, 119, 180],
                [255, 127, 14],
                [44, 160, 44],
                [214, 39, 40],
                [148, 103, 189],
                [140, 86, 75],
                [227, 119, 194],
                [127, 127, 127],
            ],
            dtype=np.uint8,
        )
        width = int(self.lengths.max()) + 1
        grid = np.full((self.n_agents, width, 3), 255, dtype=np.uint8)
        for i in range(self.n_agents):
            grid[i, : self.lengths[i] + 1] = 220
            grid[i, 0] = (170, 230, 170)
            colour = palette[self.group_ids[i] % len(palette)]
            grid[i, self.pos[b, i]] = colour if self.agent_active[b, i] else colour // 2
        return np.repeat(np.repeat(grid, cell, axis=0), cell, axis=1)


class HallwayCore(HallwayGroupCore):
    """B copies of the two-agent Hallway (spec 1): one group, observation ``[position_i]``, state = positions."""

    name = "hallway"
    param_docs = HALLWAY_DOCS
    facts = Facts(
        label="Hallway", paper_t_max=2_050_000, test_episodes=100, headline_metrics=("return", "battle_won")
    )
    metric_names = ("return", "length", "battle_won")
    _validate = staticmethod(hallway_params)

    @staticmethod
    def _dims(n_agents: int) -> tuple[int, int]:
        return 1, n_agents

    def obs_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        high = self._lengths_f[:, None].copy()
        return np.zeros_like(high), high

    def _observe(self) -> tuple[np.ndarray, np.ndarray]:
        state = self.pos.astype(np.float64)
        return state[:, :, None].copy(), state

    def _metrics(self) -> dict[str, np.ndarray]:
        m = super()._metrics()
        del m["win_group"]
        return m
