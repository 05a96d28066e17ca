"""Risk measures against closed forms and numeric integration (spec §2.2, §4)."""

import math

import pytest
import torch

from mask.parts.risk import RiskMeasure, make_risk

torch.set_num_threads(1)
NORMAL = torch.distributions.Normal(0.0, 1.0)


def midpoints(n: int) -> torch.Tensor:
    return (torch.arange(n, dtype=torch.float64) + 0.5) / n


@pytest.mark.parametrize("alpha", [0.25, 0.5, 1.0])
def test_cvar_of_uniform_quantile_function_is_half_alpha(alpha: float) -> None:
    risk = make_risk("cvar", alpha)
    taus = risk.quadrature(32)
    assert torch.allclose(taus.mean(), torch.tensor(alpha / 2))  # theta(tau) = tau
    fixed = midpoints(32).float()
    assert risk.value_fixed(fixed, fixed).item() == pytest.approx(alpha / 2, abs=1e-6)


def test_cvar_of_normal_matches_closed_form() -> None:
    alpha = 0.1
    exact = -math.exp(-0.5 * NORMAL.icdf(torch.tensor(alpha)).item() ** 2) / math.sqrt(2 * math.pi) / alpha
    taus = make_risk("cvar", alpha).quadrature(2000).double()
    assert NORMAL.icdf(taus).mean().item() == pytest.approx(exact, abs=1e-3)


def test_wang_matches_numeric_integration_and_is_risk_averse() -> None:
    # Z ~ N(mu, sigma): Wang(eta) in the weighting convention has the closed form mu - eta * sigma.
    mu, sigma, eta = 1.0, 2.0, 0.75
    risk = make_risk("wang", eta)

    def quantile(t):
        return mu + sigma * NORMAL.icdf(t.double())

    assert quantile(risk.quadrature(4000)).mean().item() == pytest.approx(mu - eta * sigma, abs=2e-3)
    edges = torch.linspace(0, 1, 200001, dtype=torch.float64)
    dg = risk.distortion(edges[1:]) - risk.distortion(edges[:-1])  # int F^{-1}(tau) dg(tau), midpoint rule
    numeric = (quantile(0.5 * (edges[1:] + edges[:-1])) * dg).sum().item()
    assert numeric == pytest.approx(mu - eta * sigma, abs=5e-3)
    # the released [0, 5] clamp of g' drops part of the extreme lower tail: less averse than the exact value
    clamped = (risk.weights(midpoints(20000).float()).double() * quantile(midpoints(20000))).mean().item()
    assert mu - eta * sigma < clamped < mu - eta * sigma + 0.1


def test_weights_are_derivative_of_distortion_and_clamped() -> None:
    t = torch.linspace(0.05, 0.95, 19, dtype=torch.float64)
    for risk in [make_risk("wang", 0.75), make_risk("cpw", 0.71), make_risk("neutral")]:
        h = 1e-5
        numeric = (risk.distortion(t + h) - risk.distortion(t - h)) / (2 * h)
        assert torch.allclose(risk.weights(t), numeric.clamp(0, 5), atol=1e-4), risk
    w = make_risk("cvar", 0.1).weights(torch.tensor([0.05, 0.1, 0.5]))
    assert w.tolist() == [5.0, 0.0, 0.0]  # 1/alpha = 10 clamped to 5, strict tau < alpha


def test_quadrature_inverts_distortion() -> None:
    for risk in [
        make_risk("wang", 0.75),
        make_risk("wang", -0.5),
        make_risk("cpw", 0.71),
        make_risk("cvar", 0.3),
    ]:
        taus = risk.quadrature(16).double()
        assert torch.allclose(risk.distortion(taus), midpoints(16), atol=1e-5), risk
        assert torch.all(taus[1:] > taus[:-1])


def test_wang_sign_convention_is_riskq() -> None:
    averse, seeking = make_risk("wang", 0.75), make_risk("wang", -0.75)
    assert averse.quadrature(32).mean() < 0.5 < seeking.quadrature(32).mean()


@pytest.mark.parametrize(
    "kind,param,match",
    [
        ("cvar", 0.0, "alpha"),
        ("cvar", 1.5, "alpha"),
        ("cvar", None, "needs a parameter"),
        ("cpw", 0.1, "CPW eta"),
        ("var", 0.5, "unknown risk"),
        ("wang", float("nan"), "finite"),
    ],
)
def test_validation_names_the_problem(kind: str, param: float | None, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make_risk(kind, param)


def test_frozen_and_neutral_flags() -> None:
    risk = RiskMeasure("cvar", 1)
    assert risk.is_neutral and isinstance(risk.param, float)
    with pytest.raises(AttributeError):
        risk.param = 0.5  # type: ignore[misc]
    assert not make_risk("wang", 0.75).is_neutral
