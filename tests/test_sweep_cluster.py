"""The cluster path: a sweep by address on an existing Ray cluster, logging to an MLflow server, and the
README's recipe as written: `ray start --head --ray-client-server-port ...` and
`RAY_ADDRESS=ray://<head>:<port> mask reproduce ...` (Ray Client, the `cluster` extra).

Both services are started here on 127.0.0.1 (free ports rather than the README's 10001, their own temp dirs),
once for this module, and always stopped in the fixture teardown, by their own process groups only.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import pytest
from test_sweep import TINY, write_experiment

from mask import schema, sweep

BIN = Path(sys.executable).parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stop_group(proc: subprocess.Popen, timeout: float = 20) -> None:
    if proc.poll() is not None:
        return
    for sig, wait in ((signal.SIGTERM, timeout), (signal.SIGKILL, 10)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=wait)
            return
        except subprocess.TimeoutExpired:
            continue


def wait_until(pred, timeout: float, what: str, proc: subprocess.Popen | None = None) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"{what}: process exited with {proc.returncode}")
        with contextlib.suppress(Exception):  # not up yet
            if pred():
                return
        time.sleep(0.5)
    raise TimeoutError(f"{what} did not come up within {timeout}s")


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    tmp_path = tmp_path_factory.mktemp("cluster")
    ray_port, mlflow_port, client_port = free_port(), free_port(), free_port()
    ray_tmp = tempfile.mkdtemp(prefix="rt", dir="/tmp")  # short: Ray's socket paths have a length limit
    logs = tmp_path / "logs"
    logs.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", "MLFLOW_TRACKING_URI")}
    env["RAY_GRACEFUL_SHUTDOWN_DRAIN_TIMEOUT_S"] = "0"  # stop at once on SIGTERM (no 30 s node drain)
    procs: list[subprocess.Popen] = []
    try:
        ray_head = subprocess.Popen(
            [
                str(BIN / "ray"),
                "start",
                "--head",
                f"--port={ray_port}",
                "--node-ip-address=127.0.0.1",
                "--num-cpus=2",
                "--include-dashboard=false",
                f"--temp-dir={ray_tmp}",
                "--block",
                f"--ray-client-server-port={client_port}",
                "--disable-usage-stats",
            ],
            stdout=open(logs / "ray.log", "w"),  # noqa: SIM115 - the server's log, open as long as it runs
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
        )
        procs.append(ray_head)
        server = subprocess.Popen(
            [
                str(BIN / "mlflow"),
                "server",
                "--host",
                "127.0.0.1",
                "--port",
                str(mlflow_port),
                "--backend-store-uri",
                f"sqlite:///{tmp_path}/server.db",
                "--artifacts-destination",
                str(tmp_path / "server-artifacts"),
                "--workers",
                "1",
            ],
            stdout=open(logs / "mlflow.log", "w"),  # noqa: SIM115 - the server's log, open as long as it runs
            stderr=subprocess.STDOUT,
            # without the job runner of MLflow's GenAI jobs (three Huey consumer processes, about 14 s of CPU
            # at start, see mask.mlflow_ui), which nothing here uses
            env={**env, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"},
            start_new_session=True,
            cwd=tmp_path,
        )
        procs.append(server)
        url = f"http://127.0.0.1:{mlflow_port}"
        wait_until(
            lambda: urllib.request.urlopen(url + "/health", timeout=2).status == 200,
            240,  # 5-60 s on an idle machine; several minutes beside other Ray tests on a loaded one
            "mlflow server",
            server,
        )
        wait_until(
            lambda: (
                subprocess.run(
                    [str(BIN / "ray"), "status", f"--address=127.0.0.1:{ray_port}"],
                    capture_output=True,
                    env=env,
                    timeout=30,
                    check=False,
                ).returncode
                == 0
            ),
            240,
            "ray head",
            ray_head,
        )
        yield {
            "ray": f"127.0.0.1:{ray_port}",
            "client": f"ray://127.0.0.1:{client_port}",
            "mlflow": url,
            "logs": logs,
        }
    finally:
        for p in reversed(procs):
            stop_group(p)


def test_sweep_on_cluster_logs_to_server(cluster, tmp_path, monkeypatch, capsys):
    home = tmp_path / "home"
    home.mkdir()
    monkeypatch.setenv("MASK_HOME", str(home))
    monkeypatch.setenv("MLFLOW_TRACKING_URI", cluster["mlflow"])
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    f = write_experiment(tmp_path / "clu.toml", "clu", [{"label": "QMIX", "algo": "qmix"}], seeds=[1, 2])
    code = sweep.sweep([f], "tiny", address=cluster["ray"])
    out = capsys.readouterr().out
    print(out)
    assert code == 0, out
    assert f"Connecting to the Ray cluster at {cluster['ray']}" in out

    from mlflow.tracking import MlflowClient

    c = MlflowClient(tracking_uri=cluster["mlflow"])
    exp = c.get_experiment_by_name("clu")
    runs = c.search_runs([exp.experiment_id])
    assert len(runs) == 2
    assert {r.data.tags[schema.TAG_SEED] for r in runs} == {"1", "2"}
    for r in runs:
        assert r.info.status == "FINISHED"
        assert [m.step for m in c.get_metric_history(r.info.run_id, schema.M_TEST_RETURN)] == [0, 200, 400]
    # nothing went to a local store
    assert not (home / "runs" / "mlflow.db").exists()
    # a second invocation by address runs nothing
    assert sweep.sweep([f], "tiny", address=cluster["ray"]) == 0
    assert "2 already finished, 0 to run" in capsys.readouterr().out
    assert TINY["t_max"] == 400


def test_readme_cluster_recipe_ray_client(cluster, tmp_path):
    """`RAY_ADDRESS=ray://host:port mask reproduce ...` as the README says, through the real CLI: the project is
    shipped to the cluster as the job's working_dir, the runs log to the SQLite store in the (shared) MASK_HOME."""
    pytest.importorskip(
        "grpc", reason="Ray Client needs the `cluster` extra: pip install 'mask-repro[cluster]'"
    )
    home = tmp_path / "home"
    f = write_experiment(
        tmp_path / "cli.toml", "cli_client", [{"label": "QMIX", "algo": "qmix"}], seeds=[1, 2]
    )
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}
    env.update(
        RAY_ADDRESS=cluster["client"],
        MASK_HOME=str(home),
        MASK_PROGRESS_INTERVAL="5",
        PYTHONPATH=str(Path(__file__).resolve().parents[1]),
    )
    cmd = [sys.executable, "-m", "mask.cli", "reproduce", "--profile", "tiny", str(f)]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600, check=False)
    print(out.stdout[-3000:], out.stderr[-3000:])
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert f"Connecting to the Ray cluster at {cluster['client']}" in out.stdout
    assert "summary: 2 runs" in out.stdout and "2 finished" in out.stdout

    from mask import store

    uri = f"sqlite:///{home / 'runs' / 'mlflow.db'}"
    c = store.client(uri)
    runs = c.search_runs([c.get_experiment_by_name("cli_client").experiment_id])
    assert sorted(r.data.tags[schema.TAG_SEED] for r in runs) == ["1", "2"]
    for r in runs:
        assert r.info.status == "FINISHED"
        assert [m.step for m in c.get_metric_history(r.info.run_id, schema.M_TEST_RETURN)] == [0, 200, 400]
    # the same command again: nothing to run (and Ray is not contacted)
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300, check=False)
    assert out.returncode == 0 and "2 already finished, 0 to run" in out.stdout, out.stdout + out.stderr
