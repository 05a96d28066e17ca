"""Environment throughput: the batched core at B = 1, 64, 1024 against the PettingZoo face stepped in a
Python loop, in agent-steps per second (random actions, drawn up front for both), plus the per-call cost
of the core's B = 1 step (the trainer's cadence in the paper). Not a test; prints a table.

    .venv/bin/python benchmarks/bench_env.py [--seconds 1.0] [--profile]
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import time

import numpy as np

import mask.envs as E

ENVS = ("hallway_group", "macf")
BATCHES = (1, 64, 1024)


def _timed(step, budget: float, chunk: int, repeats: int = 3) -> tuple[int, float]:
    """Call ``step(i)`` in chunks until ``budget / repeats`` seconds have passed, ``repeats`` times; returns
    the (calls, seconds) of the fastest repeat (the machine may be shared: the best repeat is least noisy)."""
    best = (0, float("inf"))
    for _ in range(repeats):
        calls, start = 0, time.perf_counter()
        while True:
            for _ in range(chunk):
                step(calls)
                calls += 1
            elapsed = time.perf_counter() - start
            if elapsed >= budget / repeats:
                break
        if elapsed / calls < best[1] / max(best[0], 1):
            best = (calls, elapsed)
    return best


def bench_face(name: str, budget: float) -> float:
    env = E.make(name)
    env.reset(seed=0)
    sp = E.spec(name)
    actions = np.random.default_rng(0).integers(0, sp.n_actions, (4096, sp.n_agents))
    agents = env.possible_agents

    def step(i):
        if not env.agents:
            env.reset()
        a = actions[i % 4096]
        env.step({ag: a[j] for j, ag in enumerate(agents)})

    calls, secs = _timed(step, budget, 200)
    return calls * sp.n_agents / secs


def make_core(name: str, num_envs: int):
    core = E.make_batched(name, num_envs)
    core.reset(seed=0)
    actions = np.random.default_rng(0).integers(0, core.n_actions, (64, num_envs, core.n_agents))
    return core, actions


def bench_core(name: str, num_envs: int, budget: float) -> tuple[float, float]:
    """(agent-steps per second, microseconds per step call)."""
    core, actions = make_core(name, num_envs)
    calls, secs = _timed(lambda i: core.step(actions[i % 64]), budget, 50 if num_envs > 64 else 500)
    return calls * num_envs * core.n_agents / secs, secs / calls * 1e6


def profile_b1(name: str, steps: int = 20_000) -> None:
    core, actions = make_core(name, 1)
    prof = cProfile.Profile()
    prof.enable()
    for i in range(steps):
        core.step(actions[i % 64])
    prof.disable()
    print(f"\n--- cProfile of {steps} B=1 steps of {name} (tottime; profiler overhead inflates totals) ---")
    pstats.Stats(prof).sort_stats("tottime").print_stats(8)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=1.0, help="time budget per measurement")
    parser.add_argument("--profile", action="store_true", help="also print a cProfile of the B=1 core step")
    args = parser.parse_args()
    header = f"{'env':<14} {'runner':<22} {'agent-steps/s':>14} {'x face loop':>12} {'us/call':>9}"
    print(header)
    print("-" * len(header))
    for name in ENVS:
        face = bench_face(name, args.seconds)
        n = E.spec(name).n_agents
        print(f"{name:<14} {'PettingZoo face loop':<22} {face:>14,.0f} {1.0:>12.1f} {n / face * 1e6:>9.1f}")
        for B in BATCHES:
            rate, us = bench_core(name, B, args.seconds)
            print(f"{name:<14} {f'batched core B={B}':<22} {rate:>14,.0f} {rate / face:>12.1f} {us:>9.1f}")
    if args.profile:
        for name in ENVS:
            profile_b1(name)


if __name__ == "__main__":
    main()
