"""The episode-trace artifact: one greedy episode of a trained policy, step by step.

The trainer logs it at the end of a run as the JSON artifact ``traces/episode.json``::

    mlflow.log_dict(make_trace(...), TRACE_ARTIFACT)

and ``make figures`` draws the schedule raster, the MACF trajectories, Figure 4's useful grant share
(``useful_grant_share``) and the plateau diagnosis from it. Format
(``"format": "mask.trace.v1"``); T = steps of the episode, N = agents, d_o = observation size; entry t of
every per-step list belongs to environment step t (t = 0..T-1) of the episode:

=============  ==============  ==========================================================================
key            type            meaning
=============  ==============  ==========================================================================
format         str             ``"mask.trace.v1"``
env, algo      str             environment and algorithm registry names (``"macf"``, ``"mask"``)
n_agents       int             N
n_steps        int             T
t_env          int | null      training environment steps of the policy that played the episode
seed           int | null      the episode's reset seed
k              int | null      channel access constraint K (null for channels without K)
erasure_p      float | null    probability that a score reaches the arbiter
dt             float | null    seconds of simulated time per environment step (MACF: 0.1)
env_params     {str: float}    constants worth drawing, e.g. ``{"goal": 2.5, "speed_limit": 1.0}``
obs            [T][N][d_o]     float, the observation agent i acted on at step t
actions        [T][N]          int, the action agent i took at step t
rewards        [T]             float, the team reward received for step t
scores         [T][N] | null   float, A-SIG importance score c_i^t computed by agent i (before erasure)
scheduled      [T][N] | null   bool, agent i granted a channel by the arbiter at step t
transmit       [T][N] | null   bool, agent i actually transmitted at step t (scheduled and score delivered)
positions      [T][N] | null   float, MACF: position x_i at step t (the state obs[t] was taken from)
velocities     [T][N] | null   float, MACF: speed v_i at step t
=============  ==============  ==========================================================================

Channel fields are null for algorithms without a learned scheduler (scores) or without a channel;
positions and velocities are null outside MACF.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from mask import envs

TRACE_ARTIFACT = "traces/episode.json"
TRACE_FORMAT = "mask.trace.v1"
_PER_AGENT = ("scores", "scheduled", "transmit", "positions", "velocities")
_BOOL = ("scheduled", "transmit")


def make_trace(
    *,
    env: str,
    algo: str,
    obs,
    actions,
    rewards,
    scores=None,
    scheduled=None,
    transmit=None,
    positions=None,
    velocities=None,
    t_env: int | None = None,
    seed: int | None = None,
    k: int | None = None,
    erasure_p: float | None = None,
    dt: float | None = None,
    env_params: Mapping[str, float] | None = None,
) -> dict:
    """A JSON-ready trace dict from plain arrays (shapes as in the module docstring); raises ValueError."""
    obs = np.asarray(obs, dtype=np.float64)
    if obs.ndim != 3:
        raise ValueError(f"obs must be [T][N][d_o], got shape {obs.shape}")
    n_steps, n_agents = obs.shape[:2]
    actions = _checked("actions", actions, (n_steps, n_agents), np.int64)
    rewards = _checked("rewards", rewards, (n_steps,), np.float64)
    per_agent = {
        "scores": scores,
        "scheduled": scheduled,
        "transmit": transmit,
        "positions": positions,
        "velocities": velocities,
    }
    trace = {
        "format": TRACE_FORMAT,
        "env": env,
        "algo": algo,
        "n_agents": int(n_agents),
        "n_steps": int(n_steps),
        "t_env": None if t_env is None else int(t_env),
        "seed": None if seed is None else int(seed),
        "k": None if k is None else int(k),
        "erasure_p": None if erasure_p is None else float(erasure_p),
        "dt": None if dt is None else float(dt),
        "env_params": {str(key): float(v) for key, v in (env_params or {}).items()},
        "obs": obs.tolist(),
        "actions": actions.tolist(),
        "rewards": rewards.tolist(),
    }
    for name, value in per_agent.items():
        dtype = bool if name in _BOOL else np.float64
        trace[name] = None if value is None else _checked(name, value, (n_steps, n_agents), dtype).tolist()
    return trace


def _checked(name: str, value, shape: tuple[int, ...], dtype) -> np.ndarray:
    array = np.asarray(value, dtype=dtype)
    if array.shape != shape:
        raise ValueError(f"{name} must have shape {list(shape)}, got {list(array.shape)}")
    return array


@dataclass(frozen=True)
class Trace:
    """A parsed trace: the dict's fields as arrays (``None`` where the dict has null)."""

    env: str
    algo: str
    n_agents: int
    n_steps: int
    t_env: int | None
    k: int | None
    erasure_p: float | None
    dt: float | None
    env_params: dict[str, float]
    actions: np.ndarray
    rewards: np.ndarray
    scores: np.ndarray | None
    scheduled: np.ndarray | None
    transmit: np.ndarray | None
    positions: np.ndarray | None
    velocities: np.ndarray | None
    obs: np.ndarray | None = None  # [T, N, d_o]

    @property
    def time(self) -> np.ndarray:
        """Simulated time of each step in seconds (step index when ``dt`` is unknown)."""
        return np.arange(self.n_steps) * (self.dt or 1.0)


def parse_trace(data: Mapping) -> Trace:
    """Validate a trace dict (as written by ``make_trace``) and turn it into arrays; raises ValueError."""
    if data.get("format") != TRACE_FORMAT:
        raise ValueError(f"not a {TRACE_FORMAT} trace (format {data.get('format')!r})")
    shape = (data["n_steps"], data["n_agents"])
    fields = {
        name: None
        if data.get(name) is None
        else _checked(name, data[name], shape, bool if name in _BOOL else np.float64)
        for name in _PER_AGENT
    }
    return Trace(
        env=data["env"],
        algo=data["algo"],
        n_agents=data["n_agents"],
        n_steps=data["n_steps"],
        t_env=data.get("t_env"),
        k=data.get("k"),
        erasure_p=data.get("erasure_p"),
        dt=data.get("dt"),
        env_params=dict(data.get("env_params") or {}),
        actions=_checked("actions", data["actions"], shape, np.int64),
        rewards=_checked("rewards", data["rewards"], shape[:1], np.float64),
        obs=None if data.get("obs") is None else _observations(data["obs"], shape),
        **fields,
    )


def _observations(value, shape: tuple[int, int]) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[:2] != shape:
        raise ValueError(f"'obs' has shape {arr.shape}, expected {shape} x d_o")
    return arr


@dataclass(frozen=True)
class GrantShare:
    """How informative a Hallway Group schedule was, on its *contested* steps (``grant_counts``)."""

    granted: float  # share of the slots granted on contested steps that went to useful agents
    chance: float  # share of the agent-steps of the contested steps that were useful
    steps: int  # contested steps


def grant_counts(useful: np.ndarray, scheduled: np.ndarray) -> np.ndarray:
    """[..., N] bool *useful* agents (``Facts.useful_agents``) and granted ones at the same steps -> int64
    counts ``[contested steps, granted slots, granted slots that went to useful agents, useful agent-steps]``
    over the *contested* steps, those on which some but not all agents are useful. On the other steps every
    schedule grants the same share (all or nothing useful), so they would only pull every scheduler toward the
    same number. Counts of several episodes add up (``Trainer.evaluate`` sums them over its test episodes)."""
    useful = np.asarray(useful, dtype=bool)
    scheduled = np.asarray(scheduled, dtype=bool)
    n_useful = useful.sum(axis=-1)
    contested = (n_useful > 0) & (n_useful < useful.shape[-1])
    granted, hit = scheduled[contested], useful[contested]
    return np.array([contested.sum(), granted.sum(), (granted & hit).sum(), hit.sum()], dtype=np.int64)


def grant_share(counts: np.ndarray, n_agents: int) -> GrantShare | None:
    """The :class:`GrantShare` of ``grant_counts``: ``granted``, the share of the channel slots granted on
    contested steps that went to useful agents; ``chance``, the share of the contested agent-steps that were
    useful, which is what K agents drawn uniformly at random each step get in expectation (each agent is
    granted with probability K/N). None without a contested step with a grant (K = 0 grants nothing); at K = N
    every agent is granted, so ``granted`` equals ``chance`` by construction."""
    steps, granted, hit, useful = (int(c) for c in counts)
    if granted == 0:
        return None
    return GrantShare(hit / granted, useful / (steps * n_agents), steps)


def useful_agents(trace: Trace) -> np.ndarray | None:
    """[T, N] whether agent i is *useful* at step t (the environment's ``Facts.useful_agents``; Hallway Group:
    its group is still open and it is not at the goal). None for an environment that does not define it or a
    trace without observations."""
    if trace.obs is None:
        return None
    if trace.env not in envs.names():
        return None
    fact = envs.facts(trace.env).useful_agents
    return None if fact is None else fact(trace.obs)


def useful_grant_share(trace: Trace) -> GrantShare | None:
    """How informative the schedule of one traced episode was (``grant_counts``, ``grant_share``). None without
    a schedule, for an environment without ``useful_agents``, or as ``grant_share``."""
    useful = useful_agents(trace)
    if useful is None or trace.scheduled is None:
        return None
    return grant_share(grant_counts(useful, trace.scheduled), trace.n_agents)
