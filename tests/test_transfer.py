"""`mask export` / `mask import`: finished runs as text files and back, with identical reports.

The source store is the synthetic one of `test_reports.py` (real tags, metrics, trace artifacts); the
reports built from an imported copy must equal the original's byte for byte.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import mlflow
import pytest
from test_reports import Store, _populate

from mask import config, schema, transfer
from mask.reports.build import build_all


def cli(*args: str, uri: str, cwd) -> subprocess.CompletedProcess:
    env = {**os.environ, "MLFLOW_TRACKING_URI": uri, "MASK_HOME": str(cwd)}
    return subprocess.run(
        [sys.executable, "-m", "mask.cli", *args],
        capture_output=True,
        text=True,
        env=env,
        cwd=cwd,
        timeout=300,
        check=False,
    )


def _active_runs(uri: str) -> list:
    client = mlflow.MlflowClient(uri)
    exps = [e.experiment_id for e in client.search_experiments()]
    return client.search_runs(exps) if exps else []


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """Source store -> reports -> `mask export` (CLI) -> `mask import` (CLI) into an empty store -> reports."""
    root = tmp_path_factory.mktemp("transfer")
    src = f"sqlite:///{root / 'src.db'}"
    store = Store(src, mlflow.MlflowClient(src), str(root / "src-artifacts"))
    _populate(store)
    assert build_all(root / "before", profile="paper", tracking_uri=src, echo=lambda _: None) == 0
    out = cli("export", "--out", str(root / "export"), uri=src, cwd=root)
    assert out.returncode == 0, out.stderr
    dst = f"sqlite:///{root / 'dst.db'}"
    imp = cli("import", *sorted(str(p) for p in (root / "export").glob("*/runs")), uri=dst, cwd=root)
    assert imp.returncode == 0, imp.stderr
    assert build_all(root / "after", profile="paper", tracking_uri=dst, echo=lambda _: None) == 0
    return root, src, dst, out.stdout, imp.stdout


def test_export_writes_one_small_file_per_finished_run(exported):
    root, src, _, stdout, _ = exported
    finished = [r for r in _active_runs(src) if r.info.status == "FINISHED"]
    files = sorted((root / "export").glob("*/runs/*.json"))
    assert len(files) == len(finished) and f"exported {len(finished)} finished run(s)" in stdout
    assert {f.parent.parent.name for f in files} == {"paper", "quick"}  # one folder per budget tag
    doc = json.loads(files[0].read_text())
    assert doc["format"] == transfer.FORMAT and doc["status"] == "FINISHED"
    assert doc["tags"][schema.TAG_RUN_KEY] == doc["run_key"] and files[0].name == transfer.file_name(doc)
    traced = [json.loads(f.read_text()) for f in files if "traces/episode.json" in f.read_text()]
    # the schedule-raster and MACF runs carry their episode trace, and Figure 4's MASK and Random-K runs theirs
    assert len(traced) == 2 + 2 * 6 * 2  # 2 seeds x 6 K x 2 schedulers
    assert max(f.stat().st_size for f in files) < 100_000


def test_reports_from_imported_runs_are_identical(exported):
    root, _, _, _, stdout = exported
    before, after = root / "before" / "paper", root / "after" / "paper"
    assert (after / "summary.csv").read_bytes() == (before / "summary.csv").read_bytes()
    assert (after / "claims.json").read_bytes() == (before / "claims.json").read_bytes()
    assert sorted(p.name for p in after.iterdir()) == sorted(p.name for p in before.iterdir())
    pdfs = sorted(p.name for p in before.glob("*.pdf"))
    assert pdfs and all(
        (after / n).read_bytes() == (before / n).read_bytes() for n in pdfs
    )  # no dates inside
    assert "imported" in stdout and "0 already present" in stdout


def test_a_second_export_of_the_imported_store_is_byte_identical(exported, tmp_path):
    root, _, dst, _, _ = exported
    transfer.export_runs(tmp_path, uri=dst)
    original = {
        p.relative_to(root / "export"): p.read_bytes() for p in (root / "export").glob("*/runs/*.json")
    }
    again = {p.relative_to(tmp_path): p.read_bytes() for p in tmp_path.glob("*/runs/*.json")}
    assert again == original  # tags, params, steps, timestamps, values and artifacts all survived
    unchanged = transfer.export_runs(tmp_path, uri=dst)
    assert unchanged.written == [] and len(unchanged.unchanged) == len(original)


def test_importing_twice_adds_nothing(exported):
    root, _, dst, _, _ = exported
    before = len(_active_runs(dst))
    result = transfer.import_runs(sorted((root / "export").glob("*/runs")), uri=dst)
    assert result.imported == [] and len(result.present) == before and result.conflicts == []
    assert len(_active_runs(dst)) == before


def test_an_imported_run_is_skipped_by_training(tmp_path, monkeypatch):
    """`mask reproduce` / `train` skip a run whose run key is FINISHED in its experiment: true after import."""
    from mask import tracked_run

    cfg = config.resolve({"algo": "qmix", "env": "hallway_group", "seed": 3, "t_max": 400})
    key = config.run_key(cfg)
    src = f"sqlite:///{tmp_path / 'src.db'}"
    client = mlflow.MlflowClient(src)
    exp = client.create_experiment("fig2", artifact_location=str(tmp_path / "a"))
    run = client.create_run(
        exp,
        tags={schema.TAG_RUN_KEY: key, schema.TAG_EXPERIMENT: "fig2", schema.TAG_PROFILE: "paper"},
        run_name="qmix-s3",
    )
    client.log_metric(run.info.run_id, schema.M_TEST_WIN_GROUP, 1.5, step=400)
    client.set_terminated(run.info.run_id, "FINISHED")
    transfer.export_runs(tmp_path / "out", uri=src)
    dst = f"sqlite:///{tmp_path / 'dst.db'}"
    assert len(transfer.import_runs([tmp_path / "out" / "paper" / "runs"], uri=dst).imported) == 1
    monkeypatch.setenv("MLFLOW_TRACKING_URI", dst)
    monkeypatch.setenv("MASK_HOME", str(tmp_path))
    result = tracked_run.train(cfg, experiment="fig2")
    assert result.status == "SKIPPED" and result.metrics == {schema.M_TEST_WIN_GROUP: 1.5}


def _damaged_copies(exported, tmp_path):
    root = exported[0]
    files = sorted((root / "export").glob("paper/runs/*.json"))
    folder = tmp_path / "runs"
    folder.mkdir()
    for f in files:
        (folder / f.name).write_bytes(f.read_bytes())
    return folder, sorted(folder.glob("*.json"))


def test_a_truncated_file_is_refused_and_nothing_is_imported(exported, tmp_path):
    folder, files = _damaged_copies(exported, tmp_path)
    bad = files[len(files) // 2]
    bad.write_bytes(bad.read_bytes()[: bad.stat().st_size // 2])
    dst = f"sqlite:///{tmp_path / 'dst.db'}"
    out = cli("import", str(folder), uri=dst, cwd=tmp_path)
    assert out.returncode == 2
    assert out.stderr.count("\n") == 1 and bad.name in out.stderr and "Traceback" not in out.stderr
    assert "nothing imported" in out.stderr and "truncated" in out.stderr
    assert _active_runs(dst) == []


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda d: d["metrics"][next(iter(d["metrics"]))]["value"].pop(), "differ in length"),
        (lambda d: d.update(status="RUNNING"), "only FINISHED runs"),
        (lambda d: d.update(format="mask.run.v0"), "not a mask.run.v1 run file"),
        (lambda d: d["tags"].update({schema.TAG_RUN_KEY: "other"}), "differs from run_key"),
        (lambda d: d.pop("params"), "missing key(s) ['params']"),
        (lambda d: d["params"].update(lr=0.1), "must be a string"),
    ],
)
def test_a_malformed_file_is_refused_naming_it(exported, tmp_path, damage, message):
    folder, files = _damaged_copies(exported, tmp_path)
    bad = files[-1]
    doc = json.loads(bad.read_text())
    damage(doc)
    bad.write_text(json.dumps(doc))
    dst = f"sqlite:///{tmp_path / 'dst.db'}"
    with pytest.raises(transfer.TransferError) as err:
        transfer.import_runs([folder], uri=dst)
    assert str(err.value).startswith("nothing imported: ") and bad.name in str(err.value)
    assert message in str(err.value)
    assert not (tmp_path / "dst.db").exists()  # validated before the store was even opened


def test_a_missing_path_is_a_clear_error(tmp_path):
    out = cli("import", str(tmp_path / "nope"), uri=f"sqlite:///{tmp_path / 'x.db'}", cwd=tmp_path)
    assert (
        out.returncode == 2 and "nope: no such file or folder" in out.stderr and "Traceback" not in out.stderr
    )


def test_a_real_trained_run_round_trips_exactly(home, tiny, tmp_path):
    """A run as the trainer logs it (params, ~30 metrics, config.json and the episode trace) survives
    export -> import -> export byte for byte, and stays compact."""
    from mask import store, tracked_run

    cfg = config.resolve(
        {"algo": "mask", "env": "hallway_group", "k": 4, "seed": 1, "profile": "quick", **tiny}
    )
    assert tracked_run.train(cfg, experiment="fig2").status == "FINISHED"
    first = transfer.export_runs(tmp_path / "a", uri=store.tracking_uri())
    assert len(first.files) == 1 and first.files[0].parent == tmp_path / "a" / "quick" / "runs"
    doc = json.loads(first.files[0].read_text())
    assert set(doc["artifacts"]) == {"config.json", "traces/episode.json"} and len(doc["metrics"]) > 20
    assert doc["run_key"] == config.run_key(cfg) and doc["params"]
    dst = f"sqlite:///{tmp_path / 'dst.db'}"
    assert len(transfer.import_runs(first.files, uri=dst).imported) == 1
    second = transfer.export_runs(tmp_path / "b", uri=dst)
    assert second.files[0].read_bytes() == first.files[0].read_bytes()


# ---- names that become paths ---------------------------------------------------------------------------

KEY = "0123456789abcdef"


def _doc(**changes) -> dict:
    """A minimal valid run file: the fields that later name folders and files are the ones varied."""
    doc = {
        "format": transfer.FORMAT,
        "experiment": "fig2",
        "run_key": KEY,
        "run_name": "r",
        "status": "FINISHED",
        "start_time": 1,
        "end_time": 2,
        "tags": {schema.TAG_RUN_KEY: KEY, schema.TAG_PROFILE: "short"},
        "params": {},
        "metrics": {},
        "artifacts": {},
    }
    for key, value in changes.items():
        if key == "budget":
            doc["tags"][schema.TAG_PROFILE] = value
        elif key == "run_key":
            doc["run_key"] = doc["tags"][schema.TAG_RUN_KEY] = value
        else:
            doc[key] = value
    return doc


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"budget": "../evil"}, "bad tag mask.budget '../evil'"),
        ({"budget": "/tmp/evil"}, "bad tag mask.budget '/tmp/evil'"),
        ({"budget": ".."}, "bad tag mask.budget"),
        ({"run_key": "../../x"}, "bad run_key '../../x'"),
        ({"run_key": "a/b"}, "bad run_key 'a/b'"),
        ({"experiment": "../fig2"}, "bad experiment '../fig2'"),
        ({"experiment": "/abs"}, "bad experiment '/abs'"),
    ],
)
def test_import_refuses_names_that_would_become_paths(home, tmp_path, capsys, changes, message):
    """An imported budget tag became reports/<budget>/runs/ of a later export, anywhere on disk; a run key or
    experiment with '../' reached the checkpoint and lease folders."""
    from mask import cli as mask_cli

    good, bad = tmp_path / "in" / "good.json", tmp_path / "in" / "bad.json"
    good.parent.mkdir()
    good.write_text(transfer.dumps(_doc(run_key="fedcba9876543210")))
    bad.write_text(json.dumps(_doc(**changes)))
    with pytest.raises(transfer.TransferError, match="nothing imported") as err:
        transfer.import_runs([good.parent])
    assert message in str(err.value) and str(bad) in str(err.value)
    assert mask_cli.main(["import", str(good.parent)]) == 2
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(lines) == 1 and message in lines[0]
    assert not (home / "runs").exists()  # not even the store was created


def test_export_refuses_a_path_outside_its_folder(home, tmp_path, capsys):
    """A store that already holds a run with a bad budget tag (written by other tools): export writes nothing."""
    from mask import cli as mask_cli
    from mask import store, tracking

    c = store.client()
    exp = tracking.get_or_create_experiment("fig2", c=c)
    ok = tracking.create_run(exp, "ok", {schema.TAG_RUN_KEY: "fedcba9876543210", schema.TAG_PROFILE: "short"})
    tracking.set_terminated(ok, "FINISHED")
    evil = tracking.create_run(exp, "evil", {schema.TAG_RUN_KEY: KEY, schema.TAG_PROFILE: "../../evil"})
    tracking.set_terminated(evil, "FINISHED")
    capsys.readouterr()  # (MLflow's own lines while the store was made)
    out = tmp_path / "deep" / "out"
    with pytest.raises(transfer.TransferError, match=r"nothing exported: bad tag mask\.budget"):
        transfer.export_runs(out)
    assert mask_cli.main(["export", "--out", str(out)]) == 2
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "'../../evil'" in lines[0] and evil in lines[0]
    assert not (tmp_path / "deep").exists() and not (tmp_path / "evil").exists()
    assert mask_cli.main(["export", "--out", str(out), "--profile", "../x"]) == 2


def test_export_goes_under_mask_home_and_includes_adhoc_runs(home, tmp_path, monkeypatch, capsys):
    """`mask export` wrote to ./reports of the working folder and never exported `mask train` runs."""
    from mask import cli as mask_cli
    from mask import tracking

    exp = tracking.get_or_create_experiment(schema.DEFAULT_EXPERIMENT)
    rid = tracking.create_run(exp, "r", {schema.TAG_RUN_KEY: KEY, schema.TAG_PROFILE: "custom"})
    tracking.set_terminated(rid, "FINISHED")
    elsewhere = tmp_path / "cwd"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    assert mask_cli.main(["export"]) == 0
    assert (home / "reports" / "custom" / "runs" / f"adhoc-{KEY}.json").is_file()
    assert list(elsewhere.iterdir()) == []


def test_policy_files_round_trip_and_compare_by_content():
    """A policy file is compared by its weights, not its bytes: another torch or liblzma may write the same
    weights differently, and a re-export must not rewrite every committed policy for that."""
    import io
    import lzma

    import torch

    from mask import policy

    state = {"agent.w": torch.arange(6, dtype=torch.float64).reshape(2, 3), "agent.n": torch.tensor([3])}
    a = policy.policy_bytes(
        {"algo": "mask"}, policy.controller_state({f"mac.{k}": v for k, v in state.items()})
    )
    back = policy.read_policy(a, "a")
    assert (
        back["controller"]["agent.w"].dtype == torch.float32
        and back["controller"]["agent.n"].dtype == torch.int64
    )
    raw = lzma.decompress(a)
    b = lzma.compress(raw, preset=1)
    assert a != b and policy.same_policy(a, b)
    changed = dict(back["controller"], **{"agent.w": back["controller"]["agent.w"] + 1})
    assert not policy.same_policy(a, policy.policy_bytes({"algo": "mask"}, changed))
    buf = io.BytesIO()
    torch.save({"format": "other"}, buf)
    with pytest.raises(policy.PolicyError, match=r"not a mask\.policy\.v1"):
        policy.read_policy(lzma.compress(buf.getvalue()), "x")
    with pytest.raises(policy.PolicyError, match="not a readable policy"):
        policy.read_policy(b"garbage", "x")
