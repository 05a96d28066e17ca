"""The store, runs and UI (mask.paths, mask.store, mask.tracking, mask.mlflow_ui): store resolution,
race-safe store/experiment creation, concurrent logging on SQLite, the UI's links and its shutdown."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from mask import mlflow_ui, paths, schema, store, tracking

# Processes racing on one new store: twice the cores of the 2-core machine this runs on, so that they are
# preempted in the middle of their transactions (8 cost 46 s of CPU, most of it each one's MLflow import).
N_PROCS = 4
N_STEPS = 150  # log_metrics calls per process (2 metrics each: 300 metrics per process)
N_PARAMS = 150  # > 100: exercises the log_batch chunking


@pytest.fixture()
def home(tmp_path, monkeypatch):
    monkeypatch.setenv("MASK_HOME", str(tmp_path))
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.delenv("MASK_ARTIFACT_ROOT", raising=False)
    return tmp_path


def test_resolution(home, monkeypatch):
    assert paths.project_home() == home.resolve()
    assert paths.runs_dir() == home.resolve() / "runs"
    uri = store.tracking_uri()
    assert uri == f"sqlite:///{home.resolve()}/runs/mlflow.db"
    assert store.sqlite_path(uri) == home.resolve() / "runs" / "mlflow.db"
    assert store.artifact_root(uri) == (home.resolve() / "runs" / "artifacts").as_uri()
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:5999")
    assert store.tracking_uri() == "http://127.0.0.1:5999"
    assert store.artifact_root() is None
    store.ensure_store()  # no-op for a server: nothing is contacted
    assert os.environ["MLFLOW_DISABLE_TELEMETRY"] == "true"


def test_run_lifecycle(home):
    c = store.client()
    assert not (home / "mlruns").exists()
    exp = tracking.get_or_create_experiment("life")
    assert tracking.get_or_create_experiment("life") == exp
    assert c.get_experiment(exp).artifact_location.startswith(
        (home.resolve() / "runs" / "artifacts").as_uri()
    )
    assert tracking.find_run(exp, "k1") is None
    rid = tracking.create_run(exp, "r", {schema.TAG_RUN_KEY: "k1", schema.TAG_SEED: 3})
    tracking.log_params(rid, {"long": "x" * 7000, **{f"p{i}": i for i in range(120)}})
    tracking.log_params(rid, {"p1": 1})  # re-logging the same value (a resume) is fine
    tracking.log_metrics(rid, {"a": 1.0, "b": float("nan")}, step=10)
    tracking.log_metrics(rid, {"a": 2.0}, step=20)
    assert tracking.metric_steps(rid, "a") == {10, 20}
    cfg = home / "cfg.json"
    cfg.write_text("{}")
    tracking.log_artifact(rid, cfg, "config")
    tracking.set_terminated(rid, "FAILED", "loss is NaN at t_env=20")
    run = tracking.find_run(exp, "k1")
    assert run.info.run_id == rid and run.info.status == "FAILED"
    assert run.data.tags[schema.TAG_FAILURE] == "loss is NaN at t_env=20"
    assert run.data.tags[schema.TAG_SEED] == "3"
    assert len(run.data.params["long"]) == tracking.MAX_PARAM_VAL_LENGTH
    assert [a.path for a in c.list_artifacts(rid, "config")] == ["config/cfg.json"]
    # newest of two runs with the same key
    time.sleep(0.01)
    rid2 = tracking.create_run(exp, "r", {schema.TAG_RUN_KEY: "k1"})
    assert tracking.find_run(exp, "k1").info.run_id == rid2


def test_retry_transient_only():
    import sqlalchemy.exc
    from mlflow.exceptions import MlflowException

    calls = []

    def flaky():
        calls.append(1)
        if len(calls) < 3:
            raise MlflowException(
                sqlalchemy.exc.OperationalError("INSERT", {}, Exception("database is locked")),
                error_code="TEMPORARILY_UNAVAILABLE",
            )
        return "ok"

    before = store.STATS["retries"]
    assert store.retry(flaky) == "ok" and len(calls) == 3
    assert store.STATS["retries"] - before == 2

    def bad():
        calls.append(1)
        raise MlflowException("no such run", error_code="RESOURCE_DOES_NOT_EXIST")

    calls.clear()
    with pytest.raises(MlflowException):
        store.retry(bad)
    assert len(calls) == 1  # not transient: no retry


WORKER = (
    textwrap.dedent(
        """
    import json, sys, time
    import pathlib
    go, idx = pathlib.Path(sys.argv[1]), int(sys.argv[2])
    from mask import schema, store, tracking
    import mlflow.tracking  # imported before the start line: the race below is on the store, not imports
    (go.parent / f"ready{idx}").touch()
    while not go.exists():    # everybody imported: start at the same moment
        time.sleep(0.001)
    t0 = time.time()
    exp = tracking.get_or_create_experiment("concurrent")   # creates the store too (fresh, racing)
    rid = tracking.create_run(exp, f"w{idx}", {schema.TAG_RUN_KEY: f"key{idx}"})
    tracking.log_params(rid, {f"p{i}": i for i in range(N_PARAMS)})
    for s in range(N_STEPS):
        tracking.log_metrics(rid, {"m/a": s * 1.0, "m/b": idx + s}, step=s)
    tracking.set_terminated(rid, "FINISHED")
    print(json.dumps({"run_id": rid, "exp": exp, "s": time.time() - t0, **store.STATS}))
    """
    )
    .replace("N_PARAMS", str(N_PARAMS))
    .replace("N_STEPS", str(N_STEPS))
)


def test_concurrent_logging_fresh_store(home):
    """N_PROCS processes start at the same moment on a store that does not exist yet, each creates/gets the
    experiment, creates a run and logs N_STEPS x 2 metrics: nothing fails and nothing is lost; exactly
    one process created the schema (the file lock)."""
    db = home / "runs" / "mlflow.db"
    assert not db.exists()
    env = {**os.environ, "MASK_HOME": str(home), "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    # Python + MLflow imports take a few seconds on 2 shared cores: start everybody at the same instant,
    # once all have imported.
    sync = home / "sync"
    sync.mkdir()
    go = sync / "go"
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", WORKER, str(go), str(i)],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(N_PROCS)
    ]
    deadline = time.time() + 120
    while len(list(sync.glob("ready*"))) < N_PROCS and time.time() < deadline:
        assert all(p.poll() is None for p in procs), [p.communicate() for p in procs if p.poll() is not None]
        time.sleep(0.05)
    go.touch()
    outs = []
    for p in procs:
        out, err = p.communicate(timeout=240)
        assert p.returncode == 0, err[-3000:]
        outs.append(json.loads(out.strip().splitlines()[-1]))
    assert sum(o["created_store"] for o in outs) == 1, outs
    assert len({o["exp"] for o in outs}) == 1
    print("per-process seconds:", [round(o["s"], 1) for o in outs], "retries:", [o["retries"] for o in outs])

    c = store.client()
    runs = tracking.search_runs(outs[0]["exp"])
    assert len(runs) == N_PROCS
    for o in outs:
        run = c.get_run(o["run_id"])
        assert run.info.status == "FINISHED"
        assert len(run.data.params) == N_PARAMS
        for key in ("m/a", "m/b"):
            hist = tracking.metric_history(o["run_id"], key)
            assert [m.step for m in hist] == list(range(N_STEPS)), key


def test_a_store_read_in_the_middle_of_another_process_checkpoint_is_not_called_corrupt(tmp_path):
    """`test_concurrent_logging_fresh_store` failed once: a process opening the store read it while another
    was copying its write-ahead log into the main file, over an ``immutable`` connection that ignores the WAL,
    saw half-written pages and refused the store as corrupt. The state is built here: the main file holds the
    checkpoint's first page but not the pages after it, the WAL and its index still hold the transaction. A
    reader that respects the WAL sees a sound store; the check must say so, and must not touch the file."""
    import sqlite3

    db = tmp_path / "mlflow.db"
    writer = sqlite3.connect(db)
    writer.execute("PRAGMA journal_mode=WAL")
    writer.execute("CREATE TABLE alembic_version (version_num TEXT)")
    writer.commit()
    writer.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    size_before = db.stat().st_size
    writer.execute("PRAGMA wal_autocheckpoint=0")
    writer.execute("CREATE TABLE experiments (experiment_id INTEGER PRIMARY KEY, name TEXT)")
    writer.executemany("INSERT INTO experiments (name) VALUES (?)", [("x" * 200,)] * 500)
    writer.commit()
    shm = db.with_name(db.name + "-shm")
    index_before = shm.read_bytes()  # nothing copied back yet
    writer.execute("PRAGMA wal_checkpoint(PASSIVE)")
    with open(
        db, "r+b"
    ) as fh:  # the checkpoint part way: page 1 is new, the pages it points to are not there
        fh.truncate(size_before)
    shm.write_bytes(index_before)  # and the WAL index does not yet say they were copied
    try:
        with pytest.raises(sqlite3.DatabaseError, match="malformed"):  # what the old check read
            con = sqlite3.connect(f"{db.as_uri()}?mode=ro&immutable=1", uri=True)
            try:
                con.execute("SELECT count(*) FROM experiments").fetchall()
            finally:
                con.close()
        content = db.read_bytes()
        uri = f"sqlite:///{db}"
        store._check_sqlite_file(db, uri)  # no TrackingError
        assert db.read_bytes() == content
        assert store._table_names(db) >= {"alembic_version", "experiments"}
    finally:
        writer.close()

    db.write_bytes(content[:4096] + b"\x00garbage" * 800)  # and a file damaged for good still is refused
    for side in (shm, db.with_name(db.name + "-wal")):
        side.unlink(missing_ok=True)
    store._checked.discard(db)
    with pytest.raises(store.TrackingError, match=r"cannot be read|is corrupt"):
        store._check_sqlite_file(db, uri)


def test_experiments_are_tagged_as_model_training_for_the_ui(home):
    c = store.client()
    exp_id = tracking.get_or_create_experiment("kind")
    assert c.get_experiment(exp_id).tags[tracking.EXPERIMENT_KIND_TAG] == "custom_model_development"
    old = c.create_experiment("made_before")  # an experiment of an older store, untagged
    assert tracking.get_or_create_experiment("made_before") == old
    assert c.get_experiment(old).tags[tracking.EXPERIMENT_KIND_TAG] == "custom_model_development"


def test_ui_links_open_each_experiment_on_its_runs_table(home):
    exp_id = tracking.get_or_create_experiment("linked")
    for name in ("a", "b"):
        tracking.set_terminated(tracking.create_run(exp_id, name, {}))
    lines = mlflow_ui.experiment_links("http://127.0.0.1:5000")
    assert (
        f"linked (2 runs): http://127.0.0.1:5000/#/experiments/{exp_id}/runs?workflowType=machine_learning"
        in "\n".join(lines)
    )
    assert mlflow_ui.experiment_url("http://h:1", "7", charts=True).endswith("&compareRunsMode=CHART")


def test_the_ui_server_runs_one_worker_and_no_job_runner_unless_asked():
    cmd = mlflow_ui.ui_command("127.0.0.1", 5001, "sqlite:////tmp/x/runs/mlflow.db")
    assert cmd[cmd.index("--workers") + 1] == "1" and cmd[cmd.index("--port") + 1] == "5001"
    three = mlflow_ui.ui_command(workers=3, uri="sqlite:////tmp/x.db")
    assert three[three.index("--workers") + 1] == "3"
    assert mlflow_ui.server_env({"PATH": "/bin"})["MLFLOW_SERVER_ENABLE_JOB_EXECUTION"] == "false"
    mine = {"MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "true"}  # a user who wants MLflow's jobs keeps them
    assert mlflow_ui.server_env(mine)["MLFLOW_SERVER_ENABLE_JOB_EXECUTION"] == "true"
    with pytest.raises(ValueError, match="at least 1"):
        mlflow_ui.ui(workers=0)


def _child_pid(pid: int) -> int:
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    return int(d.name)
            except (OSError, IndexError, ValueError):
                continue
    raise AssertionError(f"process {pid} has no child")


def _session_cmdlines(sid: int) -> list[str]:
    """The command lines of every process in session ``sid`` (reparented ones included)."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if os.getsid(int(d.name)) == sid:
                    out.append((d / "cmdline").read_bytes().replace(b"\0", b" ").decode())
            except OSError:
                continue
    return out


def test_ui_stops_its_server_on_sigterm(home):
    """`mask ui` under SIGTERM (not only Ctrl-C) stops the MLflow server and its workers: the port is free."""
    import signal
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "MASK_HOME": str(home)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "mask.cli", "ui", "--port", str(port)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )

    def listening() -> bool:
        with socket.socket() as s:
            return s.connect_ex(("127.0.0.1", port)) == 0

    try:
        deadline = time.time() + 240  # the MLflow server starts in 5-60 s, slower on a loaded machine
        while time.time() < deadline and not listening():
            time.sleep(0.5)
        assert listening(), "the UI server should be up"
        # the server's session (its own, start_new_session): one uvicorn process serving alone (no spawned
        # workers: mlflow_ui.DEFAULT_WORKERS is 1) and no job runner (Huey consumers)
        group = _session_cmdlines(_child_pid(proc.pid))
        assert sum("uvicorn" in c for c in group) == 1, group
        assert not any("multiprocessing" in c or "huey" in c for c in group), group
        proc.send_signal(signal.SIGTERM)
        # the server's workers shut down in seconds when idle; it took over 30 s on a loaded machine
        proc.wait(timeout=120)
    finally:  # a failed assertion above must not leave `mask ui` and its server running after the suite
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)  # `mask ui` stops its server's process group on SIGTERM
            try:
                proc.wait(timeout=120)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    deadline = time.time() + 15
    while time.time() < deadline and listening():
        time.sleep(0.5)
    assert not listening(), "the server (or one of its workers) survived SIGTERM"


def test_stores_are_named_relative_to_mask_home_in_what_is_committed(home):
    """Study reports printed the absolute storage path of the machine that made them (sqlite:////...)."""
    from pathlib import Path

    from mask import store, study

    inside = f"sqlite:///{home / 'runs' / 'optuna' / 'optuna.db'}"
    assert store.shown_uri(inside) == "sqlite:///$MASK_HOME/runs/optuna/optuna.db"
    assert study._redact(inside) == "sqlite:///$MASK_HOME/runs/optuna/optuna.db"
    assert store.shown_uri("postgresql://me:secret@db/x") == "postgresql://me:***@db/x"
    # runs/ a symlink to another checkout's (the resolved file is outside MASK_HOME): still named under it
    elsewhere = home.parent / f"{home.name}-shared-runs"
    (elsewhere / "optuna").mkdir(parents=True)
    (home / "runs").symlink_to(elsewhere, target_is_directory=True)
    assert store.shown_uri(inside) == "sqlite:///$MASK_HOME/runs/optuna/optuna.db"
    outside = f"sqlite:///{elsewhere / 'optuna' / 'optuna.db'}"
    assert store.shown_uri(outside) == outside
    reports = Path(__file__).resolve().parent.parent / "reports"
    for path in reports.rglob("*.md"):
        assert "sqlite:////" not in path.read_text(encoding="utf-8"), path
