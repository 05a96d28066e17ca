"""Where one learning step's time goes (prints figures; docs/PERFORMANCE.md): per algorithm on one environment,
at the paper cadence's batch (32 replayed episodes), one thread:

- ms per update (process CPU time, over ``--updates`` updates on replayed batches);
- GFLOP of matrix products per update (``torch.utils.flop_counter.FlopCounterMode``) and the floor they set at
  ``--gflops`` GFLOP/s;
- the part of the update spent in the GRU recurrences (online and target forward including the input
  projection, and the hand-written backward): sequential over time, so fusing the other work cannot touch it;
- with ``--measure``: the cost of measuring each loss's gradient on the shared modules (``Learner.update(measure=
  True)``, the ``train/grad_*`` metrics): ms of a measured and of a plain update, alternating on the same batches,
  and what it adds to the average update at the configured ``grad_share_interval``;
- with ``--recurrence``: one packed recurrence of the replay's typical shape, whole, its GEMMs alone and its
  elementwise ops alone (how much of it is kernel time rather than per-op overhead).

    python benchmarks/profile_update.py [--algos masia,mask,qmix] [--env hallway_group] [--recurrence] [--measure]
"""

from __future__ import annotations

import argparse
import time

import torch
from common import RecurrenceClock, paper_trainer  # benchmarks/ is sys.path[0] when run as a script
from torch.utils.flop_counter import FlopCounterMode

from mask.parts import gru


def profile_update(tr, updates: int, gflops: float) -> None:
    algo, env = tr.cfg.algo, tr.cfg.env
    learner, batch_size = tr.learner, tr.cfg.batch_size
    batches = [tr.buffer.sample(batch_size) for _ in range(updates + 5)]
    for b in batches[:5]:
        learner.update(b)
    counter = FlopCounterMode(display=False)
    with counter:
        learner.update(batches[0])
    flops = counter.get_total_flops()
    with RecurrenceClock() as clock:
        t0, c0 = time.perf_counter(), time.process_time()
        for b in batches[5:]:
            learner.update(b)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    print(
        f"{algo:<9} {env:<14} {1000 * cpu / updates:8.1f} ms/update (cpu)  {flops / 1e9:6.3f} GFLOP  "
        f"floor {flops / (gflops * 1e6):5.1f} ms at {gflops:g} GFLOP/s  "
        f"GRU recurrences {1000 * clock.seconds / updates:6.1f} ms ({100 * clock.seconds / wall:3.0f}% of the update)"
    )


def profile_measurement(tr, updates: int) -> None:
    """CPU ms of a plain and of a measured update, alternating on the same batches (the learner's state moves on
    with every update, so both see the same mix), and the share the measurement adds at its interval."""
    learner, cfg = tr.learner, tr.cfg
    if not learner.shared or learner.repr is None:
        print(f"{cfg.algo:<9} {cfg.env:<14} no encoder: nothing is measured")
        return
    batches = [tr.buffer.sample(cfg.batch_size) for _ in range(updates)]
    spent = {False: 0.0, True: 0.0}
    for i, b in enumerate(batches):
        for measure in (False, True) if i % 2 == 0 else (True, False):
            c0 = time.process_time()
            learner.update(b, measure=measure)
            spent[measure] += time.process_time() - c0
    plain, measured = (1000 * spent[m] / updates for m in (False, True))
    extra = (measured - plain) / cfg.grad_share_interval
    print(
        f"{cfg.algo:<9} {cfg.env:<14} plain {plain:7.1f} ms  measured {measured:7.1f} ms  "
        f"every {cfg.grad_share_interval} updates: +{extra:5.2f} ms per update ({100 * extra / plain:4.1f}%)"
    )


def profile_recurrence(tr) -> None:
    """The typical packed recurrence of the replay: the rows of one sampled batch, at the agent GRU's hidden
    size and (with an encoder) the encoder GRU's."""
    batch = tr.buffer.sample(tr.cfg.batch_size)
    n = tr.learner.n_agents
    lengths = sorted((batch.filled.sum(1) + 1).tolist(), reverse=True)
    rows = [sum(1 for length in lengths if length > t) * n for t in range(int(lengths[0]))]
    total = sum(rows)
    gen = torch.Generator().manual_seed(0)
    encoder = tr.learner.mac.encoder
    for hidden in (tr.cfg.hidden_dim, *((encoder.hidden_dim,) if encoder is not None else ())):
        whole, gemms, elementwise = _split_recurrence(rows, hidden, gen)
        print(
            f"recurrence H={hidden}, {total} packed rows over {len(rows)} steps: whole {whole:.2f} ms, "
            f"its GEMMs alone {gemms:.2f} ms, its elementwise ops alone {elementwise:.2f} ms"
        )


def _split_recurrence(rows: list[int], hidden: int, gen: torch.Generator) -> tuple[float, float, float]:
    """ms of ``gru._recurrence`` over packed ``rows``, of its per-step GEMMs alone, of its elementwise ops alone."""
    w = torch.randn(3 * hidden, hidden, generator=gen) * 0.1
    b = torch.randn(3 * hidden, generator=gen) * 0.1
    gi = torch.randn(sum(rows), 3 * hidden, generator=gen)
    h0 = torch.zeros(rows[0], hidden)
    w_rz, w_n, b_n = w[: 2 * hidden].t(), w[2 * hidden :].t(), b[2 * hidden :]
    hs = [torch.randn(r, hidden, generator=gen) for r in rows]
    gis = [torch.randn(r, 2 * hidden, generator=gen) for r in rows]
    outs = [(torch.empty(r, 2 * hidden), torch.empty(r, hidden), torch.empty(r, hidden)) for r in rows]

    def gemms():
        for h, g, (rz, ghn, _) in zip(hs, gis, outs, strict=True):
            torch.addmm(g, h, w_rz, out=rz)
            torch.addmm(b_n, h, w_n, out=ghn)

    def elementwise():
        for h, (rz, ghn, n) in zip(hs, outs, strict=True):
            rz.sigmoid_()
            torch.addcmul(ghn, rz[:, :hidden], ghn, out=n)
            n.tanh_()
            torch.addcmul(n, h - n, rz[:, hidden:], out=ghn)

    return _best_ms(lambda: gru._recurrence(gi, h0, w, b, rows)), _best_ms(gemms), _best_ms(elementwise)


def _best_ms(fn, n: int = 100, rounds: int = 5) -> float:
    for _ in range(10):
        fn()
    best = float("inf")
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, 1000 * (time.perf_counter() - t0) / n)
    return best


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algos", default="masia,mask,qmix")
    parser.add_argument("--env", default="hallway_group")
    parser.add_argument("--updates", type=int, default=30, help="timed updates per algorithm")
    parser.add_argument("--gflops", type=float, default=88.0, help="sustained GEMM rate of one core")
    parser.add_argument(
        "--recurrence", action="store_true", help="also split one recurrence into its kernels"
    )
    parser.add_argument(
        "--measure", action="store_true", help="also time the gradient measurement of the shared modules"
    )
    args = parser.parse_args()
    for i, algo in enumerate(args.algos.split(",")):
        tr = paper_trainer(algo, args.env, warmup=40)
        profile_update(tr, args.updates, args.gflops)
        if args.measure:
            profile_measurement(tr, args.updates)
        if args.recurrence and i == 0:
            profile_recurrence(tr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
