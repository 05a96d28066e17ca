"""Progress of many runs: workers report to a small Ray actor, the driver prints one line every few seconds.

Workers (Ray tasks, on any node of a cluster) call ``Reporter(board, run_key, ...)`` from the trainer's
``progress`` callback; it forwards ``t_env``, ``t_max``, ``steps_per_s`` plus the worker's pid and node to
the ``ProgressBoard`` actor (fire-and-forget, at most once a second). The driver polls ``snapshot()`` and
formats a status line with runs done / running / left, the slowest run and an ETA. No shared file system is
needed, so the same code works on a laptop and on a cluster.
"""

from __future__ import annotations

import contextlib
import math
import os
import socket
import sys
import time
from dataclasses import dataclass
from typing import Any


class ProgressBoard:
    """Plain class; wrapped with ``ray.remote(num_cpus=0)`` by ``make_board``."""

    def __init__(self) -> None:
        self._runs: dict[str, dict[str, Any]] = {}

    def report(self, key: str, info: dict[str, Any]) -> None:
        entry = self._runs.setdefault(key, {})
        entry.update(info)
        entry["updated"] = time.time()

    def report_evaluation(self, key: str, t_env: int, metrics: dict[str, float]) -> None:
        """A greedy evaluation as it arrives: kept per run as ``evals`` {t_env: metrics} in the snapshot."""
        entry = self._runs.setdefault(key, {})
        entry.setdefault("evals", {})[int(t_env)] = dict(metrics)
        entry["updated"] = time.time()

    def snapshot(self) -> dict[str, dict[str, Any]]:
        return {k: {**v, "evals": dict(v.get("evals", {}))} for k, v in self._runs.items()}


def make_board():
    import ray

    return ray.remote(num_cpus=0)(ProgressBoard).remote()


class Reporter:
    """The trainer's ``progress`` callback inside a worker. ``p`` has ``t_env``, ``t_max``, ``steps_per_s``.

    It also forwards each greedy evaluation (``evaluation``, a trainer ``on_evaluation`` callback). Every call
    to the board is fire-and-forget: a blocking ``ray.get`` (or ``ray.wait``) inside a task makes Ray release
    the task's CPU and start another task on it (measured: three runs on two CPUs), so stop requests travel
    by a file beside the run's checkpoint instead (``mask.tracked_run.request_stop``)."""

    def __init__(self, board, key: str, attempt: int = 1, min_interval_s: float = 1.0) -> None:
        self.board, self.key, self.attempt, self.min_interval_s = board, key, attempt, min_interval_s
        self._last = 0.0
        self._first: tuple[float, int] | None = None
        self.started = time.time()
        self.send(
            state="running",
            t_env=0,
            pid=os.getpid(),
            node=socket.gethostname(),
            attempt=attempt,
            started=self.started,
        )

    def send(self, **info: Any) -> None:
        if self.board is None:
            return
        with contextlib.suppress(Exception):  # progress must never break a run
            self.board.report.remote(self.key, info)

    def evaluation(self, trainer: Any, metrics: dict[str, Any]) -> None:
        if self.board is None:
            return
        numbers = {k: float(v) for k, v in metrics.items() if isinstance(v, (int, float))}
        with contextlib.suppress(Exception):  # progress must never break a run
            self.board.report_evaluation.remote(self.key, int(trainer.counters.t_env), numbers)

    def __call__(self, p: Any) -> None:
        now = time.time()
        t_env = int(getattr(p, "t_env", 0))
        if self._first is None and t_env > 0:
            self._first = (now, t_env)
        if now - self._last < self.min_interval_s:
            return
        self._last = now
        # The rate for the ETA: env steps per wall second since this attempt's loop started (evaluations,
        # checkpoints and logging included), once there are 2 s of it; None before.
        rate = None
        if self._first is not None and now - self._first[0] >= 2.0:
            rate = (t_env - self._first[1]) / (now - self._first[0])
        self.send(
            state="running",
            t_env=t_env,
            t_max=int(getattr(p, "t_max", 0) or 0),
            steps_per_s=rate,
            inst_steps_per_s=float(getattr(p, "steps_per_s", 0.0) or 0.0),
            pid=os.getpid(),
        )


# ---- formatting ------------------------------------------------------------------------------------------


def fmt_duration(seconds: float | None) -> str:
    if seconds is None or math.isnan(seconds) or seconds == float("inf"):
        return "?"
    seconds = round(max(0.0, seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    if h:
        return f"{h}h{m:02d}m"
    if m:
        return f"{m}m{s:02d}s"
    return f"{s}s"


def fmt_steps(n: float) -> str:
    if n >= 1_000_000:
        return f"{n / 1e6:.2f}M"
    if n >= 10_000:
        return f"{n / 1e3:.0f}k"
    if n >= 1000:
        return f"{n / 1e3:.1f}k"
    return str(int(n))


@dataclass
class Status:
    done: int
    running: int
    left: int
    failed: int
    line: str
    eta_s: float | None


def summarize(
    title: str,
    total: int,
    done: int,
    failed: int,
    running: dict[str, dict[str, Any]],
    pending_steps: int,
    labels: dict[str, str],
    elapsed_s: float,
) -> Status:
    """One status line. ``running``: progress entries of the runs in flight (key -> info);
    ``pending_steps``: the t_max sum of runs not started yet. ETA = remaining steps / current total rate."""
    # Per-run rates (None until a run has a couple of seconds of training); runs without one yet are
    # assumed to go at the mean rate of the others. Runs not started yet share the slots in use now.
    rates = {k: v.get("steps_per_s") for k, v in running.items()}
    known = [r for r in rates.values() if r]
    mean_rate = sum(known) / len(known) if known else None
    remaining = pending_steps
    rate = 0.0
    slowest_key, slowest_eta = None, -1.0
    for key, info in running.items():
        t_env, t_max = info.get("t_env", 0), info.get("t_max", 0) or 0
        sps = rates[key] or mean_rate or 0.0
        rem = max(0, t_max - t_env)
        remaining += rem
        rate += sps
        eta = rem / sps if sps > 0 else float("inf")
        if eta > slowest_eta:
            slowest_key, slowest_eta = key, eta
    left = total - done - len(running)
    parts = [f"[{title}] {done}/{total} done", f"{len(running)} running", f"{left} left"]
    if failed:
        parts.append(f"{failed} failed")
    line = ", ".join(parts)
    if slowest_key is not None:
        info = running[slowest_key]
        t_env, t_max = info.get("t_env", 0), info.get("t_max", 0) or 0
        pct = f" ({100 * t_env / t_max:.0f}%)" if t_max else ""
        sps = info.get("steps_per_s")
        att = info.get("attempt", 1)
        retry = f" attempt {att}" if att and att > 1 else ""
        line += (
            f" | slowest: {labels.get(slowest_key, slowest_key)} {fmt_steps(t_env)}/{fmt_steps(t_max)}"
            f"{pct} {f'{sps:.0f}' if sps else '?'} steps/s{retry}"
        )
    eta = None
    if rate > 0:
        eta = remaining / rate
        line += f" | ETA {fmt_duration(eta)}"
    elif left or running:
        line += " | ETA ?"
    line += f" | elapsed {fmt_duration(elapsed_s)}"
    return Status(done=done, running=len(running), left=left, failed=failed, line=line, eta_s=eta)


def default_interval() -> float:
    """Seconds between status lines: 5 on a terminal, 15 in CI logs / pipes."""
    env = os.environ.get("MASK_PROGRESS_INTERVAL")
    if env:
        return max(0.5, float(env))
    return 5.0 if sys.stdout.isatty() and not os.environ.get("CI") else 15.0
