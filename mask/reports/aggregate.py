"""From runs to statistics: grouping by tags, curves on a common grid, per-seed summaries, t intervals.

Definitions (all per seed, on the seed's test evaluations of one metric, step = environment steps):

- **grid**: the evaluations of every seed are binned to the nearest multiple of the test interval (the
  median spacing of the evaluations of the experiment, rounded to two significant digits); a seed with two
  evaluations in one bin contributes their mean. At each grid point the curve is the mean over the seeds
  that have an evaluation there, the band their standard deviation (ddof = 1, drawn where >= 2 seeds).
- **final**: mean of the seed's evaluations in the last ``FINAL_FRACTION`` of its training steps
  (step >= (1 - FINAL_FRACTION) * last step).
- **average**: mean of all the seed's evaluations (evaluations are equally spaced, so this is the
  average over the whole of training).
- **late_mean** / **late_std**: mean and standard deviation (ddof = 0, the spread of the curve itself)
  of the seed's evaluations in the last ``LATE_FRACTION`` of its training steps.

Across seeds: mean, standard deviation (ddof = 1) and a 95% **Student's t interval** of the mean
(``INTERVAL_METHOD``): ``mean ± t_{0.975, n-1} * s / sqrt(n)``. For a linear combination
``sum_j c_j * mean_j`` of independent series' means (a difference, a gap averaged over K) the standard error
is ``sqrt(sum_j c_j^2 s_j^2 / n_j)`` and the degrees of freedom are Welch-Satterthwaite's,
``(sum_j v_j)^2 / sum_j (v_j^2 / (n_j - 1))`` with ``v_j = c_j^2 s_j^2 / n_j`` (terms with ``v_j = 0`` left
out); when every term has zero spread the interval is the point itself. Why not a bootstrap: at the seed
counts used here (n = 2..5) a percentile bootstrap of the mean is far too narrow (at n = 3 it covers a
normal mean about 75% of the time for a nominal 95%), while the t interval is exact for normal seeds and
Welch's version stays at >= 94% for the combinations the claims use (tested in
``tests/test_reports_units.py``). It needs at least 2 seeds in every term.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from mask import schema
from mask.reports.catalog import ExperimentSpec, SeriesKey, SeriesSpec
from mask.reports.queries import RunRecord

FINAL_FRACTION = 0.1
LATE_FRACTION = 0.5
CONFIDENCE = 0.95
INTERVAL_METHOD = (
    "Student's t interval of the mean over seeds (Welch-Satterthwaite degrees of freedom for "
    "a combination of several series)"
)
SUMMARIES = ("final", "average", "late_mean", "late_std")


def series_key(tags: dict[str, str]) -> SeriesKey:
    """The series a run belongs to, from its tags ("n/a" or a missing tag -> None)."""

    def number(tag: str, kind):
        try:
            return kind(tags[tag])
        except (KeyError, ValueError):
            return None

    return SeriesKey(
        tags.get(schema.TAG_ALGO, "?"), number(schema.TAG_K, int), number(schema.TAG_ERASURE, float)
    )


@dataclass
class Series:
    """The runs of one series of an experiment. ``spec`` is None for runs no declared series expects."""

    spec: SeriesSpec | None
    runs: list[RunRecord] = field(default_factory=list)  # not FAILED: these make the statistics
    failed: list[RunRecord] = field(default_factory=list)

    @property
    def algo(self) -> str:
        return self.spec.algo if self.spec else series_key((self.runs + self.failed)[0].tags).algo

    @property
    def erasure(self) -> float | None:
        keys = {series_key(r.tags).erasure for r in self.runs}
        return keys.pop() if len(keys) == 1 else (self.spec.erasure if self.spec else None)

    @property
    def label(self) -> str:
        """The runs' ``TAG_SERIES`` label (the most common one), else the expected series' name."""
        labels = [r.tags[schema.TAG_SERIES] for r in self.runs + self.failed if r.tags.get(schema.TAG_SERIES)]
        if labels:
            return max(sorted(set(labels)), key=labels.count)
        if self.spec:
            return self.spec.label
        key = series_key((self.runs + self.failed)[0].tags)
        return f"{key.algo} (K={key.k}, p={key.erasure})"

    @property
    def n_seeds(self) -> int:
        return len(self.runs)

    def per_seed(self, metric: str, summary: str) -> np.ndarray:
        """One value per seed that logged ``metric`` (see the module docstring for ``summary``)."""
        return np.array(
            [summarize(*r.histories[metric], summary) for r in self.runs if metric in r.histories]
        )

    def max_step(self, metric: str) -> int | None:
        steps = [int(r.histories[metric][0][-1]) for r in self.runs if metric in r.histories]
        return max(steps) if steps else None


@dataclass
class ExperimentResult:
    spec: ExperimentSpec
    profile: str
    series: list[Series]  # the declared series in order (possibly without runs), then unexpected ones
    interval: float

    def get(self, spec: SeriesSpec) -> Series:
        return next(s for s in self.series if s.spec == spec)

    @property
    def missing(self) -> list[Series]:
        return [s for s in self.series if s.n_seeds == 0]

    @property
    def extra(self) -> list[Series]:
        return [s for s in self.series if s.spec is None]

    @property
    def failed(self) -> list[RunRecord]:
        return [r for s in self.series for r in s.failed]

    @property
    def unfinished(self) -> list[RunRecord]:
        return [r for s in self.series for r in s.runs if not r.finished]

    def seed_counts(self) -> str:
        """'3 seeds' or '2-3 seeds' over the series that have runs."""
        counts = sorted({s.n_seeds for s in self.series if s.n_seeds})
        if not counts:
            return "no runs"
        text = str(counts[0]) if len(counts) == 1 else f"{counts[0]}-{counts[-1]}"
        return f"{text} seed{'s' if counts[-1] > 1 else ''}"


def group(spec: ExperimentSpec, profile: str, runs: Sequence[RunRecord]) -> ExperimentResult:
    """Put each run in the first declared series its tags match; the others form series of their own."""
    declared = [Series(s) for s in spec.series]
    extra: dict[SeriesKey, Series] = {}
    for run in runs:
        key = series_key(run.tags)
        target = next((s for s in declared if s.spec.matches(key)), None)
        if target is None:
            target = extra.setdefault(key, Series(None))
        (target.failed if run.failed else target.runs).append(run)
    for series in [*declared, *extra.values()]:
        series.runs.sort(key=lambda r: _seed_order(r.seed))
    result_series = declared + [s for s in extra.values() if s.runs or s.failed]
    return ExperimentResult(spec, profile, result_series, test_interval(runs, spec.metrics[0]))


def _seed_order(seed: str) -> tuple[int, str]:
    return (int(seed), "") if seed.lstrip("-").isdigit() else (0, seed)


def test_interval(runs: Sequence[RunRecord], metric: str) -> float:
    """Median spacing of the evaluations (two significant digits); 1 when it cannot be told."""
    gaps = [np.diff(r.histories[metric][0]) for r in runs if metric in r.histories]
    gaps = np.concatenate(gaps) if gaps else np.array([])
    gaps = gaps[gaps > 0]
    return float(f"{np.median(gaps):.2g}") if gaps.size else 1.0


# ---- per-seed summaries ------------------------------------------------------------------------------


def summarize(steps: np.ndarray, values: np.ndarray, summary: str) -> float:
    if summary == "average":
        return float(values.mean())
    fraction = FINAL_FRACTION if summary == "final" else LATE_FRACTION
    window = values[steps >= (1.0 - fraction) * steps[-1]]
    if summary in ("final", "late_mean"):
        return float(window.mean())
    if summary == "late_std":
        return float(window.std())
    raise ValueError(f"unknown summary {summary!r}; expected one of {SUMMARIES}")


# ---- curves ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Curve:
    steps: np.ndarray  # grid points with at least one seed
    mean: np.ndarray
    std: np.ndarray  # NaN where fewer than 2 seeds
    n: np.ndarray  # seeds per grid point


def curve(series: Series, metric: str, interval: float) -> Curve | None:
    """Mean and std over seeds on the binned grid (module docstring); None if no seed logged ``metric``."""
    per_seed = []
    for run in series.runs:
        if metric in run.histories:
            steps, values = run.histories[metric]
            bins = np.rint(steps / interval).astype(np.int64)
            uniq, inverse = np.unique(bins, return_inverse=True)
            per_seed.append(dict(zip(uniq, np.bincount(inverse, values) / np.bincount(inverse))))
    if not per_seed:
        return None
    grid = np.array(sorted(set().union(*per_seed)), dtype=np.int64)
    table = np.array([[seed.get(b, np.nan) for b in grid] for seed in per_seed])
    n = np.sum(~np.isnan(table), axis=0)
    mean = np.nanmean(table, axis=0)
    std = np.full(grid.shape, np.nan)
    many = n >= 2
    std[many] = np.nanstd(table[:, many], axis=0, ddof=1)
    return Curve(grid * interval, mean, std, n)


# ---- statistics over seeds ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Estimate:
    """Mean over seeds (or a linear combination of means), its std and 95% t interval."""

    value: float
    std: float  # NaN for combinations and single seeds
    lo: float  # NaN with fewer than 2 seeds in some term
    hi: float
    n: tuple[int, ...]  # seeds per term
    df: float = float("nan")  # degrees of freedom of the t quantile (inf: zero spread, the point itself)


def estimate(
    samples: Sequence[np.ndarray], coefs: Sequence[float] | None = None, confidence: float = CONFIDENCE
) -> Estimate:
    """sum_j coef_j * mean(samples_j), with the t interval of the module docstring."""
    from scipy import stats

    coefs = [1.0] * len(samples) if coefs is None else list(coefs)
    samples = [np.asarray(s, dtype=np.float64) for s in samples]
    n = tuple(len(s) for s in samples)
    if min(n) == 0:
        return Estimate(np.nan, np.nan, np.nan, np.nan, n)
    value = float(sum(c * s.mean() for c, s in zip(coefs, samples)))
    std = float(samples[0].std(ddof=1)) if len(samples) == 1 and n[0] >= 2 else np.nan
    if min(n) < 2:
        return Estimate(value, std, np.nan, np.nan, n)
    v = [c * c * s.var(ddof=1) / len(s) for c, s in zip(coefs, samples)]
    se2 = float(sum(v))
    if se2 <= 0.0:
        return Estimate(value, std, value, value, n, float("inf"))
    df = se2 * se2 / sum(vj * vj / (nj - 1) for vj, nj in zip(v, n) if vj > 0)
    half = float(stats.t.ppf(0.5 + confidence / 2, df)) * math.sqrt(se2)
    return Estimate(value, std, value - half, value + half, n, float(df))


# ---- a study's curves: per seed {t_env: value} (mask.study, mask.reports.study) ---------------------------

TRIAL_LATE_FRACTION = 0.25  # a study's "late training": the last quarter of a run's evaluations


def mean_curve(curves: list[dict[int, float]]) -> list[tuple[int, float]]:
    """The mean over seeds at every evaluation step that all seeds have."""
    if not curves:
        return []
    steps = sorted(set.intersection(*(set(c) for c in curves)))
    return [(s, sum(c[s] for c in curves) / len(curves)) for s in steps]


def objective_value(curves: list[dict[int, float]], objective: str) -> float:
    """Per seed the statistic of its curve (mean over its evaluations, or the final one), then the mean over
    seeds (with equal evaluation grids this is the mean of the seed-mean curve: Figure 4's statistic)."""
    stats = []
    for c in curves:
        if not c:
            return math.nan
        vals = [c[s] for s in sorted(c)]
        stats.append(sum(vals) / len(vals) if objective == "mean_over_training" else vals[-1])
    return sum(stats) / len(stats) if stats else math.nan


def late_value(curves: list[dict[int, float]]) -> float:
    """Mean over seeds of each seed's mean over its last ``TRIAL_LATE_FRACTION`` of evaluations."""
    vals = []
    for c in curves:
        steps = sorted(c)
        if steps:
            tail = steps[-max(1, math.ceil(TRIAL_LATE_FRACTION * len(steps))) :]
            vals.append(sum(c[s] for s in tail) / len(tail))
    return sum(vals) / len(vals) if vals else math.nan
