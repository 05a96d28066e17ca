"""The batched-environment contract (docs/ARCHITECTURE.md section 1) and the shared machinery of the cores.

:class:`BatchedEnv` is the interface the trainer codes against; the cores (Hallway, Hallway Group, MACF) and
the generic PettingZoo adapter implement it. :class:`ArrayCore` holds what the three cores share: the
counter-based generator of each copy, seeding, automatic reset of finished copies, ``get_state`` /
``set_state``, and the assembly of :class:`StepResult`. A concrete core only says how to reset some copies,
how to advance all copies one step, and how to read observations and the state out of its arrays.
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mask import schema
from mask.envs import rng


@dataclass(frozen=True)
class EnvSpec:
    """What the trainer needs to know about an environment before building it."""

    name: str
    n_agents: int
    n_actions: int
    obs_dim: int
    state_dim: int
    episode_limit: int
    metric_names: tuple[str, ...]
    params: dict[str, Any]


@dataclass(frozen=True)
class Facts:
    """What the harness knows about an environment besides its dynamics, declared with it (a core's ``facts``,
    or ``mask.envs.register(..., facts=...)``) and read through ``mask.envs.facts(name)``. Metrics are named as
    the environment's per-episode metrics (``metric_names``: "return", "win_group"); the test metric of one is
    ``mask.schema.test_mean(name)``."""

    label: str = ""  # how figures and tables name it ("Hallway Group"); empty: its registered name
    paper_t_max: int | None = None  # env steps of training in the paper's protocol (None: RunConfig's t_max)
    test_episodes: int = 10  # greedy episodes per evaluation in the paper's protocol
    headline_metrics: tuple[str, ...] = ("return",)  # what its reports draw when a file names none
    # mean of each metric under uniform random play (mask.reports.reference.random_play recomputes them): the
    # untrained level the claims and the study reports compare against
    random_play: Mapping[str, float] = field(default_factory=dict)
    optimum: Mapping[str, float] = field(default_factory=dict)  # the best value of a metric, where known
    # algorithm -> env steps/s per run with training, one run per core: the wall-time estimate's fallback until
    # a store has measured its own (mask/throughput.py)
    steps_per_s: Mapping[str, float] = field(default_factory=dict)
    # [..., N, d_o] observations -> [..., N] bool: whether agent i's observation is one the team can still act
    # on (Hallway Group: its group open and it not at the goal). Defines how informative a schedule is
    # (mask.traces.grant_counts: the test/useful_grant_* metrics, Figure 4's share); None: not defined
    useful_agents: Callable[[np.ndarray], np.ndarray] | None = None

    def headline_tests(self) -> tuple[str, ...]:
        """The test metrics of ``headline_metrics`` (``test/<name>_mean``)."""
        return tuple(schema.test_mean(m) for m in self.headline_metrics)


@dataclass(slots=True)
class StepResult:
    """One batched step. ``obs``/``state`` are the *next* observations (fresh reset ones for finished copies);
    ``final_obs``/``final_state`` are the last observations of the episode for finished copies and equal to
    ``obs``/``state`` elsewhere. ``episode[name][b]`` is valid where ``terminated[b] | truncated[b]``.
    ``avail`` may be a shared read-only array: copy it before writing to it."""

    obs: np.ndarray  # [B, N, d_o] float64
    state: np.ndarray  # [B, d_s] float64
    reward: np.ndarray  # [B] float64
    terminated: np.ndarray  # [B] bool
    truncated: np.ndarray  # [B] bool (time limit), never both true
    final_obs: np.ndarray  # [B, N, d_o] float64
    final_state: np.ndarray  # [B, d_s] float64
    avail: np.ndarray  # [B, N, A] bool
    episode: dict[str, np.ndarray]  # per-episode metrics, each [B]


class BatchedEnv(abc.ABC):
    """B copies of one environment stepped together. See docs/ARCHITECTURE.md section 1."""

    name: str
    num_envs: int
    n_agents: int
    n_actions: int
    obs_dim: int
    state_dim: int
    episode_limit: int
    metric_names: tuple[str, ...]
    facts: Facts = Facts()

    @abc.abstractmethod
    def reset(self, seed: int | Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Reset every copy; returns ``(obs [B,N,d_o], state [B,d_s])``."""

    @abc.abstractmethod
    def step(self, actions: np.ndarray) -> StepResult:
        """Apply ``actions [B,N]`` (ints); finished copies are reset automatically."""

    @abc.abstractmethod
    def avail_actions(self) -> np.ndarray:
        """``[B,N,A]`` bool mask of the actions available for the current observations."""

    @abc.abstractmethod
    def get_state(self) -> dict[str, np.ndarray]:
        """The full state (including RNG counters) as a dict of arrays, for exact checkpoint/resume."""

    @abc.abstractmethod
    def set_state(self, state: dict[str, np.ndarray]) -> None:
        """Restore a dict produced by :meth:`get_state` on an environment with the same parameters."""

    def trace_fields(self, states: np.ndarray) -> dict[str, Any]:
        """What this environment adds to an episode trace (``mask.traces``: ``positions``,
        ``velocities``, ``dt``, ``env_params``), from the episode's states ``[T, d_s]``: nothing by default."""
        return {}

    @property
    def spec(self) -> EnvSpec:
        return EnvSpec(
            self.name,
            self.n_agents,
            self.n_actions,
            self.obs_dim,
            self.state_dim,
            self.episode_limit,
            self.metric_names,
            {},
        )


def _readonly(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


class ArrayCore(BatchedEnv):
    """Shared machinery of the array cores; subclasses define the dynamics.

    Subclasses set ``STATE_FIELDS`` (the names of their per-copy arrays, each with leading dim B) and
    implement :meth:`_allocate`, :meth:`_reset_copies`, :meth:`_advance`, :meth:`_observe` and
    :meth:`_metrics`. All actions are always available in the three cores.
    """

    STATE_FIELDS: tuple[str, ...] = ()
    #: Reset finished copies inside :meth:`step` (the PettingZoo face turns this off and resets explicitly,
    #: which consumes the same draws, so that it can still render the final frame).
    autoreset: bool = True

    def __init__(self, num_envs: int):
        if not isinstance(num_envs, (int, np.integer)) or isinstance(num_envs, bool) or num_envs < 1:
            raise ValueError(f"num_envs: must be a positive int, got {num_envs!r}")
        self.num_envs = int(num_envs)
        self.key = rng.entropy_keys(self.num_envs)
        self.counter = np.zeros(self.num_envs, dtype=np.uint64)
        self._allocate()
        self._all = np.ones(self.num_envs, dtype=bool)
        self._avail = _readonly(np.ones((self.num_envs, self.n_agents, self.n_actions), dtype=bool))
        self._no_episode = {m: _readonly(np.zeros(self.num_envs)) for m in self.metric_names}
        self._reset_copies(self._all)
        self._obs, self._st = self._observe()

    # ---- what a core defines -------------------------------------------------------------------------
    @abc.abstractmethod
    def _allocate(self) -> None:
        """Create the per-copy arrays named in ``STATE_FIELDS`` (their values are set by the first reset)."""

    @abc.abstractmethod
    def _reset_copies(self, mask: np.ndarray) -> None:
        """Start a new episode in the copies where ``mask`` ([B] bool) is true, drawing from their streams."""

    @abc.abstractmethod
    def _advance(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Advance every copy one step; returns ``(reward, terminated, truncated)``, each [B]."""

    @abc.abstractmethod
    def _observe(self) -> tuple[np.ndarray, np.ndarray]:
        """New arrays ``(obs [B, N, d_o], state [B, d_s])``, float64, read from the current per-copy arrays."""

    @abc.abstractmethod
    def _metrics(self) -> dict[str, np.ndarray]:
        """The episode metrics of every copy as they stand now (read at the final step)."""

    # ---- the contract ---------------------------------------------------------------------------------
    def _draw(self, n: int, mask: np.ndarray | None = None) -> np.ndarray:
        """``n`` uniforms per copy ([B, n]); advances the counters of the copies in ``mask`` (all if None).

        Rows outside ``mask`` are computed but not consumed (their counters do not move)."""
        u = rng.uniform(self.key, self.counter, n)
        if mask is None:
            self.counter += np.uint64(n)
        else:
            self.counter += mask.astype(np.uint64) * np.uint64(n)
        return u

    def reset(self, seed: int | Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Reset all copies. With a seed each copy restarts its stream from the seed's key (counter 0);
        with ``None`` each copy continues its own stream (entropy-seeded until the first seeded reset)."""
        if seed is not None:
            self.key = rng.keys_from_seeds(rng.copy_seeds(seed, self.num_envs))
            self.counter = np.zeros(self.num_envs, dtype=np.uint64)
        self._reset_copies(self._all)
        self._obs, self._st = self._observe()
        return self._obs, self._st

    def step(self, actions: np.ndarray) -> StepResult:
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs, self.n_agents) or actions.dtype.kind not in "iu":
            raise ValueError(
                f"actions: expected ints of shape {(self.num_envs, self.n_agents)}, "
                f"got {actions.dtype} {actions.shape}"
            )
        if actions.dtype != np.int64:
            actions = actions.astype(np.int64)
        if np.count_nonzero(actions.view(np.uint64) >= self.n_actions):  # negatives wrap to huge values
            raise ValueError(f"actions: expected ints in 0..{self.n_actions - 1}")
        reward, terminated, truncated = self._advance(actions)
        obs, st = self._observe()
        done = terminated | truncated
        any_done = np.count_nonzero(done) > 0  # count_nonzero is much cheaper than .any() on small arrays
        if self.autoreset and any_done:
            episode = self._metrics()
            final_obs, final_state = obs, st
            self._reset_copies(done)
            obs, st = self._observe()
        else:
            episode = self._metrics() if any_done else self._no_episode
            final_obs, final_state = obs.copy(), st.copy()
        self._obs, self._st = obs, st
        return StepResult(
            obs, st, reward, terminated, truncated, final_obs, final_state, self._avail, episode
        )

    def avail_actions(self) -> np.ndarray:
        return self._avail

    def observations(self) -> tuple[np.ndarray, np.ndarray]:
        """The current ``(obs, state)`` (after the last reset or step)."""
        return self._obs, self._st

    def get_state(self) -> dict[str, np.ndarray]:
        fields = ("key", "counter") + self.STATE_FIELDS
        return {f: np.array(getattr(self, f), copy=True) for f in fields}

    def set_state(self, state: dict[str, np.ndarray]) -> None:
        fields = ("key", "counter") + self.STATE_FIELDS
        missing, extra = set(fields) - set(state), set(state) - set(fields)
        if missing or extra:
            raise ValueError(
                f"set_state: missing fields {sorted(missing)}, unexpected fields {sorted(extra)}"
            )
        for f in fields:
            cur, new = getattr(self, f), np.asarray(state[f])
            if new.shape != cur.shape:
                raise ValueError(f"set_state: field {f!r} has shape {new.shape}, expected {cur.shape}")
            setattr(self, f, new.astype(cur.dtype, copy=True))
        self._obs, self._st = self._observe()

    @classmethod
    @abc.abstractmethod
    def spec_for(cls, **params) -> EnvSpec:
        """The :class:`EnvSpec` for these parameters, validated, without building the core."""

    @property
    def spec(self) -> EnvSpec:
        return self.spec_for(**self.params)
