"""`make figures`: MLflow queries -> figures (PNG, PDF), tables (Markdown, LaTeX) and the claims check.

Modules: ``catalog`` (expected experiments and series), ``queries`` (MLflow), ``aggregate`` (grouping,
curves, statistics), ``style`` + ``figures`` (plots), ``tables``, ``claims``, ``traces`` (the episode-trace
artifact format, shared with the trainer), ``k_ablation`` (Figure 4's numbers and the table beside it),
``ladder`` (the component ladders' verdicts), ``diagnosis`` (the Hallway Group plateau diagnosis), ``build``
(the entry point).
"""

from __future__ import annotations

from pathlib import Path


def build_all(
    out_dir: str | Path = "reports", profile: str | None = None, tracking_uri: str | None = None, files=None
) -> int:
    """Build every report into ``out_dir``; returns the exit code (see ``mask.reports.build.build_all``).

    Imported lazily so that ``mask.reports.traces`` (used by the trainer) does not pull in matplotlib.
    """
    from mask.reports.build import build_all as build

    return build(out_dir, profile, tracking_uri, files=files)
