"""The learning update with this checkout's GRU recurrence against another revision's, in one process (prints
figures; docs/PERFORMANCE.md): per algorithm on Hallway Group at the paper cadence's batch, one thread, the
recurrence and its backward of ``mask/parts/gru.py`` at ``--rev`` and of this checkout swapped in update by
update (A B B A ...) on the same replayed batches, process CPU time. Finer than ``bench_train.py --vs-rev`` for a
change inside the recurrence: both sides share one process, one replay and the machine's load of the moment.

    python benchmarks/ab_gru.py --rev 8e06afe [--algos qmix,mask] [--updates 60]
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import tempfile
import time
from pathlib import Path

from bench_train import ROOT, paper_trainer  # benchmarks/ is sys.path[0] when run as a script

from mask.parts import gru


def _module_at(rev: str, folder: str):
    """``mask/parts/gru.py`` of revision ``rev``, imported as a module of its own."""
    path = Path(folder) / "gru_at_rev.py"
    text = subprocess.run(
        ["git", "-C", str(ROOT), "show", f"{rev}:mask/parts/gru.py"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    path.write_text(text)
    spec = importlib.util.spec_from_file_location("gru_at_rev", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def compare(algo: str, updates: int, other) -> tuple[float, float]:
    """CPU ms per update with this checkout's recurrence and with ``other``'s, alternating on the same batches."""
    tr = paper_trainer(algo, "hallway_group", 34)
    batches = [tr.buffer.sample(tr.cfg.batch_size) for _ in range(updates)]
    sides = {
        "this": (gru._recurrence, gru._GRUFunction.backward),
        "rev": (other._recurrence, other._GRUFunction.backward),
    }
    spent = dict.fromkeys(sides, 0.0)
    for i, batch in enumerate(batches):
        for side in ("this", "rev") if i % 2 == 0 else ("rev", "this"):
            gru._recurrence, backward = sides[side]
            gru._GRUFunction.backward = staticmethod(backward)
            c0 = time.process_time()
            tr.learner.update(batch)
            spent[side] += time.process_time() - c0
    gru._recurrence, backward = sides["this"]
    gru._GRUFunction.backward = staticmethod(backward)
    return 1000 * spent["this"] / updates, 1000 * spent["rev"] / updates


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rev", required=True, help="the revision whose mask/parts/gru.py is compared")
    parser.add_argument("--algos", default="qmix,mask")
    parser.add_argument("--updates", type=int, default=60, help="updates per side")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        other = _module_at(args.rev, tmp)
        for algo in args.algos.split(","):
            this, rev = compare(algo, args.updates, other)
            print(
                f"{algo:<9} hallway_group  this {this:6.1f} ms/update (cpu)  {args.rev} {rev:6.1f}  "
                f"cheaper {rev / this:5.3f}x"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
