"""Robustness experiments: trained runs x evaluation settings, resumable, reported by `make figures`."""

from __future__ import annotations

import csv
import json

import pytest

from mask import cli, experiments, robustness, schema, store, tracking, transfer
from mask.config import resolve
from mask.reports.build import build_all
from mask.tracked_run import train

# a store to log into, copied (tests/conftest.py: seeded_store); how a store is made is tested in test_tracking.py
pytestmark = pytest.mark.usefixtures("seeded_store")

TINY = (
    "t_max = 200\nbatch_size = 2\nbuffer_size = 20\ntest_interval = 10_000\ntest_episodes = 2\n"
    "log_interval = 10_000\ncheckpoint_interval = 10_000\nn_quantiles = 8\nn_target_quantiles = 8\n"
    "n_approx_quantiles = 8\n"
)

SOURCE = f"""experiment = "src_exp"
env = "hallway_group"
seeds = [1, 2]

[profiles.tiny]
{TINY}
[[series]]
label = "MASK (K=2)"
algo = "mask"
k = 2

[[series]]
label = "QMIX"
algo = "qmix"
"""

ROB = """kind = "robustness"
experiment = "rob_exp"
source = "src.toml"
from_series = ["MASK (K=2)"]
metrics = ["test/win_group_mean", "test/comm_rate"]

[axis]
erasure_p = [1.0, 0.0]

[profiles.tiny]
episodes = 3
"""


@pytest.fixture
def files(home, tmp_path):
    (tmp_path / "src.toml").write_text(SOURCE)
    (tmp_path / "rob.toml").write_text(ROB)
    return tmp_path / "src.toml", tmp_path / "rob.toml"


def _train(src, seeds):
    for spec in experiments.expand(experiments.load_experiment(src), "tiny"):
        if spec.series == "MASK (K=2)" and spec.seed in seeds:
            train(resolve(spec.overrides), experiment=spec.experiment, tags=dict(spec.tags))


def _evals():
    exp = store.client().get_experiment_by_name("rob_exp")
    return tracking.search_runs([exp.experiment_id], "") if exp else []


def test_robustness_evaluates_every_finished_run_once_and_resumes(files, tmp_path, capsys, monkeypatch):
    src, rob = files
    _train(src, seeds={1})
    first = robustness.run(rob, "tiny")
    assert (first.done, first.skipped, len(first.waiting), first.exit_code) == (
        2,
        0,
        2,
        1,
    )  # seed 2 untrained
    assert "incomplete" in capsys.readouterr().out
    _train(src, seeds={2})
    second = robustness.run(rob, "tiny")
    assert (second.done, second.skipped, len(second.waiting), second.exit_code) == (2, 2, 0, 0)
    assert cli.main(["reproduce", "--profile", "tiny", str(rob)]) == 0  # nothing left: no Ray, no new run
    runs = _evals()
    assert len(runs) == 4 and len({r.data.tags[robustness.TAG_EVAL_KEY] for r in runs}) == 4
    by = {(r.data.tags[schema.TAG_SEED], json.loads(r.data.tags[robustness.TAG_VALUE])): r for r in runs}
    assert set(by) == {("1", 1.0), ("1", 0.0), ("2", 1.0), ("2", 0.0)}
    train_exp = store.client().get_experiment_by_name("src_exp").experiment_id
    for (seed, p), r in by.items():
        tags = r.data.tags
        assert tags[schema.TAG_SERIES] == "MASK (K=2)" and tags[schema.TAG_PROFILE] == "tiny"
        assert tags[schema.TAG_ROLE] == "eval" and float(tags[schema.TAG_ERASURE]) == p
        parent = store.client().get_run(tags[schema.TAG_EVAL_OF])
        assert parent.info.experiment_id == train_exp and parent.data.tags[schema.TAG_SEED] == seed
        assert "mlflow.parentRunId" not in tags  # another experiment: linked by mask.eval_of only
        # the axis really reached the channel: nobody transmits at p = 0, K of N may at p = 1
        comm = r.data.metrics[schema.M_TEST_COMM_RATE]
        assert comm == 0.0 if p == 0.0 else 0.0 < comm <= 2 / 5 + 1e-9

    assert build_all(out_dir=tmp_path / "reports", profile="tiny", files=[rob]) == 0
    out = tmp_path / "reports" / "tiny" / "rob_exp"
    assert (out / "test_win_group_mean.png").stat().st_size > 0 and (out / "test_comm_rate.pdf").is_file()
    summary = list(csv.DictReader((out / "summary.csv").open()))
    assert len(summary) == 2 * 2  # 2 values x 2 metrics, one series
    row = next(s for s in summary if s["erasure_p"] == "1.0" and s["metric"] == schema.M_TEST_COMM_RATE)
    mean = sum(by[(s, 1.0)].data.metrics[schema.M_TEST_COMM_RATE] for s in ("1", "2")) / 2
    assert row["n_seeds"] == "2" and float(row["mean"]) == pytest.approx(mean, rel=1e-5)
    assert "MASK (K=2)" in (out / "summary.md").read_text()
    assert len(list(csv.DictReader((out / "evaluations.csv").open()))) >= 4 * 2

    # evaluations travel like training runs: exported, imported into an empty store, the same summary
    assert {r.data.tags[schema.TAG_RUN_KEY] for r in runs} == {
        r.data.tags[robustness.TAG_EVAL_KEY] for r in runs
    }
    c = store.client()
    for r in runs:
        (tmp_path / f"{r.info.run_id}.json").write_text(transfer.dumps(transfer.run_document(c, r)))
    monkeypatch.setenv("MASK_HOME", str(tmp_path / "other"))
    assert len(transfer.import_runs(sorted(tmp_path.glob("*.json"))).imported) == 4
    assert build_all(out_dir=tmp_path / "again", profile="tiny", files=[rob]) == 0
    assert (tmp_path / "again" / "tiny" / "rob_exp" / "summary.csv").read_text() == (
        out / "summary.csv"
    ).read_text()


@pytest.mark.parametrize(
    "edit,message",
    [
        (("[axis]", "bogus = 1\n[axis]"), "unknown top-level key"),
        (("erasure_p = [1.0, 0.0]", "erasure_p = [1.0, 1.5]"), "probabilities in [0, 1]"),
        (("erasure_p = [1.0, 0.0]", "erasure_p = [1.0, 1.0]"), "duplicate values"),
        (("erasure_p = [1.0, 0.0]", "erasure_p = [1.0]\nenv.lengths = [[2, 2, 2, 2, 2]]"), "exactly one key"),
        (("erasure_p = [1.0, 0.0]", "lr = [0.1]"), "erasure_p or env.<param>"),
        (('["MASK (K=2)"]', '["MASK (K=3)"]'), "does not declare"),
        (('["MASK (K=2)"]', '["QMIX"]'), "erasure_p does not apply"),
        (('"src.toml"', '"nope.toml"'), "bad 'source'"),
        (("[profiles.tiny]", "[profiles.other]"), "no counterpart in the source"),
        (("episodes = 3", "episodes = 0"), "positive integer"),
    ],
)
def test_bad_robustness_file_is_one_error_and_makes_nothing(files, edit, message, capsys):
    _, rob = files
    rob.write_text(ROB.replace(*edit))
    assert cli.main(["reproduce", "--profile", "tiny", str(rob)]) == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and message in errors[0]
    assert _evals() == []


def test_unknown_profile_and_kind(files, capsys):
    _src, rob = files
    assert cli.main(["reproduce", "--profile", "nope", str(rob)]) == 2
    assert "no profile 'nope'" in capsys.readouterr().err
    rob.write_text(ROB.replace('kind = "robustness"', 'kind = "robustnes"'))
    assert cli.main(["reproduce", "--profile", "tiny", str(rob)]) == 2
    assert "unknown experiment kind" in capsys.readouterr().err


def test_declared_robustness_file_plans_against_the_paper_source():
    rob = robustness.load("robustness_erasure.toml")
    assert rob.source.name == "fig2" and rob.axis == "erasure_p" and 0.0 in rob.values and 1.0 in rob.values
    for profile in ("quick", "short", "paper"):
        tasks = robustness.plan(rob, profile)
        keys = {s.run_key for s in experiments.expand(rob.source, profile) if s.series in rob.from_series}
        assert {t.run_key for t in tasks} == keys and len(tasks) == len(keys) * len(rob.values)


def test_exported_weights_make_an_imported_run_evaluable_and_robustness_rerunnable(
    files, tmp_path, monkeypatch
):
    """A run file travels with its policy (the controller, float32, compressed, SHA-256 in the run file): in a
    fresh store the imported run renders a GIF and its robustness evaluations run without training."""
    import lzma

    from mask import evaluate, policy

    src, rob = files
    _train(src, seeds={1})
    out = tmp_path / "export"
    result = transfer.export_runs(out, experiments=["src_exp"])
    assert len(result.files) == 1 and result.weights == 1
    doc = json.loads(result.files[0].read_text())
    weights = result.files[0].with_name(doc["weights"]["file"])
    data = weights.read_bytes()
    assert doc["weights"]["bytes"] == len(data) == result.weight_bytes and len(data) < 200_000
    assert doc["weights"]["sha256"] == policy.sha256(data)
    state = policy.read_policy(data, "x")
    assert state["config"]["algo"] == "mask" and all(
        v.dtype == torch_float32() for v in state["controller"].values() if v.is_floating_point()
    )
    assert not any(k.startswith(("mixer", "target", "repr")) for k in state["controller"])
    # a second export of the same store changes nothing
    again = transfer.export_runs(out, experiments=["src_exp"])
    assert again.written == [] and weights.read_bytes() == data

    monkeypatch.setenv("MASK_HOME", str(tmp_path / "fresh"))
    imported = transfer.import_runs([out / "tiny" / "runs"])
    assert len(imported.imported) == 1 and imported.without_weights == []
    run = tracking.search_runs(
        [store.client().get_experiment_by_name("src_exp").experiment_id], "", max_results=1
    )[0]
    res = evaluate.evaluate(run.info.run_id, render="gif", out_dir=tmp_path / "gif", episodes=2)
    assert res["artifact"].name == "episode.gif" and res["artifact"].read_bytes()[:6] in (
        b"GIF89a",
        b"GIF87a",
    )
    done = robustness.run(rob, "tiny")
    assert (done.done, len(done.errors), len(done.waiting)) == (2, 0, 2)  # seed 2 was never trained
    # re-exported from the imported store: the same policy file, byte for byte
    back = transfer.export_runs(tmp_path / "back", experiments=["src_exp"])
    assert back.files[0].with_name(doc["weights"]["file"]).read_bytes() == data

    # a damaged policy: refused on import with one line naming it, nothing imported
    monkeypatch.setenv("MASK_HOME", str(tmp_path / "third"))
    damaged = bytearray(data)
    damaged[len(damaged) // 2] ^= 0xFF
    weights.write_bytes(bytes(damaged))
    with pytest.raises(transfer.TransferError, match="checksum mismatch") as err:
        transfer.import_runs([out / "tiny" / "runs"])
    assert str(weights) in str(err.value)
    assert not (tmp_path / "third" / "runs").exists()
    # a matching checksum over bytes that are not a policy (the run file edited too): still refused
    junk = lzma.compress(b"not a policy")
    weights.write_bytes(junk)
    doc["weights"].update(bytes=len(junk), sha256=policy.sha256(junk))
    result.files[0].write_text(transfer.dumps(doc))
    with pytest.raises(transfer.TransferError, match="not a readable policy"):
        transfer.import_runs([out / "tiny" / "runs"])

    # a run file without weights (exported before they travelled): imported, and eval says so in one line
    del doc["weights"]
    result.files[0].write_text(transfer.dumps(doc))
    weights.unlink()
    imported = transfer.import_runs([out / "tiny" / "runs"])
    assert imported.without_weights == imported.imported and len(imported.imported) == 1
    with pytest.raises(evaluate.EvalError, match="has no weights") as err:
        evaluate.evaluate(doc["run_key"], log=False)
    assert "not finished" not in str(err.value) and "\n" not in str(err.value)
    lines: list[str] = []
    blocked = robustness.run(rob, "tiny", echo=lines.append)  # one line for all of them, not one error each
    assert (len(blocked.no_weights), len(blocked.errors), blocked.exit_code) == (2, 0, 1)
    assert sum("imported without them" in line for line in lines) == 1 and not any(
        "error" in x for x in lines
    )
    # the same run file again, now with its policy: the run already present gets its weights
    weights.write_bytes(data)
    doc["weights"] = {
        "file": weights.name,
        "format": policy.POLICY_FORMAT,
        "bytes": len(data),
        "sha256": policy.sha256(data),
    }
    result.files[0].write_text(transfer.dumps(doc))
    again = transfer.import_runs([out / "tiny" / "runs"])
    assert (len(again.imported), len(again.present), again.weights_added) == (0, 1, 1)
    assert robustness.run(rob, "tiny").done == 2


def torch_float32():
    import torch

    return torch.float32
