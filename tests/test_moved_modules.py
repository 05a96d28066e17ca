"""The modules beside mask/train.py: checkpoint files, provenance, the MLflow run lifecycle, the trainer's
counters, and the environment's own trace fields."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from mask import checkpoint, envs, provenance, schema, tracked_run, train
from mask.config import resolve


def test_checkpoint_files_round_trip_arrays_and_refuse_garbage(tmp_path):
    arrays = {
        "u64": np.array([2**64 - 1, 3], np.uint64),
        "f": np.arange(6.0).reshape(2, 3),
        "b": np.array([True]),
    }
    for a in arrays.values():
        back = checkpoint.from_tensor(checkpoint.to_tensor(a))
        assert back.dtype == a.dtype and np.array_equal(back, a)
    path = tmp_path / "deep" / checkpoint.CHECKPOINT_NAME
    checkpoint.atomic_save({"version": checkpoint.CHECKPOINT_VERSION, "x": torch.ones(2)}, path)
    assert torch.equal(checkpoint.load_checkpoint(path)["x"], torch.ones(2))
    assert [p.name for p in path.parent.iterdir()] == [checkpoint.CHECKPOINT_NAME]  # no temporary left
    path.write_bytes(b"garbage")
    with pytest.raises(checkpoint.CheckpointError, match="corrupt or unreadable"):
        checkpoint.load_checkpoint(path)
    checkpoint.atomic_save({"version": 99}, path)
    with pytest.raises(checkpoint.CheckpointError, match="unknown format"):
        checkpoint.load_checkpoint(path)


def test_checkpoint_dir_stays_under_runs(home):
    assert checkpoint.checkpoint_dir("fig2", "0123456789abcdef").is_relative_to(home)


def test_provenance():
    versions = provenance.package_versions()
    assert set(versions) == {"python", *provenance.PACKAGES} and versions["torch"] == torch.__version__
    commit = provenance.git_commit()
    assert commit == "unknown" or len(commit.removesuffix("-dirty")) == 40


def test_run_record_names_and_tags():
    cfg = resolve({"algo": "mask", "env": "hallway_group", "k": 4, "seed": 2, "erasure_p": 0.7})
    assert tracked_run.run_name(cfg) == "mask-k4-p0.7-hallway_group-s2"
    tags = tracked_run.run_tags(cfg, "abc")
    assert (
        tags[schema.TAG_K] == "4" and tags[schema.TAG_RUN_KEY] == "abc" and tags[schema.TAG_ERASURE] == "0.7"
    )
    assert tags[schema.TAG_VERSIONS_PREFIX + "torch"] == torch.__version__
    assert tracked_run.flat_params(cfg)["env.lengths"] == "[3, 5, 4, 6, 10]"
    assert tracked_run.run_name(resolve({"algo": "qmix", "env": "macf"})) == "qmix-macf-s1"


def test_counters_are_a_dataclass_checkpointed_as_a_dict(tiny):
    tr = train.Trainer(resolve({"algo": "qmix", "env": "hallway", **tiny}))
    for _ in range(40):
        tr.collect_step()
        tr.maybe_update()
    state = tr.state_dict()
    assert state["counters"] == dataclasses.asdict(tr.counters) and state["counters"]["t_env"] == 40
    again = train.Trainer(tr.cfg)
    again.load_state_dict(state)
    assert again.counters == tr.counters and isinstance(again.counters, train.Counters)
    metrics = tr.train_metrics()
    assert metrics[schema.M_EPISODES] == tr.counters.episodes
    assert {schema.M_COLLECT_S, schema.M_UPDATE_S} <= set(metrics)
    assert all(k.startswith(schema.TRAIN_PREFIX) for k in metrics if "loss" in k)


@pytest.mark.parametrize("name", envs.ENV_NAMES)
def test_each_environment_supplies_its_own_trace_fields(name):
    env = envs.make_batched(name, 1)
    states = np.random.default_rng(0).normal(size=(7, env.state_dim))
    fields = env.trace_fields(states)
    if name == "macf":
        from mask.envs import macf

        assert np.array_equal(fields["positions"], states[:, [0, 2]])
        assert np.array_equal(fields["velocities"], states[:, [1, 3]])
        assert fields["dt"] == macf.DT and fields["env_params"] == {"goal": 2.5, "speed_limit": 1.0}
    else:
        assert fields == {}


def test_episode_trace_is_the_traces_format(tiny):
    from mask.traces import TRACE_FORMAT

    tr = train.Trainer(resolve({"algo": "mask", "env": "macf", "k": 1, **tiny}))
    steps = tr.evaluate(index=0, trace=True)["trace_steps"]
    trace = tracked_run.episode_trace(tr, steps)
    assert trace["format"] == TRACE_FORMAT and trace["dt"] == 0.1 and trace["k"] == 1
    assert len(trace["positions"]) == trace["n_steps"] == len(steps)
