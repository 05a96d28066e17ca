"""What the reports expect to find: the paper's figures, each naming its experiment file and its layout; the
series each one should contain come from that file (``studies/fig*.toml``), never from a list here.

A series is identified by its tags (algorithm, K, erasure probability), never by its legend label: the
label a figure shows comes from the runs' ``TAG_SERIES`` tag. The ``label`` (the file's series label) is used
only to name a series that has no runs, so that it can be reported and drawn as absent.

The paper's figures are the experiment files that declare ``figure = "<name>"`` (``paper()``, read on first use;
nothing is resolved at import). From a file's ``[[series]]`` (``series_of``): the algorithm; K (``k_effective``
of the resolved config) when the algorithm uses it, else any; the erasure probability (``erasure_p``) only where
two series of the file share algorithm and K, else any. The named series of ``Paper`` (``mask_k4`` ...) are
look-ups in those series for the figures, tables and claims that single one out.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

from mask import config, envs, experiments, registry


@dataclass(frozen=True)
class SeriesKey:
    """The tag values that put a run in a series (``None``: tag absent or "n/a")."""

    algo: str
    k: int | None
    erasure: float | None


@dataclass(frozen=True)
class SeriesSpec:
    """An expected series: the runs whose tags match. ``k`` / ``erasure`` = ``None`` match any value."""

    algo: str
    label: str
    k: int | None = None
    erasure: float | None = None

    def matches(self, key: SeriesKey) -> bool:
        k_ok = self.k is None or key.k == self.k
        erasure_ok = self.erasure is None or (
            key.erasure is not None and abs(key.erasure - self.erasure) < 1e-9
        )
        return key.algo == self.algo and k_ok and erasure_ok


@dataclass(frozen=True)
class ExperimentSpec:
    """A declared experiment (an MLflow experiment of that name) and the metrics its reports need."""

    name: str
    env_label: str
    metrics: tuple[str, ...]
    series: tuple[SeriesSpec, ...]

    def find(self, algo: str, k: int | None = None, erasure: float | None = None) -> SeriesSpec:
        """The one series of ``algo`` (with K ``k`` / erasure ``erasure`` when given); KeyError otherwise."""
        found = [
            s
            for s in self.series
            if s.algo == algo and (k is None or s.k == k) and (erasure is None or s.erasure == erasure)
        ]
        if len(found) != 1:
            raise KeyError(f"{self.name}: {len(found)} series of algo={algo} k={k} erasure={erasure}")
        return found[0]


def series_of(file: str | Path) -> tuple[str, tuple[SeriesSpec, ...]]:
    """(experiment name, the expected series) of an experiment file, in the file's order."""
    exp = experiments.load_experiment(file)
    rows = []
    for i, raw in enumerate(exp.series):
        for entry in experiments.series_variants(raw, f"{exp.path}: series[{i}]"):
            label = entry.pop("label").strip()
            entry.pop("seeds", None)
            cfg = config.resolve({"env": exp.env, **exp.common, **entry})
            k = cfg.k_effective if registry.get(cfg.algo).uses_k else None
            rows.append((cfg.algo, label, k, float(cfg.erasure_p)))
    shared = {(a, k) for a, _, k, _ in rows if sum(1 for b, _, j, _ in rows if (b, j) == (a, k)) > 1}
    return exp.name, tuple(
        SeriesSpec(a, label, k, e if (a, k) in shared else None) for a, label, k, e in rows
    )


def figure_spec(path: Path) -> ExperimentSpec:
    """The paper figure an experiment file declares (``figure = "fig2"``): its series, the environment's
    label and the file's ``metrics``."""
    exp = experiments.load_experiment(path)
    name, series = series_of(path)
    return ExperimentSpec(name, envs.facts(exp.env).label or exp.env, tuple(exp.metrics), series)


@dataclass(frozen=True)
class Paper:
    """The paper's figures (every experiment file with a ``figure``, in the order of their names) and the
    series the figures, tables and claims single out (look-ups in the files' series)."""

    figures: dict[str, ExperimentSpec]  # figure name (the file's ``figure``) -> its experiment

    @property
    def experiments(self) -> tuple[ExperimentSpec, ...]:
        return tuple(self.figures.values())

    def figure(self, name: str) -> ExperimentSpec:
        if name not in self.figures:
            raise KeyError(
                f"no experiment file declares figure = {name!r} (declared: {', '.join(self.figures)})"
            )
        return self.figures[name]

    @property
    def fig2(self) -> ExperimentSpec:
        return self.figure("fig2")

    @property
    def fig3(self) -> ExperimentSpec:
        return self.figure("fig3")

    @property
    def fig4(self) -> ExperimentSpec:
        return self.figure("fig4")

    @property
    def qmix(self) -> SeriesSpec:
        return self.fig2.find("qmix")

    @property
    def riskq(self) -> SeriesSpec:
        return self.fig2.find("riskq")

    @property
    def masia(self) -> SeriesSpec:
        return self.fig2.find("masia")

    @property
    def mask_k4(self) -> SeriesSpec:
        return self.fig2.find("mask", k=4, erasure=1.0)

    @property
    def mask_k4_erasure(self) -> SeriesSpec:
        return self.fig2.find("mask", k=4, erasure=0.7)

    @property
    def mask_k1(self) -> SeriesSpec:
        return self.fig3.find("mask", k=1)

    @property
    def mask_by_k(self) -> dict[int, SeriesSpec]:
        return {s.k: s for s in self.fig4.series if s.algo == "mask"}

    @property
    def random_by_k(self) -> dict[int, SeriesSpec]:
        return {s.k: s for s in self.fig4.series if s.algo == "random_k"}

    @property
    def k_values(self) -> tuple[int, ...]:
        return tuple(self.mask_by_k)


@functools.cache
def paper() -> Paper:
    """The paper's figures, read from ``studies/`` on first use (never at import)."""
    found = {e.figure: figure_spec(e.path) for e in experiments.manifest() if e.figure is not None}
    return Paper(dict(sorted(found.items())))
