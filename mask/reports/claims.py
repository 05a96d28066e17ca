"""The claims check: every quantitative claim of the paper, with its criterion fixed in code before any data.

A claim's reproduced value is a linear combination of series means over seeds (one series, a difference,
a gap averaged over K) with its 95% Student's t interval (Welch-Satterthwaite degrees of freedom for a
combination; ``mask.reports.aggregate.estimate``), whose coverage holds at the 2-5 seeds used. The verdict
is a predicate on that interval only. A claim is *inconclusive* when the interval straddles the criterion's
boundary, when a series it needs has no runs (its reason starts "missing series: ") or when one has fewer
than ``MIN_SEEDS`` seeds.

Learning preconditions. A claim that presupposes learning (a plateau, "comparable", "matches", "beats", the
MACF stability claims) would pass on untrained, flat and equal curves; a comparison of returns or crashes
between MACF policies that never left the untrained level says nothing about the methods either (a car that
never moves never crashes), so the MACF return and crash comparisons declare it too, and so do Figure 4's gain
claims (K=5 above K=0, the largest gain from K=0 to K=2), whose differences of untrained levels are noise (a
precondition can only turn a verdict into *inconclusive*). Such a
claim declares a ``Learned`` precondition, fixed here with its criterion: the best of the series it compares
(mean over seeds of the *final* value) must have left the untrained level, on Hallway Group at least half the
optimum (``HALF_OPTIMUM`` = 1.0 of 2.0 group wins), on MACF a test return above the random-play level
(``mask.envs.Facts.random_play`` of MACF, measured with uniform random actions on a fixed seed set:
``mask.reports.reference``).
If it is not met the claim is *inconclusive*, whatever its interval says.

Profiles. What a verdict means under a profile is declared with the profile (``studies/profiles.toml``,
``claims``): under a ``pipeline_check`` profile (``quick``) every claim has the verdict *pipeline check*, never
reproduced or not; under an ``at_budget`` one (``short``, a user's own) a verdict holds at that budget only;
under ``reproduction`` (``paper``) it says whether the paper's result is reproduced.

Operational definitions for the claims the paper states in words:
- group-win values are *final* values (mean of the last 10% of a seed's evaluations), except Figure 4's,
  which the paper defines as averaged over the whole of training;
- MACF "high returns throughout training" = test return *averaged over training*, compared with the
  baselines; "stable" = the std of a seed's test-return curve over the second half of training
  (*late_std*) at most ``STABLE_RETURN_STD``; "unstable" = above it. A converged greedy MACF policy varies
  only through the crash draws (-1 each), while the original QMIX code's curve swings by thousands
  (``reference-curves``), so 100 return units separates the two regimes;
- "sufficient to mitigate risk" = fewer test crashes per episode in the second half of training (*late_mean*).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mask import envs, profiles, schema
from mask.reports import catalog
from mask.reports.aggregate import INTERVAL_METHOD, ExperimentResult, estimate
from mask.reports.catalog import ExperimentSpec, SeriesSpec
from mask.reports.tables import decimals, number

MIN_SEEDS = 2
STABLE_RETURN_STD = 100.0
HALLWAY_GROUP_OPTIMUM = envs.facts("hallway_group").optimum["win_group"]
HALF_OPTIMUM = HALLWAY_GROUP_OPTIMUM / 2
MACF_RANDOM_RETURN = envs.facts("macf").random_play["return"]
REPRODUCED, NOT_REPRODUCED, INCONCLUSIVE = "reproduced", "not reproduced", "inconclusive"
PIPELINE_CHECK = "pipeline check"
MISSING = "missing series"  # how a claim's reason begins when a series it needs has no runs (or no metric)
_CI = "the 95% CI"


# ---- criteria: predicates on the interval [lo, hi] -----------------------------------------------------


@dataclass(frozen=True)
class AtLeast:
    threshold: float

    def verdict(self, lo: float, hi: float) -> str:
        return REPRODUCED if lo >= self.threshold else NOT_REPRODUCED if hi < self.threshold else INCONCLUSIVE

    def __str__(self) -> str:
        return f"reproduced if {_CI} lies at or above {self.threshold:g}; not reproduced if entirely below"


@dataclass(frozen=True)
class Above:
    threshold: float

    def verdict(self, lo: float, hi: float) -> str:
        return REPRODUCED if lo > self.threshold else NOT_REPRODUCED if hi <= self.threshold else INCONCLUSIVE

    def __str__(self) -> str:
        return f"reproduced if {_CI} lies above {self.threshold:g}; not reproduced if at or below it"


@dataclass(frozen=True)
class AtMost:
    threshold: float

    def verdict(self, lo: float, hi: float) -> str:
        return REPRODUCED if hi <= self.threshold else NOT_REPRODUCED if lo > self.threshold else INCONCLUSIVE

    def __str__(self) -> str:
        return f"reproduced if {_CI} lies at or below {self.threshold:g}; not reproduced if entirely above"


@dataclass(frozen=True)
class Within:
    low: float
    high: float

    def verdict(self, lo: float, hi: float) -> str:
        if self.low <= lo and hi <= self.high:
            return REPRODUCED
        return NOT_REPRODUCED if hi < self.low or lo > self.high else INCONCLUSIVE

    def __str__(self) -> str:
        return (
            f"reproduced if {_CI} lies within [{self.low:g}, {self.high:g}]; "
            "not reproduced if entirely outside"
        )


# ---- preconditions: learning shown ----------------------------------------------------------------------


@dataclass(frozen=True)
class Learned:
    """The best of the claim's series (mean over seeds of ``summary``) reaches ``threshold`` (``>`` if
    ``strict``, else ``>=``): the series being compared have left the untrained level."""

    metric: str
    threshold: float
    level: str  # what the threshold is, in words
    strict: bool = False
    summary: str = "final"

    def met(self, best: float) -> bool:
        return best > self.threshold if self.strict else best >= self.threshold

    def __str__(self) -> str:
        relation = "above" if self.strict else "at least"
        return (
            f"learning shown: the best compared series has a mean {self.summary} {self.metric} {relation} "
            f"{self.threshold:g} ({self.level}); else inconclusive"
        )


HG_LEARNED = Learned(
    schema.M_TEST_WIN_GROUP,
    HALF_OPTIMUM,
    f"half the optimum of {HALLWAY_GROUP_OPTIMUM:g} group wins",
)
MACF_LEARNED = Learned(
    schema.M_TEST_RETURN, MACF_RANDOM_RETURN, "the random-play level, mask/reports/reference.py", strict=True
)


# ---- claims ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Term:
    experiment: ExperimentSpec
    series: SeriesSpec
    metric: str
    summary: str
    coef: float = 1.0


@dataclass(frozen=True)
class Claim:
    id: str
    text: str
    paper: str
    quantity: str  # what the reproduced value is, in words
    terms: tuple[Term, ...]
    criterion: AtLeast | Above | AtMost | Within
    precondition: Learned | None = None


@functools.cache
def all_claims() -> tuple[Claim, ...]:
    """Every claim, over the series of the paper's figures (``catalog.paper()``, read on first use)."""
    p = catalog.paper()

    def _win(spec: SeriesSpec, summary: str = "final", coef: float = 1.0, experiment=None) -> Term:
        return Term(experiment or p.fig2, spec, schema.M_TEST_WIN_GROUP, summary, coef)

    def _k(k: int, coef: float = 1.0, by_k=None) -> Term:
        return _win((by_k or p.mask_by_k)[k], "average", coef, p.fig4)

    def _ret(spec: SeriesSpec, summary: str, coef: float = 1.0) -> Term:
        return Term(p.fig3, spec, schema.M_TEST_RETURN, summary, coef)

    def _crashes(spec: SeriesSpec, coef: float = 1.0) -> Term:
        return Term(p.fig3, spec, schema.M_TEST_CRASHES, "late_mean", coef)

    return (
        Claim(
            "hg_mask_optimal",
            "MASK (K=4) reaches the optimal group-win rate on Hallway Group",
            "2.0",
            "final group-win, MASK (K=4)",
            (_win(p.mask_k4),),
            AtLeast(1.9),
        ),
        Claim(
            "hg_masia_optimal",
            "MASIA (full communication) also reaches the optimal group-win rate",
            "2.0",
            "final group-win, MASIA",
            (_win(p.masia),),
            AtLeast(1.9),
        ),
        Claim(
            "hg_mask_matches_masia",
            "MASK (K=4) matches MASIA",
            "equal (2.0 and 2.0)",
            "final group-win, MASK (K=4) - MASIA",
            (_win(p.mask_k4), _win(p.masia, coef=-1.0)),
            Within(-0.1, 0.1),
            HG_LEARNED,
        ),
        Claim(
            "hg_qmix_range",
            "QMIX stays between 0.2 and 0.6 group wins",
            "0.2-0.6",
            "final group-win, QMIX",
            (_win(p.qmix),),
            Within(0.2, 0.6),
        ),
        Claim(
            "hg_riskq_range",
            "RiskQ stays between 0.2 and 0.6 group wins",
            "0.2-0.6",
            "final group-win, RiskQ",
            (_win(p.riskq),),
            Within(0.2, 0.6),
        ),
        Claim(
            "erasure_win",
            "Under erasure (p=0.7) MASK (K=4) keeps its group-win rate",
            "≈1.9",
            "final group-win, MASK (K=4, p=0.7)",
            (_win(p.mask_k4_erasure),),
            Within(1.8, 2.0),
        ),
        Claim(
            "erasure_comm",
            "Under erasure (p=0.7) MASK's post-erasure communication rate",
            "≈0.6",
            "final test/comm_rate, MASK (K=4, p=0.7)",
            (Term(p.fig2, p.mask_k4_erasure, schema.M_TEST_COMM_RATE, "final"),),
            Within(0.55, 0.65),
        ),
        Claim(
            "k_improves",
            "Group-win improves as K increases (K=5 above K=0)",
            "increasing in K",
            "group-win averaged over training, MASK K=5 - K=0",
            (_k(5), _k(0, -1.0)),
            Above(0.0),
            HG_LEARNED,
        ),
        Claim(
            "k_largest_gain_0_2",
            "The largest gain is between K=0 and K=2",
            "gain(0->2) > gain(2->5)",
            "(K=2 - K=0) - (K=5 - K=2), MASK, averaged over training",
            (_k(2, 2.0), _k(0, -1.0), _k(5, -1.0)),
            Above(0.0),
            HG_LEARNED,
        ),
        Claim(
            "k_plateau_2",
            "MASK plateaus at K=2",
            "no gain beyond K=2",
            "mean of K=3,4,5 - K=2, MASK, averaged over training",
            (_k(3, 1 / 3), _k(4, 1 / 3), _k(5, 1 / 3), _k(2, -1.0)),
            Within(-0.2, 0.2),
            HG_LEARNED,
        ),
        Claim(
            "k2_near_masia",
            "At K=2 MASK is comparable to full-communication MASIA",
            "comparable",
            "MASK K=2 - MASIA, averaged over training (Figure 4 runs)",
            (_k(2), _win(p.masia, "average", -1.0, p.fig4)),
            Within(-0.2, 0.2),
            HG_LEARNED,
        ),
        Claim(
            "asig_beats_random",
            "A-SIG beats Random-K at equal K",
            "gap > 0",
            "mean over K=1..4 of MASK(K) - Random-K(K), averaged over training",
            tuple(t for k in (1, 2, 3, 4) for t in (_k(k, 0.25), _k(k, -0.25, p.random_by_k))),
            Above(0.0),
            HG_LEARNED,
        ),
        Claim(
            "macf_mask_above_qmix",
            "On MACF, MASK has higher returns than QMIX",
            "higher",
            "test return averaged over training, MASK (K=1) - QMIX",
            (_ret(p.mask_k1, "average"), _ret(p.qmix, "average", -1.0)),
            Above(0.0),
            MACF_LEARNED,
        ),
        Claim(
            "macf_mask_above_masia",
            "On MACF, MASK has higher returns than MASIA",
            "higher",
            "test return averaged over training, MASK (K=1) - MASIA",
            (_ret(p.mask_k1, "average"), _ret(p.masia, "average", -1.0)),
            Above(0.0),
            MACF_LEARNED,
        ),
        Claim(
            "macf_mask_stable",
            "On MACF, MASK is stable",
            "stable",
            "late-training std of the test-return curve, MASK (K=1)",
            (_ret(p.mask_k1, "late_std"),),
            AtMost(STABLE_RETURN_STD),
            MACF_LEARNED,
        ),
        Claim(
            "macf_qmix_unstable",
            "On MACF, QMIX is unstable",
            "unstable",
            "late-training std of the test-return curve, QMIX",
            (_ret(p.qmix, "late_std"),),
            Above(STABLE_RETURN_STD),
            MACF_LEARNED,
        ),
        Claim(
            "macf_masia_unstable",
            "On MACF, MASIA is unstable",
            "unstable",
            "late-training std of the test-return curve, MASIA",
            (_ret(p.masia, "late_std"),),
            Above(STABLE_RETURN_STD),
            MACF_LEARNED,
        ),
        Claim(
            "macf_mask_fewer_crashes_qmix",
            "MASK (K=1) mitigates risk: fewer crashes than QMIX",
            "fewer",
            "late-training crashes / episode, QMIX - MASK (K=1)",
            (_crashes(p.qmix), _crashes(p.mask_k1, -1.0)),
            Above(0.0),
            MACF_LEARNED,
        ),
        Claim(
            "macf_mask_fewer_crashes_masia",
            "MASK (K=1) mitigates risk: fewer crashes than MASIA",
            "fewer",
            "late-training crashes / episode, MASIA - MASK (K=1)",
            (_crashes(p.masia), _crashes(p.mask_k1, -1.0)),
            Above(0.0),
            MACF_LEARNED,
        ),
    )


# ---- evaluation --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ClaimResult:
    claim: Claim
    verdict: str
    value: float
    lo: float
    hi: float
    n_seeds: tuple[int, ...]
    reason: str  # why a claim is inconclusive for lack of data or learning, else ""
    precondition_value: float = math.nan  # the best compared series' level (NaN: no precondition / no data)
    precondition_met: bool | None = None  # None: the claim has no precondition, or no data to test it


def _series_of(term: Term, results: dict[str, ExperimentResult]):
    result = results.get(term.experiment.name)
    return result.get(term.series) if result else None


def precondition(claim: Claim, results: dict[str, ExperimentResult]) -> tuple[float, bool | None, str]:
    """The best level among the claim's series, whether it meets the claim's ``Learned`` precondition, and
    the reason when it does not."""
    cond = claim.precondition
    if cond is None:
        return math.nan, None, ""
    levels = {}
    for term in claim.terms:
        series = _series_of(term, results)
        if series is not None and series.n_seeds:
            values = series.per_seed(cond.metric, cond.summary)
            if values.size:
                levels[f"{series.label} in {term.experiment.name}"] = float(values.mean())
    if not levels:
        return math.nan, None, ""
    best_name = max(levels, key=levels.get)
    best = levels[best_name]
    if cond.met(best):
        return best, True, ""
    relation = "<=" if cond.strict else "<"
    return (
        best,
        False,
        (
            f"learning not shown: best compared series {best_name} has mean {cond.summary} "
            f"{cond.metric} {best:.4g} {relation} {cond.threshold:g} ({cond.level})"
        ),
    )


def evaluate(claim: Claim, results: dict[str, ExperimentResult]) -> ClaimResult:
    samples, missing, few = [], [], []
    for term in claim.terms:
        series = _series_of(term, results)
        values = series.per_seed(term.metric, term.summary) if series else np.array([])
        name = f"{series.label if series else term.series.label} in {term.experiment.name}"
        if series is None or series.n_seeds == 0:
            missing.append(f"no runs of {name}")
        elif values.size == 0:
            missing.append(f"no seed of {name} logged {term.metric}")
        elif values.size < MIN_SEEDS:
            few.append(f"{name} has {values.size} seed (need >= {MIN_SEEDS})")
        samples.append(values)
    level, met, unlearned = precondition(claim, results)
    absent = [f"{MISSING}: {'; '.join(dict.fromkeys(missing))}"] if missing else []
    reason = "; ".join(absent + list(dict.fromkeys(few)) + ([unlearned] if unlearned else []))
    n = tuple(s.size for s in samples)
    if missing:
        return ClaimResult(claim, INCONCLUSIVE, math.nan, math.nan, math.nan, n, reason, level, met)
    e = estimate(samples, [t.coef for t in claim.terms])
    verdict = INCONCLUSIVE if few or met is False else claim.criterion.verdict(e.lo, e.hi)
    return ClaimResult(claim, verdict, e.value, e.lo, e.hi, n, reason, level, met)


def evaluate_all(results: dict[str, ExperimentResult], profile: str | None = None) -> list[ClaimResult]:
    """Every claim; under a pipeline-check profile (``quick``) every verdict is ``PIPELINE_CHECK``."""
    if profile is None:
        profile = next((r.profile for r in results.values()), None)
    outcomes = [evaluate(c, results) for c in all_claims()]
    if profile is not None and profiles.claims(profile) == "pipeline_check":
        outcomes = [dataclasses.replace(r, verdict=PIPELINE_CHECK) for r in outcomes]
    return outcomes


def _precondition_text(r: ClaimResult) -> str:
    cond = r.claim.precondition
    if cond is None:
        return "none"
    status = ("met" if r.precondition_met else "**not met**") if r.precondition_met is not None else "no data"
    level = f" ({number(r.precondition_value)})" if not math.isnan(r.precondition_value) else ""
    return f"{cond}: {status}{level}"


def _value_text(r: ClaimResult) -> str:
    if math.isnan(r.value):
        return "-"
    digits = decimals(r.value, r.lo, r.hi)
    interval = f" [{number(r.lo, digits)}, {number(r.hi, digits)}]" if not math.isnan(r.lo) else ""
    return f"{number(r.value, digits)}{interval}"


def markdown(outcomes: list[ClaimResult], profile: str, notes: list[str], numerics: str | None = None) -> str:
    """claims.md; ``numerics``: the line naming the numerics of the runs (``queries.numerics_line``)."""
    meaning = profiles.claims(profile)
    pipeline = meaning == "pipeline_check"
    label = "" if meaning != "at_budget" else f" ({profile} profile)"
    lines = [f"# Claims check: profile {profile}", ""]
    if pipeline:
        lines += [
            (
                f"**The {profile} profile is a pipeline check: its budget is far too short for the paper's "
                f"claims, so every verdict is '{PIPELINE_CHECK}'. The values show that each claim is "
                "computed end to end, not whether it holds.**"
            ),
            "",
        ]
    elif meaning == "at_budget":
        lines += [
            (
                f"**These are {profile}-profile results, a shorter budget than the paper's: a verdict says "
                "whether the claim holds at this budget, not whether the paper's result is reproduced.**"
            ),
            "",
        ]
    lines += [
        (
            "Each criterion and each precondition was written in `mask/reports/claims.py` before looking at any "
            f"data. Interval: {INTERVAL_METHOD}, 95%, whose coverage holds at the seed counts used (a "
            "percentile bootstrap over 3 seeds would cover only about 75%). The verdict is a predicate on that "
            f"interval. Inconclusive when the interval straddles the boundary, a series is missing or has fewer "
            f"than {MIN_SEEDS} seeds, or the claim presupposes learning and the compared series have not left "
            "the untrained level (precondition; levels in `mask/reports/reference.py`). Definitions of final / "
            "averaged over training / late-training: `tables.md`."
        ),
        "",
        *([numerics, ""] if numerics else []),
        "| # | claim | paper | reproduced quantity | value [95% CI] | seeds | criterion | precondition | verdict |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for i, r in enumerate(outcomes, 1):
        verdict = f"**{r.verdict}**{label}" + (f": {r.reason}" if r.reason else "")
        seeds = "/".join(str(n) for n in r.n_seeds)
        lines.append(
            f"| {i} | {r.claim.text} (`{r.claim.id}`) | {r.claim.paper} | {r.claim.quantity} | "
            f"{_value_text(r)} | {seeds} | {r.claim.criterion} | {_precondition_text(r)} | {verdict} |"
        )
    kinds = (PIPELINE_CHECK,) if pipeline else (REPRODUCED, NOT_REPRODUCED, INCONCLUSIVE)
    counts = {v: sum(r.verdict == v for r in outcomes) for v in kinds}
    lines += ["", "Summary: " + ", ".join(f"{n} {v}" for v, n in counts.items()) + "."]
    if notes:
        lines += ["", "## Data", "", *(f"- {n}" for n in notes)]
    return "\n".join(lines) + "\n"


def write(
    outcomes: list[ClaimResult], profile: str, notes: list[str], out_dir: Path, numerics: str | None = None
) -> list[Path]:
    """claims.md (for people) and claims.json (for scripts and CI)."""
    md, js = out_dir / "claims.md", out_dir / "claims.json"
    md.write_text(markdown(outcomes, profile, notes, numerics))
    js.write_text(
        json.dumps(
            [
                {
                    "id": r.claim.id,
                    "claim": r.claim.text,
                    "paper": r.claim.paper,
                    "quantity": r.claim.quantity,
                    "criterion": str(r.claim.criterion),
                    "profile": profile,
                    "value": _finite(r.value),
                    "ci_lo": _finite(r.lo),
                    "ci_hi": _finite(r.hi),
                    "interval": INTERVAL_METHOD,
                    "n_seeds": list(r.n_seeds),
                    "verdict": r.verdict,
                    "reason": r.reason,
                    "precondition": None if r.claim.precondition is None else str(r.claim.precondition),
                    "precondition_value": _finite(r.precondition_value),
                    "precondition_met": r.precondition_met,
                }
                for r in outcomes
            ],
            indent=2,
        )
    )
    return [md, js]


def _finite(x: float) -> float | None:
    return None if math.isnan(x) else x
