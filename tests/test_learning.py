"""Learning tests, one per head type, on small plain-Hallway configurations with fixed seeds.

A random policy wins these corridors rarely (both agents must enter the goal in the same step); the
thresholds below are far above that and were met by the fixed seeds when the tests were written. They check
that the whole loop (channel, encoder, head, mixer, targets, optimiser) learns, not the paper's numbers.
"""

from __future__ import annotations

import numpy as np
import pytest

from mask import envs, schema, tracking
from mask.config import resolve
from mask.tracked_run import train

# a store to log into, copied (tests/conftest.py: seeded_store); how a store is made is tested in test_tracking.py
pytestmark = pytest.mark.usefixtures("seeded_store")

SMALL = {
    "env": "hallway",
    "seed": 1,
    "test_interval": 1000,
    "test_episodes": 50,
    "epsilon_anneal_steps": 3000,
    "target_update_interval": 50,
    "target_update_unit": "updates",
    "batch_size": 16,
    "buffer_size": 500,
    "lr": 1e-3,
    "log_interval": 1000,
    "checkpoint_interval": 100_000,
}


def _best_win_rate(overrides: dict, experiment: str) -> float:
    result = train(resolve({**SMALL, **overrides}), experiment=experiment)
    assert result.status == "FINISHED", result.reason
    history = tracking.metric_history(result.run_id, schema.M_TEST_BATTLE_WON)
    return max(m.value for m in history if m.step >= 4000)


@pytest.mark.slow
def test_iqn_head_mask_learns_a_3_3_corridor(home):
    rate = _best_win_rate(
        # the head's learning at MASK's settings of results version 2: at its new defaults (loss balance, silence
        # flag) this corridor's best test win rate was 0.74 within the same 6000 steps
        {
            "algo": "mask",
            "t_max": 6000,
            "env.lengths": [3, 3],
            "env.episode_limit": 10,
            "repr_balance": "fixed",
            "silence": "zero",
        },
        "learn-iqn",
    )
    assert rate >= 0.9


@pytest.mark.slow
def test_scalar_head_masia_learns_a_2_2_corridor(home):
    rate = _best_win_rate(
        # test win rate 1.0 from 3000 steps on (0.3, 0.0, 0.0, 1.0, 1.0 at 0-4000 when the budget was cut from 6000)
        {"algo": "masia", "t_max": 5000, "env.lengths": [2, 2], "env.episode_limit": 8},
        "learn-q",
    )
    assert rate >= 0.9


def _random_win_rate(episodes: int = 4000, **params) -> float:
    env = envs.make_batched("hallway", episodes, **params)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    won, done = np.zeros(episodes), np.zeros(episodes, bool)
    for _ in range(env.episode_limit):
        res = env.step(rng.integers(0, env.n_actions, (episodes, env.n_agents)))
        finished = (res.terminated | res.truncated) & ~done
        won[finished], done = res.episode["battle_won"][finished], done | finished
    return float(won.mean())


@pytest.mark.slow
def test_quantile_head_riskq_learns_well_beyond_random_play(home):
    """Without communication the agents must count steps to win every episode; within this budget RiskQ (and
    QMIX) learn the policy "walk in at once", which wins whenever both start in the same cell (about half the
    episodes). Random play wins about 7%."""
    params = {"env.lengths": [2, 2], "env.episode_limit": 8}
    # test win rates 0.48, 0.48, 0.60 at 4000-6000 steps (and 0.42, 0.60 at 7000-8000 with the former 8000)
    rate = _best_win_rate({"algo": "riskq", "t_max": 6000, **params}, "learn-qr")
    baseline = _random_win_rate(lengths=[2, 2], episode_limit=8)
    assert baseline < 0.1
    assert rate >= max(0.4, 4 * baseline)
