"""`mask eval`: every algorithm on both paper environments, every way of naming a run, renders, bad input."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from mask import cli, registry, schema, store, tracking
from mask.checkpoint import CHECKPOINT_NAME, checkpoint_dir
from mask.config import resolve
from mask.tracked_run import train

# a store to log into, copied (tests/conftest.py: seeded_store); how a store is made is tested in test_tracking.py
pytestmark = pytest.mark.usefixtures("seeded_store")

TINY = {
    "batch_size": 2,
    "buffer_size": 20,
    "test_interval": 10_000,
    "test_episodes": 2,
    "log_interval": 10_000,
    "checkpoint_interval": 10_000,
    "n_quantiles": 8,
    "n_target_quantiles": 8,
    "n_approx_quantiles": 8,
}


def _train(algo: str, env: str):
    k = {"hallway_group": 4, "macf": 1}[env]
    cfg = resolve(
        {"algo": algo, "env": env, "k": k, "seed": 2, "t_max": 200 if env == "hallway_group" else 400, **TINY}
    )
    return cfg, train(cfg, experiment="evaltest")


@pytest.mark.parametrize("env", ["hallway_group", "macf"])
@pytest.mark.parametrize("algo", registry.names())
def test_eval_every_algorithm_by_run_id(home, algo, env, capsys):
    _, res = _train(algo, env)
    assert cli.main(["eval", res.run_id, "--episodes", "3", "--seed", "5"]) == 0
    out = capsys.readouterr().out
    assert "3 greedy episodes" in out and "test/return_mean" in out and "logged as evaluation run" in out
    ev = tracking.search_runs(
        store.client().get_experiment_by_name("evaltest").experiment_id,
        f"tags.`{schema.TAG_ROLE}` = 'eval'",
    )
    assert len(ev) == 1 and ev[0].data.tags[schema.TAG_EVAL_OF] == res.run_id
    assert ev[0].data.tags["mlflow.parentRunId"] == res.run_id and ev[0].info.status == "FINISHED"
    assert schema.M_TEST_RETURN in ev[0].data.metrics


def test_eval_by_key_model_and_checkpoint_under_new_conditions(home, tmp_path, capsys):
    from mask.evaluate import evaluate

    _, res = _train("mask", "hallway_group")
    by_id = evaluate(res.run_id, episodes=4, seed=1, log=False)
    by_key = evaluate(res.run_key, episodes=4, seed=1, log=False)
    ckpt = checkpoint_dir("evaltest", res.run_key) / CHECKPOINT_NAME
    by_ckpt = evaluate(str(ckpt), episodes=4, seed=1, log=False)
    assert by_id["metrics"] == by_key["metrics"] == by_ckpt["metrics"]  # same weights, same seeds
    again = evaluate(res.run_id, episodes=4, seed=1, log=False)
    assert again["metrics"] == by_id["metrics"]  # deterministic
    # under erasure the communication rate falls: the channel, not the weights, changed
    erased = evaluate(res.run_id, episodes=4, seed=1, erasure=0.3, log=False)
    assert erased["config"].erasure_p == 0.3
    assert erased["metrics"][schema.M_TEST_COMM_RATE] < by_id["metrics"][schema.M_TEST_COMM_RATE]
    # another corridor length (same number of agents and observation size) is allowed
    longer = evaluate(res.run_id, episodes=2, env_overrides={"env.lengths": [5, 5, 5, 5, 5]}, log=False)
    assert longer["config"].env_params["lengths"] == [5, 5, 5, 5, 5]


@pytest.mark.parametrize("render,suffix", [("gif", ".gif"), ("ansi", ".txt")])
def test_eval_renders_an_episode(home, tmp_path, render, suffix, capsys):
    _, res = _train("mask", "hallway_group")
    assert cli.main(["eval", res.run_id, "--episodes", "2", "--render", render, "--out", str(tmp_path)]) == 0
    out = tmp_path / f"episode{suffix}"
    assert out.stat().st_size > 200
    if render == "gif":
        assert out.read_bytes()[:6] in (b"GIF87a", b"GIF89a")
    else:
        text = out.read_text()
        assert "t=  0" in text and "[T]" in text  # K = 4 of 5 agents transmit
    ev = tracking.search_runs(
        store.client().get_experiment_by_name("evaltest").experiment_id,
        f"tags.`{schema.TAG_ROLE}` = 'eval'",
    )
    assert [f.path for f in store.client().list_artifacts(ev[0].info.run_id, "render")] == [
        f"render/{out.name}"
    ]


def test_eval_without_out_leaves_no_temporary_folder(home, tmp_path, monkeypatch, capsys):
    """Without --out the rendered episode went to a temporary folder that stayed; now it is kept as the
    evaluation run's artifact only (and, with --no-log, under MASK_HOME)."""
    import tempfile

    _, res = _train("mask", "hallway_group")
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    capsys.readouterr()
    assert cli.main(["eval", res.run_id, "--episodes", "2", "--render", "ansi"]) == 0
    shown = capsys.readouterr().out.split("rendered episode: ", 1)[1].split()[0]
    assert list(scratch.iterdir()) == []  # nothing left behind
    assert Path(shown).is_file() and Path(shown).is_relative_to(home / "runs")  # the artifact itself
    assert cli.main(["eval", res.run_id, "--episodes", "2", "--render", "ansi", "--no-log"]) == 0
    assert (home / "renders" / "episode.txt").is_file() and list(scratch.iterdir()) == []


def test_eval_bad_input_is_one_line_and_exit_2(home, tmp_path, capsys):
    cfg, res = _train("qmix", "hallway_group")
    cases = {
        "0123456789abcdef0123456789abcdef": "unknown run",
        str(tmp_path / "nope.pt"): "no such model",
    }
    # a run without a model: one that never finished training
    exp = tracking.get_or_create_experiment("evaltest")
    bare = tracking.create_run(exp, "bare", {schema.TAG_RUN_KEY: "00000000deadbeef"})
    cases[bare] = "has no model.pt"
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a torch file")
    cases[str(garbage)] = "not a readable model"
    # a model that does not match its config: weights of a 64-unit GRU declared as 32 units
    model = tmp_path / "model.pt"
    state = train.__globals__["Trainer"](cfg).learner.state_dict()
    torch.save({"version": 1, "config": {**cfg.to_dict(), "hidden_dim": 32}, "learner": state}, model)
    cases[str(model)] = "does not match its config"
    for ref, needle in cases.items():
        assert cli.main(["eval", ref]) == 2, ref
        err = [line for line in capsys.readouterr().err.splitlines() if "mlflow.store.db" not in line]
        assert len(err) == 1 and err[0].startswith("error: ") and needle in err[0], err
    # an environment override that changes the observation or agent count
    assert (
        cli.main(["eval", res.run_id, "--set", "env.lengths=[3,4,5]", "--set", "env.group_ids=[0,0,1]"]) == 2
    )
    err = capsys.readouterr().err
    assert "changes n_agents (5 -> 3)" in err
