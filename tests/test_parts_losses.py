"""Targets and losses against plain-Python recursions and hand-computed values (spec §1.4, §2.5, §4)."""

import pytest
import torch
from reference_targets import one_step_targets, td_lambda_targets

from mask.parts.losses import masked_mse, quantile_huber_loss

torch.set_num_threads(1)


def python_td_lambda(r, term, mask, q, gamma, lam):  # the pymarl2 recursion, one episode, scalars
    steps = len(r)
    g = q[steps] * (1 - sum(term))
    out = [0.0] * steps
    for t in reversed(range(steps)):
        g = lam * gamma * g + mask[t] * (r[t] + (1 - lam) * gamma * (1 - term[t]) * q[t + 1])
        out[t] = g
    return out


def episode_batch(gen: torch.Generator, b: int = 4, t: int = 6, nq: int | None = None):
    r = torch.randn(b, t, generator=gen)
    term = torch.zeros(b, t)
    term[0, 3] = 1.0  # episode 0 terminates at step 3, its later steps are padding
    mask = torch.ones(b, t)
    mask[0, 4:] = 0.0
    mask[1, 5:] = 0.0
    shape = (b, t + 1) if nq is None else (b, t + 1, nq)
    return r, term, mask, torch.randn(*shape, generator=gen)


@pytest.mark.parametrize("lam", [0.0, 0.6, 1.0])
def test_td_lambda_matches_python_recursion(lam: float) -> None:
    r, term, mask, q = episode_batch(torch.Generator().manual_seed(0))
    got = td_lambda_targets(r, term, mask, q, 0.99, lam)
    for b in range(4):
        want = python_td_lambda(r[b].tolist(), term[b].tolist(), mask[b].tolist(), q[b].tolist(), 0.99, lam)
        assert got[b].tolist() == pytest.approx(want, abs=1e-5)


def test_td_lambda_broadcasts_over_quantiles_and_lambda_zero_is_one_step() -> None:
    r, term, mask, q = episode_batch(torch.Generator().manual_seed(1), nq=3)
    got = td_lambda_targets(r, term, mask, q, 0.9, 0.6)
    for j in range(3):
        assert torch.allclose(got[..., j], td_lambda_targets(r, term, mask, q[..., j], 0.9, 0.6))
    zero = td_lambda_targets(r, term, mask, q, 0.9, 0.0)
    assert torch.allclose(zero, one_step_targets(r, term, q, 0.9) * mask[..., None], atol=1e-6)


def test_one_step_by_hand() -> None:
    y = one_step_targets(
        torch.tensor([[1.0, 2.0]]), torch.tensor([[0.0, 1.0]]), torch.tensor([[9.0, 3.0, 5.0]]), 0.5
    )
    assert y.tolist() == [[2.5, 2.0]]


def test_quantile_huber_by_hand() -> None:
    pred = torch.tensor([[[0.0, 2.0]]])  # theta_k, k = 0, 1
    taus = torch.tensor([[[0.25, 0.75]]])
    target = torch.tensor([[[1.0, 0.5, 4.0]]])  # y_j
    # delta_kj = y_j - theta_k: k=0: (1, 0.5, 4); k=1: (-1, -1.5, 2); Huber(kappa=1): 0.5 d^2 if |d| <= 1 else |d|-0.5
    # k=0 (tau .25, all delta >= 0): .25 * (0.5 + 0.125 + 3.5) = 1.03125, mean over j -> 0.34375
    # k=1 (tau .75): |.75-1|*0.5 + |.75-1|*1.0 + .75*1.5 = 0.125 + 0.25 + 1.125 = 1.5 -> 0.5
    loss = quantile_huber_loss(pred, taus, target, torch.ones(1, 1))
    assert loss.item() == pytest.approx(0.34375 + 0.5)


def test_quantile_huber_target_weighting_and_mask() -> None:
    pred = torch.tensor([[[0.0, 2.0]], [[5.0, 5.0]]])
    taus = torch.tensor([[[0.25, 0.75]], [[0.5, 0.5]]])
    target = torch.tensor([[[1.0, 0.5]], [[0.0, 0.0]]])
    mask = torch.tensor([[1.0], [0.0]])  # second sample masked out
    # RiskQ-as-released weights delta_kj by tau_j: k=0: (.25*.5 + .75*.125)/2; k=1: (.75*.5 + .25*1.0)/2
    want = (0.25 * 0.5 + 0.75 * 0.125) / 2 + (0.75 * 0.5 + 0.25 * 1.0) / 2
    assert quantile_huber_loss(pred, taus, target, mask, weight_on="target").item() == pytest.approx(want)
    with pytest.raises(ValueError, match="weight_on"):
        quantile_huber_loss(pred, taus, target, mask, weight_on="both")


def test_quantile_huber_minimiser_is_the_quantile() -> None:
    samples = torch.linspace(0, 1, 101).reshape(1, 1, 101)  # target distribution U(0, 1)
    theta = torch.zeros(1, 1, 3, requires_grad=True)
    taus = torch.tensor([[[0.1, 0.5, 0.9]]])
    opt = torch.optim.SGD([theta], lr=0.5)
    for _ in range(300):
        opt.zero_grad()
        quantile_huber_loss(theta, taus, samples, torch.ones(1, 1), kappa=0.01).backward()
        opt.step()
    assert theta.detach().flatten().tolist() == pytest.approx([0.1, 0.5, 0.9], abs=0.03)


def test_masked_mse() -> None:
    pred, target = torch.tensor([[1.0, 2.0], [3.0, 0.0]]), torch.zeros(2, 2)
    assert masked_mse(pred, target, torch.tensor([[1.0, 1.0], [1.0, 0.0]])).item() == pytest.approx(14 / 3)
    assert masked_mse(pred[..., None], target[..., None], torch.ones(2, 2)).item() == pytest.approx(14 / 4)
