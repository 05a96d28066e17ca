"""Two sweeps started at the same moment on one store share the work: every run is trained exactly once (the
run's lease), the other sweep leaves it alone (HELD), and no curve has a duplicated point. Runs that a second
experiment declares as well are copied once."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

from test_sweep import write_experiment

from mask import schema, store, sweep, tracking

BUDGET = {
    "t_max": 2000,
    "test_interval": 500,
    "test_episodes": 2,
    "log_interval": 500,
    "checkpoint_interval": 500,
    "batch_size": 4,
    "buffer_size": 50,
}

# Each sweep is its own process with its own local Ray (2 CPUs); both start sweeping once both have Ray up.
SWEEPER = textwrap.dedent(
    """
    import io, json, pathlib, sys, time
    go, idx, files = pathlib.Path(sys.argv[1]), sys.argv[2], sys.argv[3:]
    import ray
    from mask import experiments, sweep
    sweep.connect(None, num_cpus=2)
    (go.parent / f"ready{idx}").touch()
    while not go.exists():
        time.sleep(0.01)
    out = io.StringIO()
    res = sweep.run_specs(experiments.expand_files(files, "tiny"), title=f"sweep{idx}", out=out, interval_s=60)
    sweep.print_summary(res, f"sweep{idx}", out=out)
    ray.shutdown()
    print(out.getvalue(), file=sys.stderr)
    print(json.dumps([{"exp": o.spec.experiment, "key": o.spec.run_key, "status": o.status, "run_id": o.run_id}
                      for o in res.outcomes]))
    """
)


def test_two_sweeps_at_once_train_every_run_once(home, tmp_path, capsys):
    series = [{"label": "QMIX", "algo": "qmix"}, {"label": "MASK (K=2)", "algo": "mask", "k": 2}]
    a = write_experiment(tmp_path / "a.toml", "conc_a", series, seeds=[1, 2], budget=BUDGET)
    b = write_experiment(tmp_path / "b.toml", "conc_b", series[1:], seeds=[1, 2], budget=BUDGET)
    sync = tmp_path / "sync"
    sync.mkdir()
    go = sync / "go"
    env = {**os.environ, "MASK_HOME": str(home), "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    env.pop("MLFLOW_TRACKING_URI", None)
    env.pop("RAY_ADDRESS", None)
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", SWEEPER, str(go), str(i), str(a), str(b)],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    try:
        deadline = time.time() + 180
        while len(list(sync.glob("ready*"))) < 2 and time.time() < deadline:
            assert all(p.poll() is None for p in procs), [
                p.communicate() for p in procs if p.poll() is not None
            ]
            time.sleep(0.1)
        go.touch()
        results = []
        for p in procs:
            out, err = p.communicate(timeout=600)
            print(err[-4000:])
            assert p.returncode == 0, err[-4000:]
            results.append(json.loads(out.strip().splitlines()[-1]))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()

    keys_a = {o["key"] for o in results[0] if o["exp"] == "conc_a"}
    assert len(keys_a) == 4
    trained = [(o["exp"], o["key"]) for r in results for o in r if o["status"] == "FINISHED"]
    assert sorted(trained) == sorted(("conc_a", k) for k in keys_a), results  # each run trained exactly once
    statuses = [o["status"] for r in results for o in r]
    assert set(statuses) <= {"FINISHED", "HELD", "SKIPPED", "COPIED"}, results
    assert "HELD" in statuses, results  # the two sweeps did meet on the same runs
    assert sum(s == "COPIED" for s in statuses) == 2, results  # conc_b's two runs, copied once each

    c = store.client()
    runs_a = tracking.search_runs(c.get_experiment_by_name("conc_a").experiment_id)
    runs_b = tracking.search_runs(c.get_experiment_by_name("conc_b").experiment_id)
    assert len(runs_a) == 4 and len(runs_b) == 2
    by_key = {r.data.tags[schema.TAG_RUN_KEY]: r for r in runs_a}
    assert set(by_key) == keys_a
    for r in runs_a + runs_b:
        assert r.info.status == "FINISHED"
        steps = [m.step for m in tracking.metric_history(r.info.run_id, schema.M_TEST_RETURN)]
        assert steps == [0, 500, 1000, 1500, 2000]
        for key in r.data.metrics:
            st = [m.step for m in tracking.metric_history(r.info.run_id, key)]
            assert st == sorted(set(st)), (r.info.run_id, key)  # no duplicated point
    for r in runs_b:
        assert r.data.tags[schema.TAG_COPIED_FROM] == by_key[r.data.tags[schema.TAG_RUN_KEY]].info.run_id

    # a third sweep finds everything done without starting Ray
    assert sweep.sweep([a, b], "tiny") == 0
    assert "6 runs: 6 already finished, 0 to run" in capsys.readouterr().out
