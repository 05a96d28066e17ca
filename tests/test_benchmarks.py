"""The benchmark scripts run (`make bench`, docs/PERFORMANCE.md): each at its smallest size, in its own process as a
user starts it, printing its table. No figure is asserted: speed belongs to the benchmarks, not to tests."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _run(script: str, *args: str) -> str:
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / script), *args],
        check=False,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


def test_bench_train_prints_its_table():
    out = _run(
        "bench_train.py", "--algos", "qmix", "--envs", "hallway_group", "--episodes", "1", "--warmup", "1"
    )
    assert "steps/s" in out and "qmix" in out.lower()


def test_bench_train_measures_the_speed_targets_baseline_revision():
    """``--vs-rev`` runs this checkout's harness on a revision's code: here ff80b6d, the baseline of the speed
    targets in docs/PERFORMANCE.md, whose config still named the profile ``budget``."""
    out = _run(
        "bench_train.py", "--vs-rev", "ff80b6d", "--algos", "qmix", "--envs", "hallway_group",
        "--episodes", "1", "--warmup", "1",
    )  # fmt: skip
    assert "ff80b6d" in out and "cheaper" in out


def test_profile_update_prints_its_split():
    out = _run("profile_update.py", "--algos", "qmix", "--updates", "1")
    assert "qmix" in out and "ms/update" in out and "GRU recurrences" in out


def test_bench_env_prints_its_rates():
    out = _run("bench_env.py", "--seconds", "0.05")
    assert "agent-steps/s" in out and "hallway_group" in out and "macf" in out
