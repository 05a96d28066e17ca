"""Training throughput of every algorithm on both paper environments at the paper cadence (prints a table).

For each (algorithm, environment) a fresh process builds the paper configuration (B = 1 environment, one
gradient step on 32 episodes per finished episode, the algorithm's own hyperparameters), fills the replay with
`--warmup` episodes, then measures `--episodes` episodes of collection + updates and reports:

- env steps/s and updates/s over the measured window (collection and learning together, as a run sees them);
- the share of update time spent outside the networks' forward and backward passes (replay sampling,
  tensor conversion, gradient clipping, the optimiser step);
- the part of the update spent in the GRU recurrences (``rnn ms``: sequential over time, the lever's bound);
- peak resident memory of the process, and the bytes the replay buffer needs once full (5000 episodes).

Reference (mask/reports/reference_curves/README.md): the original codes run at about 125-134 env steps/s with
training on this kind of machine (MASIA on Hallway Group, RiskQ on MACF).

    python benchmarks/bench_train.py [--episodes 60] [--algos mask,masia] [--envs hallway_group,macf]
                                     [--vs-rev REV] [--repeats 3]

``--vs-rev REV`` exports revision REV of this repository (``git archive``) to a temporary folder and measures it
with this same harness (a subprocess with PYTHONPATH pointing at the export), alternating with this checkout
(``--repeats`` times each), and prints both, the ratio of env steps/s, and how many times cheaper the update and
its parts (forward / backward / outside) are. The machine's load drifts, hence the pairing; process CPU time per
update is printed too (less sensitive to other work on the machine than wall time).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import counter, paper_trainer, recurrence_clock  # benchmarks/ is sys.path[0] as a script

ROOT = Path(__file__).resolve().parent.parent

ALGOS = ("qmix", "riskq", "masia", "mask", "random_k")
ENVS = ("hallway_group", "macf")
REFERENCE = {
    ("masia", "hallway_group"): 133.6,
    ("riskq", "macf"): 127.8,
    ("qmix", "hallway_group"): 362.7,
    ("qmix", "macf"): 566.4,
}


def measure(algo: str, env: str, episodes: int, warmup: int) -> dict:
    tr = paper_trainer(algo, env, warmup)
    learner, buffer = tr.learner, tr.buffer
    learner.timings = dict.fromkeys(learner.timings, 0.0)
    sample_s = 0.0
    original_sample = buffer.sample

    def timed_sample(n):
        nonlocal sample_s
        t0 = time.perf_counter()
        out = original_sample(n)
        sample_s += time.perf_counter() - t0
        return out

    buffer.sample = timed_sample
    t_env0, upd0, ep0 = counter(tr, "t_env"), counter(tr, "updates"), counter(tr, "episodes")
    t0, cpu0 = time.perf_counter(), time.process_time()
    update_cpu = 0.0
    original_update = learner.update

    def cpu_update(batch, **kw):
        nonlocal update_cpu
        c0 = time.process_time()
        out = original_update(batch, **kw)
        update_cpu += time.process_time() - c0
        return out

    learner.update = cpu_update
    rnn = recurrence_clock()
    with rnn if rnn is not None else contextlib.nullcontext():
        while counter(tr, "episodes") - ep0 < episodes:
            tr.collect_step()
            tr.maybe_update()
    wall = time.perf_counter() - t0
    tm = learner.timings
    update_s = tm["total"] + sample_s
    n_up = max(counter(tr, "updates") - upd0, 1)
    full_buffer = sum(a.nbytes for a in buffer.data.values())
    return {
        "algo": algo,
        "env": env,
        "env_steps_per_s": (counter(tr, "t_env") - t_env0) / wall,
        "updates_per_s": (counter(tr, "updates") - upd0) / wall,
        "update_ms": 1000 * update_s / n_up,
        "forward_ms": 1000 * tm["forward"] / n_up,
        "backward_ms": 1000 * tm["backward"] / n_up,
        "outside_ms": 1000 * (update_s - tm["forward"] - tm["backward"]) / n_up,
        "rnn_ms": 1000 * rnn.seconds / n_up if rnn is not None else None,
        "update_cpu_ms": 1000 * update_cpu / n_up,
        "env_steps_per_cpu_s": (counter(tr, "t_env") - t_env0) / (time.process_time() - cpu0),
        "outside_share": (update_s - tm["forward"] - tm["backward"]) / max(update_s, 1e-9),
        "update_share_of_wall": update_s / wall,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "full_buffer_mb": full_buffer / 2**20,
    }


def _run_one(algo: str, env: str, args, pythonpath: str) -> dict:
    """One measurement in a fresh process whose ``mask`` comes from ``pythonpath`` (this harness either way)."""
    environ = {**os.environ, "PYTHONPATH": pythonpath}
    out = subprocess.run(
        [
            sys.executable,
            __file__,
            "--one",
            algo,
            env,
            "--episodes",
            str(args.episodes),
            "--warmup",
            str(args.warmup),
        ],
        capture_output=True,
        text=True,
        env=environ,
        check=False,
    )
    if out.returncode != 0:
        raise RuntimeError(out.stderr)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _export(rev: str, into: str) -> str:
    """``git archive`` a revision of this repository into a folder; returns the folder (a PYTHONPATH root)."""
    sha = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "--short", rev], capture_output=True, text=True, check=True
    ).stdout.strip()
    archive = subprocess.run(
        ["git", "-C", str(ROOT), "archive", "--format=tar", sha], capture_output=True, check=True
    ).stdout
    subprocess.run(["tar", "-x", "-C", into], input=archive, check=True)
    return sha


def _median(xs: list[float]) -> float:
    return statistics.median(xs)


def _merge(runs: list[dict]) -> dict:
    """Median of every numeric figure over repeated measurements of one pair."""
    out = dict(runs[0])
    for k, v in runs[0].items():
        if isinstance(v, float | int) and not isinstance(v, bool):
            out[k] = _median([r[k] for r in runs])
    return out


def _print_row(label: str, r: dict, ratio: str, cpu_ratio: str) -> None:
    ref = REFERENCE.get((r["algo"], r["env"]))
    rnn = f"{r['rnn_ms']:.1f}" if r.get("rnn_ms") is not None else "-"
    vs_orig = f"{r['env_steps_per_s'] / ref:.1f}x" if ref else "-"
    print(
        f"{r['algo']:<9} {r['env']:<14} {label:<9} {r['env_steps_per_s']:>9.0f} {ratio:>7} "
        f"{r['env_steps_per_cpu_s']:>9.0f} {cpu_ratio:>7} {vs_orig:>8} "
        f"{r['update_ms']:>9.1f} {r['forward_ms']:>7.1f} {r['backward_ms']:>7.1f} {r['outside_ms']:>7.1f} "
        f"{rnn:>7} "
        f"{r['update_cpu_ms']:>9.1f} {100 * r['update_share_of_wall']:>6.0f}% {r['peak_rss_mb']:>8.0f} "
        f"{r['full_buffer_mb']:>8.0f}"
    )


def _times(rev: dict, this: dict, key: str) -> str:
    """How many times cheaper this checkout is on ``key``; '-' where a side made no update."""
    return f"{rev[key] / this[key]:.2f}x" if rev[key] > 0 and this[key] > 0 else "-"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=40, help="measured episodes per pair (default 40)")
    parser.add_argument("--warmup", type=int, default=34, help="episodes collected before measuring")
    parser.add_argument("--algos", default=",".join(ALGOS))
    parser.add_argument("--envs", default=",".join(ENVS))
    parser.add_argument(
        "--vs-rev",
        metavar="REV",
        help="also measure git revision REV of this repository "
        "(exported to a temporary folder), alternating with this checkout, and print the ratio",
    )
    parser.add_argument("--repeats", type=int, default=1, help="measurements per pair and revision (medians)")
    parser.add_argument("--one", nargs=2, metavar=("ALGO", "ENV"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(measure(*args.one, args.episodes, args.warmup)))
        return 0
    here = os.pathsep.join([str(ROOT)] + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else []))
    pairs = [(a, e) for e in args.envs.split(",") for a in args.algos.split(",")]
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-rev-") as tmp:
        sha = _export(args.vs_rev, tmp) if args.vs_rev else None
        for i, (algo, env) in enumerate(pairs, 1):
            print(f"[{i}/{len(pairs)}] {algo} on {env} ...", file=sys.stderr, flush=True)
            runs: dict[str, list[dict]] = {"this": [], "rev": []}
            ratios, cpu_ratios = [], []
            try:
                for _ in range(args.repeats):  # alternate A B A B: drift of the machine's speed hits both
                    runs["this"].append(_run_one(algo, env, args, here))
                    if sha:
                        runs["rev"].append(_run_one(algo, env, args, tmp))
                        ratios.append(
                            runs["this"][-1]["env_steps_per_s"] / runs["rev"][-1]["env_steps_per_s"]
                        )
                        cpu_ratios.append(
                            runs["this"][-1]["env_steps_per_cpu_s"] / runs["rev"][-1]["env_steps_per_cpu_s"]
                        )
            except RuntimeError as err:
                print(err, file=sys.stderr)
                return 1
            rows.append(
                (
                    _merge(runs["this"]),
                    _merge(runs["rev"]) if sha else None,
                    _median(ratios) if ratios else None,
                    _median(cpu_ratios) if cpu_ratios else None,
                )
            )
    print(
        f"this checkout vs {f'revision {sha}' if sha else '(no --vs-rev)'}; {args.episodes} measured episodes per "
        f"pair after {args.warmup} warm-up episodes, {args.repeats} alternating measurement(s) each (medians)"
    )
    head = (
        f"{'algorithm':<9} {'env':<14} {'code':<9} {'steps/s':>9} {'vs rev':>7} {'steps/cpu':>9} {'vs rev':>7} "
        f"{'vs orig':>8} {'ms/update':>9} "
        f"{'fwd ms':>7} {'bwd ms':>7} {'out ms':>7} {'rnn ms':>7} {'cpu ms/up':>9} {'upd %':>7} {'peak MB':>8} {'buf MB':>8}"
    )
    print(head)
    print("-" * len(head))
    for this, rev, ratio, cpu_ratio in rows:
        _print_row("this", this, f"{ratio:.2f}x" if ratio else "-", f"{cpu_ratio:.2f}x" if cpu_ratio else "-")
        if rev is not None:
            _print_row(sha, rev, "1.00x", "1.00x")
            print(
                f"{'':<24} {'cheaper':<9} {'':>9} {'':>7} {'':>9} {'':>7} {'':>8} "
                f"{_times(rev, this, 'update_ms'):>9} {_times(rev, this, 'forward_ms'):>7} "
                f"{_times(rev, this, 'backward_ms'):>7} {_times(rev, this, 'outside_ms'):>7} {'':>7} "
                f"{_times(rev, this, 'update_cpu_ms'):>9}"
            )
    print(
        "\nsteps/s: env steps per wall second with training; steps/cpu: per CPU second of the process (less "
        "sensitive to other load on the machine). vs rev: this checkout over the revision (median of the paired "
        "ratios). 'cheaper' row: "
        "how many times cheaper this checkout's update is (ms/update, forward, backward, outside = sampling, "
        "clipping, optimiser step; cpu = process CPU time per update). rnn ms: of the update, the GRU recurrences (online and "
        "target forward with their input projections, and the backward; sequential over time, so fusing the rest "
        "cannot touch them); '-' for a revision without mask.parts.gru. vs orig: against the original code's "
        "throughput with training on this kind of machine (mask/reports/reference_curves/README.md); '-' where no "
        "reference was measured."
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
