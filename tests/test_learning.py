"""Learning tests, one per head type, on small plain-Hallway configurations with fixed seeds.

A random policy wins these corridors rarely (both agents must enter the goal in the same step); the
thresholds below are far above that and were met by the fixed seeds when the tests were written. They check
that the whole loop (channel, encoder, head, mixer, targets, optimiser) learns, not the paper's numbers.
"""

from __future__ import annotations

import pytest

from mask import schema, tracking
from mask.config import resolve
from mask.train import train

SMALL = {"env": "hallway", "seed": 1, "test_interval": 1000, "test_episodes": 50, "epsilon_anneal_steps": 3000,
         "target_update_interval": 50, "target_update_unit": "updates", "batch_size": 16, "buffer_size": 500,
         "lr": 1e-3, "log_interval": 1000, "checkpoint_interval": 100_000}


def _best_win_rate(overrides: dict, experiment: str) -> float:
    result = train(resolve({**SMALL, **overrides}), experiment=experiment)
    assert result.status == "FINISHED", result.reason
    history = tracking.metric_history(result.run_id, schema.M_TEST_BATTLE_WON)
    return max(m.value for m in history if m.step >= 4000)


@pytest.mark.slow
def test_iqn_head_mask_learns_a_3_3_corridor(home):
    rate = _best_win_rate({"algo": "mask", "t_max": 6000, "env.lengths": [3, 3], "env.episode_limit": 10},
                          "learn-iqn")
    assert rate >= 0.9


@pytest.mark.slow
def test_scalar_head_masia_learns_a_2_2_corridor(home):
    rate = _best_win_rate({"algo": "masia", "t_max": 6000, "env.lengths": [2, 2], "env.episode_limit": 8},
                          "learn-q")
    assert rate >= 0.9


@pytest.mark.slow
def test_quantile_head_riskq_learns_a_2_2_corridor(home):
    rate = _best_win_rate({"algo": "riskq", "t_max": 10000, "env.lengths": [2, 2], "env.episode_limit": 8},
                          "learn-qr")
    assert rate >= 0.9
