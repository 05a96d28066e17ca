"""Training on a third-party PettingZoo environment through the generic adapter (mask.envs.register)."""

from __future__ import annotations

import numpy as np
import pytest
from test_envs_adapter import ToyEnv

from mask import envs, schema, tracking
from mask.config import ConfigError, resolve
from mask.tracked_run import train
from mask.train import Trainer

# a store to log into, copied (tests/conftest.py: seeded_store); how a store is made is tested in test_tracking.py
pytestmark = pytest.mark.usefixtures("seeded_store")

TOY = {
    "env": "toy_adapter",
    "t_max": 300,
    "batch_size": 3,
    "buffer_size": 50,
    "test_interval": 100,
    "test_episodes": 3,
    "log_interval": 100,
    "checkpoint_interval": 100,
    "n_quantiles": 8,
    "n_target_quantiles": 8,
    "n_approx_quantiles": 8,
}


@pytest.fixture(autouse=True, scope="module")
def toy_registered():
    envs.register("toy_adapter", ToyEnv)
    yield


@pytest.mark.parametrize("algo, k", [("qmix", -1), ("mask", 1), ("riskq", -1)])
def test_every_head_trains_on_a_registered_third_party_env(home, algo, k):
    cfg = resolve({**TOY, "algo": algo, "k": k, "seed": 1})
    assert cfg.n_agents == 2
    result = train(cfg, experiment="adapter")
    assert result.status == "FINISHED", result.reason
    steps = [m.step for m in tracking.metric_history(result.run_id, schema.M_TEST_RETURN)]
    assert steps == [0, 100, 200, 300]


def test_actions_respect_the_third_party_action_masks_and_checkpoints_round_trip(home):
    cfg = resolve({**TOY, "algo": "mask", "k": 1, "seed": 2, "epsilon_start": 1.0, "epsilon_end": 1.0})
    trainer = Trainer(cfg)
    for _ in range(200):
        trainer.collect_step()
    buf = trainer.buffer
    taken = np.zeros(buf.data["avail"].shape[:3], bool)
    for e in range(buf.size):
        for t in range(buf.lengths[e]):
            taken[e, t] = buf.data["avail"][e, t, np.arange(2), buf.data["actions"][e, t]].all()
    filled = buf.data["filled"][: buf.size]
    assert filled.sum() > 0 and taken[: buf.size, : filled.shape[1]][filled].all()
    state = trainer.state_dict()
    assert state["env"] is None  # third-party state cannot be exported
    again = Trainer(cfg)
    again.load_state_dict(state)
    assert again.counters == trainer.counters and again.buffer.size == trainer.buffer.size
    again.collect_step()  # the episodes in progress restarted from a fresh reset


def test_a_builtin_name_cannot_be_registered_and_unknown_envs_are_named():
    with pytest.raises(ValueError, match="built-in"):
        envs.register("macf", lambda: None)
    with pytest.raises(ConfigError, match="unknown environment 'nope'"):
        resolve({"env": "nope"})
