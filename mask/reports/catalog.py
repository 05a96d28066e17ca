"""What the reports expect to find: the declared experiments and the series each one should contain.

A series is identified by its tags (algorithm, K, erasure probability), never by its legend label: the
label a figure shows comes from the runs' ``TAG_SERIES`` tag. The ``label`` below is used only to name a
series that has no runs, so that it can be reported and drawn as absent.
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
        erasure_ok = self.erasure is None or (key.erasure is not None and abs(key.erasure - self.erasure) < 1e-9)
        return key.algo == self.algo and k_ok and erasure_ok


@dataclass(frozen=True)
class ExperimentSpec:
    """A declared experiment (an MLflow experiment of that name) and the metrics its reports need."""

    name: str
    env_label: str
    metrics: tuple[str, ...]
    series: tuple[SeriesSpec, ...]


QMIX = SeriesSpec("qmix", "QMIX")
RISKQ = SeriesSpec("riskq", "RiskQ")
MASIA = SeriesSpec("masia", "MASIA")
MASK_K4 = SeriesSpec("mask", "MASK (K=4)", k=4, erasure=1.0)
MASK_K4_ERASURE = SeriesSpec("mask", "MASK (K=4, p=0.7)", k=4, erasure=0.7)
MASK_K1 = SeriesSpec("mask", "MASK (K=1)", k=1)
K_VALUES = (0, 1, 2, 3, 4, 5)
MASK_BY_K = {k: SeriesSpec("mask", f"MASK (K={k})", k=k) for k in K_VALUES}
RANDOM_BY_K = {k: SeriesSpec("random_k", f"Random-K (K={k})", k=k) for k in K_VALUES}

FIG2 = ExperimentSpec(
    name="fig2",
    env_label="Hallway Group",
    metrics=(schema.M_TEST_WIN_GROUP, schema.M_TEST_COMM_RATE, schema.M_TEST_SCHEDULED_RATE),
    series=(QMIX, RISKQ, MASIA, MASK_K4, MASK_K4_ERASURE),
)
FIG3 = ExperimentSpec(
    name="fig3",
    env_label="MACF",
    metrics=(schema.M_TEST_RETURN, schema.M_TEST_CRASHES),
    series=(QMIX, RISKQ, MASIA, MASK_K1),
)
FIG4 = ExperimentSpec(
    name="fig4",
    env_label="Hallway Group",
    metrics=(schema.M_TEST_WIN_GROUP,),
    series=(*MASK_BY_K.values(), *RANDOM_BY_K.values(), MASIA),
)
EXPERIMENTS = (FIG2, FIG3, FIG4)
