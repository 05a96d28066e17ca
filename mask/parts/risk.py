"""Distortion risk measures in two equivalent forms: weights on quantile fractions and inverse-distortion quadrature.

Spec: docs/ALGORITHMS.md §2.2 (RiskQ ``utils/risk.py``, xmu-rl-3dv/RiskQ) and §4 (IQN distortions,
Dabney et al. 2018). A distortion risk measure is rho(Z) = int_0^1 F_Z^{-1}(tau) dg(tau) with g: [0,1] -> [0,1]
increasing. Two ways to evaluate it from quantiles:

* weighting form (RiskQ): rho ~= sum_k w(tau_k) * dtau_k * theta_k with w = g' -- used for fixed fractions (QR head);
* quadrature form (IQN): rho = int_0^1 F^{-1}(g^{-1}(u)) du ~= mean_k theta(g^{-1}(u_k)) -- used for the IQN head.

Sign convention (RiskQ's weighting form, stated once for the whole code base): g is the distortion of the CDF
weights, so **Wang eta = +0.75 is risk-averse** (w(tau) = exp(-eta x - eta^2/2), x = Phi^{-1}(tau), large at low
tau). In IQN-paper notation (beta = g^{-1} applied to sampled fractions) this is Wang(-0.75). CVaR(alpha) is the
lower-tail mean (1/alpha) int_0^alpha F^{-1}; CPW(eta) is Tversky-Kahneman's weighting g(tau) = tau^eta /
(tau^eta + (1-tau)^eta)^(1/eta).

Deviations from RiskQ-as-released, all deliberate:
* Wang weights are computed as exp(-eta x - eta^2/2) instead of phi(x + eta) / (phi(x) + 1e-8) (equal up to the
  1e-8 guard); fractions are clamped to [1e-6, 1 - 1e-6] instead of [0, 1] so Phi^{-1} stays finite.
* RiskQ's "var" measure and its negative-parameter mirror for CVaR/CPW are not offered; a negative Wang eta is
  simply the risk-seeking Wang measure (it equals RiskQ's mirror w(1 - tau; |eta|)).
* The weights are clamped to [0, 5] exactly as released. For CVaR with alpha < 0.2 this caps 1/alpha at 5, which
  rescales the value (argmax unchanged) -- ``value_fixed`` then is not the exact CVaR. ``quadrature`` is unclamped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import torch

# The risk-measure slot: config value -> what ``risk_param`` means for it (one line per measure; the measure
# itself is ``_distortion`` / ``_quadrature`` below, and ``RiskMeasure`` validates the parameter).
RISKS: dict[str, str] = {
    "neutral": "the mean (risk_param unused)",
    "cvar": "CVaR, the mean of the lower alpha tail: risk_param = alpha in (0, 1]",
    "wang": "Wang: risk_param = eta (> 0 risk-averse)",
    "cpw": "CPW: risk_param = eta >= 0.28",
}
KINDS = tuple(RISKS)
WEIGHT_CLAMP = 5.0  # RiskQ's clamp of g' (utils/risk.py)
CPW_MIN_ETA = 0.28  # CPW's g is increasing only for eta above ~0.279 (Ingersoll 2008)
_TAU_EPS = 1e-6


@dataclass(frozen=True)
class RiskMeasure:
    """A validated distortion risk measure. ``param``: CVaR alpha in (0, 1]; Wang eta (real); CPW eta >= 0.28."""

    kind: str
    param: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"unknown risk measure {self.kind!r}; registered: {', '.join(KINDS)}")
        p = self.param
        if not isinstance(p, (int, float)) or isinstance(p, bool) or not math.isfinite(p):
            raise ValueError(f"risk parameter for {self.kind!r} must be a finite number, got {p!r}")
        if self.kind == "cvar" and not 0.0 < p <= 1.0:
            raise ValueError(f"CVaR alpha must be in (0, 1], got {p}")
        if self.kind == "cpw" and p < CPW_MIN_ETA:
            raise ValueError(f"CPW eta must be >= {CPW_MIN_ETA} (g is not monotone below ~0.279), got {p}")
        object.__setattr__(self, "param", float(p))

    @property
    def is_neutral(self) -> bool:
        return (
            self.kind == "neutral"
            or (self.kind == "cvar" and self.param == 1.0)
            or (self.kind == "wang" and self.param == 0.0)
            or (self.kind == "cpw" and self.param == 1.0)
        )

    def distortion(self, taus: torch.Tensor) -> torch.Tensor:
        """g(tau), computed in float64 and returned in the dtype of ``taus``."""
        t = taus.double().clamp(_TAU_EPS, 1.0 - _TAU_EPS)
        return _distortion(self.kind, self.param, t).to(taus.dtype)

    def weights(self, taus: torch.Tensor) -> torch.Tensor:
        """w(tau) = g'(tau) clamped to [0, 5] (RiskQ weighting form); no gradient."""
        t = taus.detach().double().clamp(_TAU_EPS, 1.0 - _TAU_EPS)
        eta = self.param
        if self.kind == "neutral":
            w = torch.ones_like(t)
        elif self.kind == "cvar":
            w = (t < eta).double() / eta
        elif self.kind == "wang":
            x = torch.special.ndtri(t)
            w = torch.exp(-eta * x - 0.5 * eta * eta)
        else:  # cpw: g' = g * (eta / tau - (tau^(eta-1) - (1-tau)^(eta-1)) / (tau^eta + (1-tau)^eta))
            d = t**eta + (1 - t) ** eta
            w = _distortion("cpw", eta, t) * (eta / t - (t ** (eta - 1) - (1 - t) ** (eta - 1)) / d)
        return w.clamp(0.0, WEIGHT_CLAMP).to(taus.dtype)

    def quadrature(self, n: int) -> torch.Tensor:
        """Fractions g^{-1}((k + 0.5) / n), k = 0..n-1 [n] float32: rho(Z) ~= mean_k Z(tau_k) (IQN form)."""
        if n < 1:
            raise ValueError(f"quadrature needs n >= 1 points, got {n}")
        return _quadrature(self.kind, self.param, n).clone()

    def value_fixed(self, quantiles: torch.Tensor, taus: torch.Tensor) -> torch.Tensor:
        """rho from quantiles [..., Nq] at fixed equal-width fractions taus [Nq]: sum_k w(tau_k) / Nq * theta_k."""
        if quantiles.shape[-1] != taus.shape[-1]:
            raise ValueError(f"{quantiles.shape[-1]} quantiles but {taus.shape[-1]} fractions")
        return (quantiles * self.weights(taus).to(quantiles.dtype)).mean(-1)


def make_risk(kind: str, param: float | None = None) -> RiskMeasure:
    """Build a RiskMeasure; ``param`` may be omitted only for "neutral"."""
    kind = kind.strip().lower()
    if param is None:
        if kind != "neutral":
            raise ValueError(f"risk measure {kind!r} needs a parameter (CVaR alpha, Wang/CPW eta)")
        param = 0.0
    return RiskMeasure(kind, param)


def _distortion(kind: str, eta: float, t: torch.Tensor) -> torch.Tensor:
    if kind == "neutral":
        return t
    if kind == "cvar":
        return (t / eta).clamp(max=1.0)
    if kind == "wang":
        return torch.special.ndtr(torch.special.ndtri(t) + eta)
    return t**eta / (t**eta + (1 - t) ** eta) ** (1.0 / eta)


@lru_cache(maxsize=256)
def _quadrature(kind: str, eta: float, n: int) -> torch.Tensor:
    u = (torch.arange(n, dtype=torch.float64) + 0.5) / n
    if kind == "neutral":
        taus = u
    elif kind == "cvar":
        taus = eta * u
    elif kind == "wang":
        taus = torch.special.ndtr(torch.special.ndtri(u) - eta)
    else:  # cpw: vectorised bisection of the increasing g on [0, 1]
        lo, hi = torch.zeros_like(u), torch.ones_like(u)
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            below = _distortion("cpw", eta, mid) < u
            lo, hi = torch.where(below, mid, lo), torch.where(below, hi, mid)
        taus = 0.5 * (lo + hi)
    return taus.float()
