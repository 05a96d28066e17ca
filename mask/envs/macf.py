"""MACF: Multi-Agent Car Following (RiskQ ``macf``, class ``MultiAgentCar``, map ``macf_opt``).

Rules follow docs/ENVIRONMENTS.md section 3 ("spec 3.3" etc.). Two cars on a line start at
rest at 0 and must both stop inside ``|x - 2.5| < 0.01``. Quirks reproduced as shipped:

* the 21 accelerations ``(2/21)*k + (-1)`` have no zero and top out at 19/21 (spec 3.2);
* speed is capped at 1.8 on the way up only, with the split step ``t1`` rounded to 2 decimals by
  ``np.round`` (half to even); there is no lower speed bound and no position bound (spec 3.3);
* the crash draw uses the *post-update*, *signed* velocity: ``P = 0.4*(v - 1)`` when ``|v| > 1``, so
  reversing fast counts as overspeed but never crashes; a crash only costs reward (spec 3.3);
* a car that reaches gets +5 but is snapped to (2.5, 0) only at the start of the next step (spec 3.3);
* every float64 operation is done in the original's order (spec 3.3a): positions lie on a lattice and a
  different order flips the 0.3 proximity bonus on exact ties.

Departures: the crash draws come from each copy's counter-based stream (two draws per
step, one per car, whether or not the car is overspeeding) instead of Python's ``random``; hitting the
limit is a truncation unless both cars reach on that step (spec 4.5).
"""

from __future__ import annotations

import numpy as np

from mask.envs import params as P
from mask.envs.core import ArrayCore, EnvSpec, Facts

N_ACTIONS = 21
ACCELERATIONS = np.array([(2 / 21) * k + (-1) for k in range(N_ACTIONS)])  # spec 3.2 / 3.3a
TARGET, DT, SPEED_MAX, SPEED_LIMIT, RISK_DELTA, OBS_RANGE, REACH_TOL = 2.5, 0.1, 1.8, 1.0, 0.4, 0.3, 0.01
REACH_BONUS, CRASH_COST, PROXIMITY_BONUS, COMPLETION_BONUS, STEP_COST = 5.0, 1.0, 1.0, 10.0, -1.0

_OWN_PAIR = np.array([[True, True, False, False], [False, False, True, True]])

MACF_DEFAULTS = {"episode_limit": 200}
MACF_DOCS = {"episode_limit": "steps before the episode is cut off (everything else is fixed by the map)"}
_HINTS = {"n_agents": "MACF always has 2 cars", "map_name": "only 'macf_opt' exists and it is built in"}


def macf_params(**given) -> dict:
    """Validated MACF parameters: only the episode limit is free (spec 3.1: everything else is hard-coded)."""
    p = P.merge("macf", MACF_DEFAULTS, given, _HINTS)
    return {"episode_limit": P.positive_int("macf", "episode_limit", p["episode_limit"])}


class MACFCore(ArrayCore):
    """B copies of MACF. Observation ``[x0, v0, x1, v1]`` with the other car zeroed beyond 0.3; state the same,
    unmasked (spec 3.5)."""

    name = "macf"
    param_docs = MACF_DOCS
    # The paper's protocol: RiskQ's budget (spec 3.7) with 10 test episodes. Throughput: rates measured per run
    # with two runs on two cores, over whole runs (MASK (K=1) 200k steps, the others 500k).
    facts = Facts(
        label="MACF",
        paper_t_max=2_010_000,
        test_episodes=10,
        headline_metrics=("return", "crashes"),
        random_play={"return": -2572.89},  # mask/reports/reference.py
        steps_per_s={"qmix": 478.0, "riskq": 282.0, "masia": 399.0, "mask": 362.0, "random_k": 362.0},
    )
    n_agents = 2
    n_actions = N_ACTIONS
    obs_dim = 4
    state_dim = 4
    metric_names = ("return", "length", "crashes", "reached", "overspeed")
    STATE_FIELDS = ("x", "v", "reached", "t", "ret", "crashes", "overspeed")

    def __init__(self, num_envs: int = 1, **params):
        self.params = macf_params(**params)
        self.episode_limit = self.params["episode_limit"]
        super().__init__(num_envs)

    @classmethod
    def spec_for(cls, **params) -> EnvSpec:
        p = macf_params(**params)
        return EnvSpec(cls.name, 2, N_ACTIONS, 4, 4, p["episode_limit"], cls.metric_names, p)

    def trace_fields(self, states: np.ndarray) -> dict:
        """Positions and speeds of the cars (state ``[x0, v0, x1, v1]``), the step length and the constants the
        trajectory figure draws (goal, speed limit)."""
        return {
            "positions": states[:, [0, 2]],
            "velocities": states[:, [1, 3]],
            "dt": DT,
            "env_params": {"goal": TARGET, "speed_limit": SPEED_LIMIT},
        }

    def obs_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return np.full((2, 4), -np.inf), np.full((2, 4), np.inf)

    def state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return np.full(4, -np.inf), np.full(4, np.inf)

    def _allocate(self) -> None:
        B = self.num_envs
        self.x = np.zeros((B, 2))
        self.v = np.zeros((B, 2))
        self.reached = np.zeros((B, 2), dtype=bool)
        self.t = np.zeros(B, dtype=np.int64)
        self.ret = np.zeros(B)
        self.crashes = np.zeros(B, dtype=np.int64)
        self.overspeed = np.zeros(B, dtype=np.int64)

    def _reset_copies(self, mask: np.ndarray) -> None:
        # spec 3.1: both cars at rest at 0; no randomness at reset.
        for arr in (self.x, self.v, self.reached, self.t, self.ret, self.crashes, self.overspeed):
            arr[mask] = 0

    def _advance(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        self.t += 1
        x, v = self.x, self.v
        a = ACCELERATIONS[actions]
        # spec 3.3 step 2, in the order of spec 3.3a.
        v_new = v + a * DT
        x_new = x + v * DT + 0.5 * a * DT * DT
        capped = v_new >= SPEED_MAX  # the cap is reached inside the step (only possible with a > 0)
        if np.count_nonzero(capped):
            t1 = np.round(((SPEED_MAX - v) / a) * 100) / 100  # NumPy round: half to even; a is never 0
            t2 = DT - t1
            x_new = np.where(capped, x + (v * t1 + 0.5 * a * t1 * t1) + (SPEED_MAX * t2), x_new)
            v_new = np.where(capped, SPEED_MAX, v_new)
        if np.count_nonzero(
            self.reached
        ):  # cars that reached on an earlier step are snapped and ignore their action
            x_new = np.where(self.reached, TARGET, x_new)
            v_new = np.where(self.reached, 0.0, v_new)
        self.x, self.v = x, v = x_new, v_new
        # step 3 terms, per car: distance penalty, reach bonus (first step within 0.01), crash draw on the
        # post-update signed velocity.
        dist = np.abs(x - TARGET)
        arrived = (dist < REACH_TOL) & ~self.reached
        self.reached |= arrived
        over = np.abs(v) > SPEED_LIMIT
        crash = over & (self._draw(2) <= RISK_DELTA * (v - SPEED_LIMIT))
        self.overspeed += over.sum(1)
        self.crashes += crash.sum(1)
        bonus, cost = REACH_BONUS * arrived, CRASH_COST * crash  # adding 0.0 is exact
        # the reward is accumulated car by car in the original's order
        reward = STEP_COST - dist[:, 0] + bonus[:, 0] - cost[:, 0] - dist[:, 1] + bonus[:, 1] - cost[:, 1]
        # steps 4-6: proximity bonus, completion bonus, termination / time limit.
        reward = reward + PROXIMITY_BONUS * (np.abs(x[:, 0] - x[:, 1]) <= OBS_RANGE)
        terminated = self.reached[:, 0] & self.reached[:, 1]
        reward = reward + COMPLETION_BONUS * terminated
        self.ret += reward
        truncated = ~terminated & (self.t >= self.episode_limit)
        return reward, terminated, truncated

    def _observe(self) -> tuple[np.ndarray, np.ndarray]:
        state = np.empty((self.num_envs, 4))
        state[:, 0::2] = self.x
        state[:, 1::2] = self.v
        # obs_j: its own pair always, the other car's pair only within range (spec 3.5)
        keep = (np.abs(self.x[:, 0] - self.x[:, 1]) <= OBS_RANGE)[:, None, None] | _OWN_PAIR
        return np.where(keep, state[:, None, :], 0.0), state

    def _metrics(self) -> dict[str, np.ndarray]:
        return {
            "return": self.ret.copy(),
            "length": self.t.astype(np.float64),
            "crashes": self.crashes.astype(np.float64),
            "reached": self.reached.sum(1).astype(np.float64),
            "overspeed": self.overspeed.astype(np.float64),
        }

    # ---- pictures (used by the PettingZoo face) --------------------------------------------------------
    _VIEW = (-0.5, 3.0)  # drawn stretch of the line

    def _column(self, x: float, width: int) -> int:
        lo, hi = self._VIEW
        return int(np.clip(round((x - lo) / (hi - lo) * (width - 1)), 0, width - 1))

    def render_ansi(self, b: int = 0, width: int = 71) -> str:
        """The line from -0.5 to 3.0: ``|`` the goal, ``0``/``1`` the cars (``*`` once reached)."""
        lines = [
            f"macf  t={self.t[b]}/{self.episode_limit}  return={self.ret[b]:.2f}  crashes={self.crashes[b]}"
        ]
        for i in (0, 1):
            row = ["-"] * width
            row[self._column(TARGET, width)] = "|"
            row[self._column(self.x[b, i], width)] = "*" if self.reached[b, i] else str(i)
            lines.append(f"car {i} {''.join(row)}  x={self.x[b, i]:+.3f} v={self.v[b, i]:+.3f}")
        return "\n".join(lines)

    def render_rgb(self, b: int = 0, width: int = 140, lane: int = 12) -> np.ndarray:
        """A [2*lane, width, 3] uint8 picture: two lanes, the goal as a green column, cars as coloured blocks."""
        img = np.full((2 * lane, width, 3), 235, dtype=np.uint8)
        img[:, self._column(TARGET, width)] = (60, 170, 60)
        for i, colour in enumerate(((31, 119, 180), (255, 127, 14))):
            c = self._column(self.x[b, i], width)
            img[i * lane + 2 : (i + 1) * lane - 2, max(c - 3, 0) : c + 4] = colour
        return img
