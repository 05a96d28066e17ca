"""Training throughput of every algorithm on both paper environments at the paper cadence (prints a table).

For each (algorithm, environment) a fresh process builds the paper configuration (B = 1 environment, one
gradient step on 32 episodes per finished episode, the algorithm's own hyperparameters), fills the replay with
`--warmup` episodes, then measures `--episodes` episodes of collection + updates and reports:

- env steps/s and updates/s over the measured window (collection and learning together, as a run sees them);
- the share of update time spent outside the networks' forward and backward passes (replay sampling,
  tensor conversion, gradient clipping, the optimiser step);
- peak resident memory of the process, and the bytes the replay buffer needs once full (5000 episodes).

Reference (../shared/reference-curves/README.md): the original codes run at about 125-134 env steps/s with
training on this kind of machine (MASIA on Hallway Group, RiskQ on MACF).

    python benchmarks/bench_train.py [--episodes 60] [--algos mask,masia] [--envs hallway_group,macf]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

ALGOS = ("qmix", "riskq", "masia", "mask", "random_k")
ENVS = ("hallway_group", "macf")
REFERENCE = {("masia", "hallway_group"): 133.6, ("riskq", "macf"): 127.8, ("qmix", "hallway_group"): 362.7,
             ("qmix", "macf"): 566.4}


def measure(algo: str, env: str, episodes: int, warmup: int) -> dict:
    import torch

    from mask import config
    from mask.train import Trainer

    overrides = {"algo": algo, "env": env, "seed": 1, "budget": "paper"}
    if algo in ("mask", "random_k"):
        overrides["k"] = 4 if env == "hallway_group" else 1
    cfg = config.resolve(overrides)
    torch.set_num_threads(cfg.torch_threads)
    tr = Trainer(cfg)
    while tr.counters["episodes"] < warmup:  # fill the replay (updates start at batch_size episodes)
        tr.collect_step()
        tr.maybe_update()
    learner, buffer = tr.learner, tr.buffer
    learner.timings = {k: 0.0 for k in learner.timings}
    sample_s = 0.0
    original_sample = buffer.sample

    def timed_sample(n):
        nonlocal sample_s
        t0 = time.perf_counter()
        out = original_sample(n)
        sample_s += time.perf_counter() - t0
        return out

    buffer.sample = timed_sample
    t_env0, upd0, ep0 = tr.counters["t_env"], tr.counters["updates"], tr.counters["episodes"]
    t0 = time.perf_counter()
    while tr.counters["episodes"] - ep0 < episodes:
        tr.collect_step()
        tr.maybe_update()
    wall = time.perf_counter() - t0
    tm = learner.timings
    update_s = tm["total"] + sample_s
    full_buffer = sum(a.nbytes for a in buffer.data.values())
    return {
        "algo": algo, "env": env,
        "env_steps_per_s": (tr.counters["t_env"] - t_env0) / wall,
        "updates_per_s": (tr.counters["updates"] - upd0) / wall,
        "update_ms": 1000 * update_s / max(tr.counters["updates"] - upd0, 1),
        "outside_share": (update_s - tm["forward"] - tm["backward"]) / max(update_s, 1e-9),
        "update_share_of_wall": update_s / wall,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "full_buffer_mb": full_buffer / 2**20,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=40, help="measured episodes per pair (default 40)")
    parser.add_argument("--warmup", type=int, default=34, help="episodes collected before measuring")
    parser.add_argument("--algos", default=",".join(ALGOS))
    parser.add_argument("--envs", default=",".join(ENVS))
    parser.add_argument("--one", nargs=2, metavar=("ALGO", "ENV"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(measure(*args.one, args.episodes, args.warmup)))
        return 0
    rows = []
    pairs = [(a, e) for e in args.envs.split(",") for a in args.algos.split(",")]
    for i, (algo, env) in enumerate(pairs, 1):
        print(f"[{i}/{len(pairs)}] {algo} on {env} ...", file=sys.stderr, flush=True)
        out = subprocess.run([sys.executable, __file__, "--one", algo, env, "--episodes", str(args.episodes),
                              "--warmup", str(args.warmup)], capture_output=True, text=True)
        if out.returncode != 0:
            print(out.stderr, file=sys.stderr)
            return out.returncode
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    head = (f"{'algorithm':<9} {'env':<14} {'env steps/s':>11} {'vs original':>11} {'updates/s':>9} "
            f"{'ms/update':>9} {'outside fwd/bwd':>15} {'update share':>12} {'peak RSS MB':>11} {'full buffer MB':>14}")
    print(head)
    print("-" * len(head))
    for r in rows:
        ref = REFERENCE.get((r["algo"], r["env"]))
        ratio = f"{r['env_steps_per_s'] / ref:.1f}x" if ref else "-"
        print(f"{r['algo']:<9} {r['env']:<14} {r['env_steps_per_s']:>11.0f} {ratio:>11} {r['updates_per_s']:>9.2f} "
              f"{r['update_ms']:>9.1f} {100 * r['outside_share']:>14.1f}% {100 * r['update_share_of_wall']:>11.0f}% "
              f"{r['peak_rss_mb']:>11.0f} {r['full_buffer_mb']:>14.0f}")
    print("\nvs original: against the original code's throughput with training on this kind of machine "
          "(../shared/reference-curves/README.md); '-' where no reference was measured.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
