"""The `mask` command as a user meets it: bad input is a clear error and a non-zero exit."""

from __future__ import annotations

import subprocess
import sys

import pytest


def mask(*args: str, env_home) -> subprocess.CompletedProcess:
    import os

    env = {**os.environ, "MASK_HOME": str(env_home)}
    env.pop("MLFLOW_TRACKING_URI", None)
    return subprocess.run(
        [sys.executable, "-m", "mask.cli", *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
        check=False,
    )


@pytest.mark.parametrize(
    "args, message",
    [
        (["train", "--k", "6"], "'k' must be in 0..N = 0..5"),
        (["train", "--algo", "nope"], "unknown algorithm 'nope'"),
        (["train", "--set", "alpha=0.5"], "unknown config key 'alpha'"),
        (["train", "--set", "risk_param=1.5"], "CVaR alpha"),
        (["train", "--env", "macf", "--k", "3"], "0..2"),
        (["train", "--set", "lr=inf"], "'lr' expects a finite number"),
        (["train", "--erasure", "nan"], "'erasure_p' expects a finite number"),
    ],
)
def test_bad_train_input_exits_2_naming_the_problem(tmp_path, args, message):
    out = mask(*args, env_home=tmp_path)
    assert out.returncode == 2, out.stderr
    assert message in out.stderr
    assert "Traceback" not in out.stderr
    assert not (tmp_path / "runs").exists()  # nothing was created


def test_help_lists_every_config_key_with_its_default(tmp_path):
    import dataclasses

    from mask.config import RunConfig, field_docs

    out = mask("train", "--help", env_home=tmp_path)
    assert out.returncode == 0
    docs = field_docs()
    lines = out.stdout.splitlines()
    for f in dataclasses.fields(RunConfig):
        assert docs[f.name], f"RunConfig.{f.name} has no help (a trailing comment on its line)"
        line = next((ln for ln in lines if ln.split()[:1] == [f.name]), None)
        assert line is not None, f"{f.name} missing from `mask train --help`"
        assert f"default {getattr(RunConfig(), f.name)!r}" in line and docs[f.name][:20] in line, line
    for flag in ("--retry-failed", "--force", "--experiment"):
        assert flag in out.stdout


def test_help_explains_every_key_flag_and_environment_parameter(tmp_path):
    """`quantile_weight` and `tau_sample` (comments on a continuation line) showed no meaning, `--seed` had no
    help, environment parameters were not listed, the description stopped at "browse runs, and", and the
    default column showed the generic default where the chosen algorithm runs at another value."""
    from mask import envs
    from mask.config import field_docs

    docs = field_docs()
    assert docs["quantile_weight"].startswith("quantile Huber weighting")
    assert docs["tau_sample"].startswith("IQN fractions drawn per replayed episode")
    out = mask("train", "--help", env_home=tmp_path)
    assert out.returncode == 0
    text = " ".join(out.stdout.split())
    assert "--seed SEED seeds the environment" in text
    for env in envs.names():
        for param in envs.spec(env).params:
            line = next((ln for ln in out.stdout.splitlines() if ln.split()[:1] == [f"env.{param}"]), None)
            assert line is not None and "default" in line, f"env.{param} of {env} missing"
    assert "corridor length of each agent" in out.stdout
    top = mask("--help", env_home=tmp_path)
    assert "export / import finished runs as small text files that travel in git" in " ".join(
        top.stdout.split()
    )
    mine = mask("train", "--algo", "mask", "--help", env_home=tmp_path)
    td = next(ln for ln in mine.stdout.splitlines() if ln.split()[:1] == ["td_lambda"])
    assert "default 0.0" in td and "mask: 0.6" in td
    lr = next(ln for ln in mine.stdout.splitlines() if ln.split()[:1] == ["gamma"])
    assert "mask:" not in lr  # only where the algorithm differs
    assert not (tmp_path / "runs").exists()


def test_version_and_retry_flags(tmp_path):
    from mask import __version__
    from mask.cli import build_parser

    out = mask("--version", env_home=tmp_path)
    assert out.returncode == 0 and __version__ in out.stdout
    p = build_parser()
    for cmd in ("train", "reproduce"):
        assert p.parse_args([cmd]).retry_failed is False
        assert p.parse_args([cmd, "--retry-failed"]).retry_failed is True
        assert p.parse_args([cmd, "--force"]).retry_failed is True
    assert p.parse_args(["reproduce", "--profile", "my_own_profile"]).profile == "my_own_profile"


def test_bogus_tracking_uri_is_one_line_and_exit_2(tmp_path, monkeypatch, capsys):
    import os

    from mask import cli

    env = {**os.environ, "MASK_HOME": str(tmp_path / "home"), "MLFLOW_TRACKING_URI": "bogus://x"}

    def one_line(code: int, stderr: str) -> None:
        assert code == 2, stderr
        err = [ln for ln in stderr.splitlines() if ln.strip()]
        assert len(err) == 1 and "Traceback" not in stderr, stderr
        assert (
            "bogus://x" in err[0] and "MLFLOW_TRACKING_URI" in err[0] and "unsupported URI scheme" in err[0]
        )

    # as a user meets it (a process of its own), then the other commands in this process (each subprocess costs
    # about 7 s of CPU in imports); cli.main is what the `mask` command runs
    out = subprocess.run(
        [sys.executable, "-m", "mask.cli", "train", "--set", "t_max=100"],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
        check=False,
    )
    one_line(out.returncode, out.stderr)
    monkeypatch.setenv("MASK_HOME", env["MASK_HOME"])
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "bogus://x")
    for args in (
        ["reproduce", "--profile", "quick", "fig2_hallway_group"],
        ["figures", "--out", str(tmp_path / "home" / "reports")],
    ):
        capsys.readouterr()
        code = cli.main(args)
        one_line(code, capsys.readouterr().err)
    assert not (tmp_path / "home").exists()  # nothing written anywhere


def _sqlite_foreign(path):
    import sqlite3

    con = sqlite3.connect(path)
    con.execute("create table notes (x text)")
    con.commit()
    con.close()


def _mlflow_truncated(path):
    import shutil

    from mask import store

    store.ensure_store(f"sqlite:///{path.parent / 'full' / 'mlflow.db'}")
    shutil.copy(path.parent / "full" / "mlflow.db", path)
    with open(path, "r+b") as fh:
        fh.truncate(8192)  # the SQLite header is intact, the rest is gone


@pytest.mark.parametrize(
    "make, problem",
    [
        (lambda p: p.write_bytes(b"\x00garbage" * 500), "is not an SQLite database"),
        (_sqlite_foreign, "not an MLflow store"),
        (_mlflow_truncated, "malformed"),
    ],
)
def test_corrupt_store_is_one_line_exit_2_and_untouched(tmp_path, monkeypatch, capsys, make, problem):
    from mask import cli

    monkeypatch.setenv("MASK_HOME", str(tmp_path))
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    db = tmp_path / "runs" / "mlflow.db"
    db.parent.mkdir()
    make(db)
    capsys.readouterr()  # (MLflow's own log lines while the truncated store was made)
    before = db.read_bytes()
    for args in (
        ["train", "--set", "t_max=100"],
        ["reproduce", "--profile", "quick", "fig2_hallway_group"],
        ["figures"],
    ):
        assert cli.main(args) == 2
        err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
        assert len(err) == 1 and str(db) in err[0] and problem in err[0], err
    assert db.read_bytes() == before  # byte-identical
    assert not (tmp_path / "runs" / "checkpoints").exists() and not (tmp_path / "reports").exists()


def test_experiment_name_outside_runs_is_refused(tmp_path):
    out = mask("train", "--set", "t_max=100", "--experiment", "../../etc", env_home=tmp_path / "home")
    assert (
        out.returncode == 2
        and "bad experiment name '../../etc'" in out.stderr
        and "Traceback" not in out.stderr
    )
    assert list(tmp_path.iterdir()) == []  # nothing written, not even MASK_HOME


@pytest.mark.parametrize("name", ["a/b", "..", ".hidden", "x" * 101, "tab\tname", "", "/abs"])
def test_bad_experiment_names(tmp_path, monkeypatch, capsys, name):
    from mask import checkpoint, cli, paths

    monkeypatch.setenv("MASK_HOME", str(tmp_path / "home"))
    assert cli.main(["train", "--set", "t_max=100", "--experiment", name]) == 2
    assert "bad experiment name" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(paths.BadNameError):
        checkpoint.checkpoint_dir(name, "0123456789abcdef")
    with pytest.raises(paths.BadNameError):
        paths.home_path("checkpoints", "..", "..", "x")


def test_a_store_damaged_past_its_header_is_refused_before_anything_writes(tmp_path, monkeypatch, capsys):
    """Random bytes over a few pages in the middle of mlflow.db: `mask train`, `eval` and `export` exited 0
    and wrote into the malformed database, `export` printed a traceback. Now every command that opens the
    store refuses it in one line naming the file, and the file stays byte for byte as it was."""
    import json
    import random
    import sqlite3

    from mlflow.entities import Metric

    from mask import cli, schema, store, tracking

    monkeypatch.setenv("MASK_HOME", str(tmp_path))
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    c = store.client()
    exp = tracking.get_or_create_experiment("fig2", c=c)
    for i in range(12):  # enough rows that the middle of the file is tables and indexes, not free pages
        rid = tracking.create_run(
            exp, f"r{i}", {schema.TAG_RUN_KEY: f"{i:016x}", schema.TAG_PROFILE: "short"}
        )
        c.log_batch(rid, metrics=[Metric(f"test/m{j % 40}", float(j), 0, j) for j in range(800)])
        tracking.set_terminated(rid, "FINISHED")
    db = tmp_path / "runs" / "mlflow.db"
    con = sqlite3.connect(db)
    con.execute("PRAGMA wal_checkpoint(TRUNCATE)")  # everything into the main file
    con.close()
    size, page = db.stat().st_size, 4096
    data = bytearray(db.read_bytes())
    first = (size // page) // 2
    data[first * page : (first + 3) * page] = random.Random(0).randbytes(3 * page)
    db.write_bytes(bytes(data))
    before = db.read_bytes()
    run_file = tmp_path / "in" / "fig2-fedcba9876543210.json"
    run_file.parent.mkdir()
    doc = {
        "format": "mask.run.v1",
        "experiment": "fig2",
        "run_key": "fedcba9876543210",
        "run_name": "x",
        "status": "FINISHED",
        "start_time": 1,
        "end_time": 2,
        "params": {},
        "metrics": {},
        "artifacts": {},
        "tags": {schema.TAG_RUN_KEY: "fedcba9876543210"},
    }
    run_file.write_text(json.dumps(doc))
    capsys.readouterr()
    for args in (
        ["train", "--set", "t_max=100"],
        ["eval", "0000000000000001"],
        ["export", "--out", str(tmp_path / "out")],
        ["import", str(run_file)],
        ["figures", "--out", str(tmp_path / "figs")],
    ):
        # a new process each time, as a user's commands are: the check runs once per process and store
        monkeypatch.setattr(store, "_ensured", set())
        monkeypatch.setattr(store, "_checked", set(), raising=False)
        monkeypatch.setattr(store, "_clients", {})
        assert cli.main(args) == 2, args
        err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
        assert len(err) == 1 and str(db) in err[0] and "corrupt" in err[0], (args, err)
    assert db.read_bytes() == before
    assert not (tmp_path / "out").exists() and not (tmp_path / "figs").exists()
    assert not (tmp_path / "runs" / "checkpoints").exists()


def test_a_damaged_page_met_by_a_query_is_one_line_not_a_traceback(tmp_path, monkeypatch, capsys):
    """Damage that quick_check cannot see (values inside sound pages) surfaced as a ~100-line traceback or an
    SQL dump when a query met it: it is one line naming the store."""
    import sqlite3

    import sqlalchemy.exc
    from mlflow.exceptions import MlflowException

    from mask import cli, store, transfer

    monkeypatch.setenv("MASK_HOME", str(tmp_path))
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    store.ensure_store()
    low = sqlite3.DatabaseError("database disk image is malformed")
    wrapped = sqlalchemy.exc.DatabaseError("SELECT metrics.key, ... FROM metrics WHERE ...", {}, low)

    def export_runs(*args, **kwargs):
        raise MlflowException(f"(sqlite3.DatabaseError) {wrapped}") from wrapped

    monkeypatch.setattr(transfer, "export_runs", export_runs)
    capsys.readouterr()
    assert cli.main(["export"]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and "mlflow.db" in err[0] and "is corrupt" in err[0] and "SELECT" not in err[0], err
    assert store.store_error(ValueError("unrelated")) is None
