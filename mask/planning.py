"""``mask reproduce --plan``: what a sweep would do, and what it would cost, without doing any of it.

For every run the experiment files declare under a profile, the same decision ``sweep.run_specs`` makes before
it starts (``sweep._Plan``): *finished* (a FINISHED run with its run key in its experiment: skipped), *held*
(another process holds its lease and trains it), *copy* (an identical FINISHED run, same run key, in another
experiment: copied, not trained), *copy after* (the same run key is trained by this sweep for another
experiment, then copied) or *train* (with the environment steps it has left: an unfinished run resumes from its
checkpoint). Per series one line, then the wall-time estimate of ``throughput.estimate_line`` (this store's
measured throughput) on ``num_cpus`` CPUs (default: this machine's). Robustness files: how many evaluations are
made, how many are to make and how many of those wait for their training run.

Nothing is written: no store is created where there is none (then every run is to train), no experiment is
created, nothing is copied, no Ray is started. Exit code 0, or 2 for a bad file (as ``mask reproduce``).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from mask import leases, robustness, store, throughput, tracking
from mask.experiments import ExperimentError, RunSpec, manifest
from mask.sweep import Selection, read_files, remaining_steps

STATES = ("finished", "held", "copy", "copy after", "train")


@dataclass(frozen=True)
class Decision:
    spec: RunSpec
    state: str  # one of STATES
    steps_left: int  # environment steps still to train (0 unless "train")


def _store_exists() -> bool:
    """Whether the tracking store is there to be read (a server URI is taken to be; a SQLite file must exist:
    opening a missing one would create it)."""
    uri = store.tracking_uri()
    db = store.sqlite_path(uri)
    return db is None or db.exists()


def decide(specs: Sequence[RunSpec], exists: bool = True) -> list[Decision]:
    """What ``sweep.run_specs`` would do with each of ``specs`` now, read from the store without writing to
    it (``exists``: whether there is a store, ``_store_exists``)."""
    if not specs:
        return []
    c = store.client() if exists else None  # no store: nothing finished, held or to copy yet
    exp_ids: dict[str, str | None] = {}
    for name in dict.fromkeys(s.experiment for s in specs):
        exp = None if c is None else store.retry(c.get_experiment_by_name, name)
        exp_ids[name] = None if exp is None else exp.experiment_id
    out: list[Decision] = []
    trained: set[str] = set()
    for s in specs:
        exp_id = exp_ids[s.experiment]
        run = None if exp_id is None else tracking.find_run(exp_id, s.run_key, c=c)
        if run is not None and run.info.status == "FINISHED":
            out.append(Decision(s, "finished", 0))
        elif c is not None and not leases.lease_free(s.run_key):
            out.append(Decision(s, "held", 0))
        elif c is not None and tracking.find_finished_anywhere(s.run_key, c=c) is not None:
            out.append(Decision(s, "copy", 0))
        elif s.run_key in trained:
            out.append(Decision(s, "copy after", 0))
        else:
            trained.add(s.run_key)
            out.append(Decision(s, "train", remaining_steps(s, run)))
    return out


def _steps(n: int) -> str:
    if n >= 1_000_000:
        return f"{n / 1e6:.2f}M"
    return f"{n / 1e3:.0f}k" if n >= 10_000 else str(n)


def series_lines(decisions: Sequence[Decision], title: str) -> list[str]:
    """One line per (experiment, series), in declared order: the count of each state, and the steps left."""
    groups: dict[tuple[str, str], list[Decision]] = {}
    for d in decisions:
        groups.setdefault((d.spec.experiment, d.spec.series), []).append(d)
    lines = []
    for (experiment, series), ds in groups.items():
        counts = [f"{sum(d.state == st for d in ds)} {st}" for st in STATES if any(d.state == st for d in ds)]
        left = sum(d.steps_left for d in ds)
        seeds = [str(d.spec.seed) for d in ds if d.state == "train"]
        tail = (
            f" ({_steps(left)} env steps left; seed{'s' * (len(seeds) > 1)} {', '.join(seeds)})"
            if seeds
            else ""
        )
        lines.append(f"[{title}] {experiment} | {series}: {', '.join(counts)}{tail}")
    return lines


def total_line(decisions: Sequence[Decision], title: str, cpus: int, exists: bool = True) -> str:
    """The counts over every run, then the wall-time estimate of the runs to train."""
    counts = ", ".join(f"{sum(d.state == st for d in decisions)} {st}" for st in STATES)
    todo = [d for d in decisions if d.state == "train"]
    if not todo:
        return f"[{title}] {len(decisions)} runs: {counts}; nothing to train"
    estimate = throughput.estimate_line(
        title,
        [(d.spec.overrides, d.spec.t_max, d.steps_left) for d in todo],
        cpus,
        copies=sum(d.state == "copy after" for d in decisions),
        observed=None if exists else {},
    )
    return f"[{title}] {len(decisions)} runs: {counts}\n{estimate}"


def evaluation_lines(
    files: Sequence[str | os.PathLike], profile: str, title: str, exists: bool = True
) -> list[str]:
    """Per robustness file: evaluations made, to make, and of those how many wait for their training run."""
    lines = []
    for f in files:
        rob = robustness.load(f)
        tasks = robustness.plan(rob, profile)
        done = robustness.done_keys(rob) if exists else set()
        sources = robustness.finished_sources(rob, profile) if exists else {}
        todo = [t for t in tasks if t.eval_key not in done]
        waiting = sum(t.run_key not in sources for t in todo)
        lines.append(
            f"[{title}] {rob.name} (evaluations): {len(tasks) - len(todo)} made, {len(todo)} to make"
            + (f" ({waiting} wait for their training run)" if waiting else "")
        )
    return lines


def describe(
    files: Sequence[str | os.PathLike] | None,
    profile: str,
    num_cpus: int | None = None,
    out=None,
    selection: Selection | None = None,
) -> int:
    """Print the plan of ``mask reproduce --profile profile [--series ... --seeds ...] [files]``; returns the
    exit code (0, or 2 for a bad file or selection)."""
    out = out or sys.stdout
    title = f"plan {profile}"
    empty = not _store_exists()
    paths = [Path(f) for f in files] if files else [e.path for e in manifest()]
    try:
        specs, evaluations = read_files(paths, profile, selection)
        decisions = decide(specs, not empty)
        cpus = num_cpus or os.cpu_count() or 1
        lines = series_lines(decisions, title)
        if decisions:
            lines.append(total_line(decisions, title, cpus, not empty))
        lines += evaluation_lines(evaluations, profile, title, not empty)
        if selection:
            lines.insert(0, f"[{title}] {Selection.NOTE}")
    except (ExperimentError, store.TrackingError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if empty:
        lines.insert(
            0, f"[{title}] no store at {store.shown_uri(store.tracking_uri())} yet: every run is to train"
        )
    print("\n".join(lines), file=out, flush=True)
    return 0
