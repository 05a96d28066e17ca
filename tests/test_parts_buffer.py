"""The replay slot (mask/parts/buffer.py): every registered buffer builds from a config and samples whole
episodes; a new buffer is one class and one registry line, and a buffer that samples by priority gets the
learner's priority of every episode it handed out after each update."""

from __future__ import annotations

import numpy as np
import pytest

from mask import config, envs
from mask.config import ConfigError, resolve
from mask.parts import buffer
from mask.train import Trainer


@pytest.mark.parametrize("name", list(buffer.BUFFERS))
def test_every_registered_buffer_builds_and_samples_whole_episodes(name, tiny):
    cfg = resolve({"algo": "qmix", "env": "hallway", "buffer": name, **tiny})
    spec = envs.spec(cfg.env)
    buf = buffer.buffer_from_config(cfg, spec, seed=1)
    assert isinstance(buf, buffer.BUFFERS[name]) and isinstance(buf.wants_priorities, bool)
    episode = buf.new_episode_arrays(1)
    for _ in range(4):
        buf.add({k: v[0] for k, v in episode.items()}, length=3)
    batch = buf.sample(3)
    assert batch.reward.shape == (3, 3) and batch.obs.shape[:2] == (3, 4) and len(set(batch.index)) == 3


def test_config_choices_hold_the_registry_and_an_unknown_buffer_is_an_error():
    assert config.choices()["buffer"] == tuple(buffer.BUFFERS)
    with pytest.raises(ConfigError, match="config key 'buffer' must be one of"):
        resolve({"buffer": "nope"})


def test_a_new_buffer_is_one_class_and_one_registry_line_and_gets_priorities_back(monkeypatch, tiny):
    received = []

    class Prioritised(buffer.EpisodeBuffer):
        wants_priorities = True

        def update_priorities(self, index, priorities):
            received.append((np.asarray(index).copy(), np.asarray(priorities).copy()))

    monkeypatch.setitem(buffer.BUFFERS, "prioritised", Prioritised)
    tr = Trainer(resolve({"algo": "mask", "env": "hallway_group", "k": 2, "buffer": "prioritised", **tiny}))
    assert isinstance(tr.buffer, Prioritised)
    for _ in range(120):
        tr.collect_step()
        tr.maybe_update()
    assert tr.counters.updates > 0 and len(received) == tr.counters.updates
    for index, priorities in received:
        assert index.shape == priorities.shape == (tr.cfg.batch_size,)
        assert np.isfinite(priorities).all() and (priorities >= 0).all()
