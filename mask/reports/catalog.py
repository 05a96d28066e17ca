"""What the reports expect to find: the paper's figures, each naming its experiment file and its layout; the
series each one should contain come from that file (``studies/fig*.toml``), never from a list here.

A series is identified by its tags (algorithm, K, erasure probability), never by its legend label: the
label a figure shows comes from the runs' ``TAG_SERIES`` tag. The ``label`` (the file's series label) is used
only to name a series that has no runs, so that it can be reported and drawn as absent.

From a file's ``[[series]]`` (``series_of``): the algorithm; K (``k_effective`` of the resolved config) when the
algorithm uses it, else any; the erasure probability (``erasure_p``) only where two series of the file share
algorithm and K, else any. The named series below (``MASK_K4`` ...) are look-ups in those series for the
figures, tables and claims that single one out.
"""

from __future__ import annotations

from dataclasses import dataclass

from mask import schema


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


@dataclass(frozen=True)
class Figure:
    """A paper figure: the experiment file it draws and its layout (environment label, metrics)."""

    file: str
    env_label: str
    metrics: tuple[str, ...]


FIGURES = (
    Figure(
        "fig2_hallway_group.toml",
        "Hallway Group",
        (schema.M_TEST_WIN_GROUP, schema.M_TEST_COMM_RATE, schema.M_TEST_SCHEDULED_RATE),
    ),
    Figure("fig3_macf.toml", "MACF", (schema.M_TEST_RETURN, schema.M_TEST_CRASHES)),
    Figure("fig4_k_ablation.toml", "Hallway Group", (schema.M_TEST_WIN_GROUP,)),
)


def series_of(file: str) -> tuple[str, tuple[SeriesSpec, ...]]:
    """(experiment name, the expected series) of an experiment file, in the file's order."""
    from mask import config, experiments, registry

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


def experiment_spec(figure: Figure) -> ExperimentSpec:
    name, series = series_of(figure.file)
    return ExperimentSpec(name, figure.env_label, figure.metrics, series)


FIG2, FIG3, FIG4 = EXPERIMENTS = tuple(experiment_spec(f) for f in FIGURES)

# The series the figures, tables and claims single out (look-ups in the files' series).
QMIX = FIG2.find("qmix")
RISKQ = FIG2.find("riskq")
MASIA = FIG2.find("masia")
MASK_K4 = FIG2.find("mask", k=4, erasure=1.0)
MASK_K4_ERASURE = FIG2.find("mask", k=4, erasure=0.7)
MASK_K1 = FIG3.find("mask", k=1)
MASK_BY_K = {s.k: s for s in FIG4.series if s.algo == "mask"}
RANDOM_BY_K = {s.k: s for s in FIG4.series if s.algo == "random_k"}
K_VALUES = tuple(MASK_BY_K)
