"""The MLflow UI over the project's store (``mask ui``): the server's command line, the links that open each
experiment on its runs table, and running the server until it is stopped."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys

from mask.store import artifact_root, client, ensure_store, is_remote, retry, tracking_uri

# One server process: the UI of one user's SQLite store serves one browser, and each of MLflow's default 4 uvicorn
# workers imports the whole server, on a 2-core machine that trains beside it.
DEFAULT_WORKERS = 1

# MLflow 3's server also starts a job runner (three Huey consumer processes) for its GenAI jobs (scorers, trace
# rollups), which this project never submits. Off unless the user sets MLFLOW_SERVER_ENABLE_JOB_EXECUTION.
# Measured here (tests/test_tracking.py's start-and-stop of `mask ui`, CPU of the whole machine): 45.7 s with
# MLflow's defaults, 32.1 s without the job runner, 23.4 s with one server process as well.
SERVER_ENV_DEFAULTS = {"MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}


def server_env(environ: dict[str, str] | None = None) -> dict[str, str]:
    """The environment of the UI server: ``environ`` (default: this process's) with ``SERVER_ENV_DEFAULTS`` for
    what it does not set."""
    env = dict(os.environ if environ is None else environ)
    for k, v in SERVER_ENV_DEFAULTS.items():
        env.setdefault(k, v)
    return env


def ui_command(
    host: str = "127.0.0.1", port: int = 5000, uri: str | None = None, workers: int = DEFAULT_WORKERS
) -> list[str]:
    uri = uri or tracking_uri()
    cmd = [
        sys.executable,
        "-m",
        "mlflow",
        "ui",
        "--backend-store-uri",
        uri,
        "--host",
        host,
        "--port",
        str(port),
        "--workers",
        str(workers),
    ]
    root = artifact_root(uri)
    if root and not is_remote(uri):
        cmd += ["--default-artifact-root", root]
    return cmd


UI_RUNS_QUERY = "workflowType=machine_learning"


def experiment_url(base: str, experiment_id: str, charts: bool = False) -> str:
    """The runs table (``charts``: the chart view) of one experiment in MLflow's UI. MLflow 3.18's UI keeps a
    global GenAI / model-training switch that defaults to GenAI: opened from its experiment list, or by the bare
    ``#/experiments/<id>`` link, an experiment lands on the GenAI overview ("send your first trace") whatever
    its ``mlflow.experimentKind`` tag says; ``workflowType=machine_learning`` opens the runs."""
    return f"{base}/#/experiments/{experiment_id}/runs?{UI_RUNS_QUERY}" + (
        "&compareRunsMode=CHART" if charts else ""
    )


def experiment_links(base: str, uri: str | None = None, limit: int = 20) -> list[str]:
    """One line per active experiment of the store: its name, run count and runs-table URL."""
    try:
        c = client(uri)
        exps = [e for e in retry(c.search_experiments) if e.name != "Default"][:limit]
        lines = []
        for e in exps:
            n = len(retry(c.search_runs, [e.experiment_id], "", max_results=1000))
            lines.append(f"  {e.name} ({n} runs): {experiment_url(base, e.experiment_id)}")
    except Exception:  # noqa: BLE001 - the links are a convenience; the server is what matters
        return []
    return (
        (["  experiments (runs tables; add &compareRunsMode=CHART for the charts):"] + lines) if lines else []
    )


def ui(host: str = "127.0.0.1", port: int = 5000, workers: int = DEFAULT_WORKERS) -> int:
    """Start ``mlflow ui`` over the project's store, bound to ``host`` (loopback by default), with ``workers``
    server processes, print the URL and wait until it is stopped (Ctrl-C). Returns its exit code."""
    if workers < 1:
        raise ValueError(f"--workers must be at least 1, got {workers}")
    uri = tracking_uri()
    if is_remote(uri):
        print(f"MLFLOW_TRACKING_URI points at a server already: open {uri}")
        return 0
    ensure_store(uri)
    cmd = ui_command(host, port, uri, workers)
    print(f"MLflow UI over {uri}\n  open http://{host}:{port}  (Ctrl-C to stop)", flush=True)
    for line in experiment_links(f"http://{host}:{port}", uri):
        print(line, flush=True)

    # its own process group: the server and its workers
    proc = subprocess.Popen(cmd, env=server_env(), start_new_session=True)

    def stop(*_):  # SIGTERM (e.g. `kill`, a supervisor) stops the server's whole group, as Ctrl-C does
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        return proc.wait()
    except KeyboardInterrupt:
        stop()
        proc.terminate()
        try:
            return proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            return proc.wait()
    finally:
        signal.signal(signal.SIGTERM, previous)
