"""Heads: shapes, fixed fractions, IQN gathered-action path, tau broadcasting and risk values (spec §2.1, §4)."""

import math

import pytest
import torch

from mask.parts.heads import IQNHead, QRHead, ScalarHead
from mask.parts.risk import make_risk

torch.set_num_threads(1)
B, T, N, H, A = 2, 3, 4, 8, 5


def test_scalar_head() -> None:
    head = ScalarHead(H, A)
    h = torch.randn(B, T, N, H)
    assert head(h).shape == (B, T, N, A, 1) and head.train_taus((B, T), 1, None) is None
    assert torch.equal(head.risk_value(h, make_risk("neutral")), head.fc(h))
    with pytest.raises(ValueError, match="distributional head"):
        head.risk_value(h, make_risk("cvar", 0.5))


def test_qr_head_layout_sort_and_fractions() -> None:
    head = QRHead(H, A, n_quantiles=4)
    h = torch.randn(B, T, N, H)
    z = head(h)
    assert z.shape == (B, T, N, A, 4) and (z[..., 1:] >= z[..., :-1]).all()
    raw = QRHead(H, A, n_quantiles=4, sort=False)
    raw.load_state_dict(head.state_dict())
    assert torch.allclose(raw(h), head.fc(h).reshape(B, T, N, A, 4))  # action-major
    assert head.taus.tolist() == [0.125, 0.375, 0.625, 0.875]
    assert head.train_taus((B, T), 4, None).shape == (B, T, 4)
    with pytest.raises(ValueError, match="fixed fractions"):
        head.train_taus((B, T), 8, None)
    actions = torch.randint(0, A, (B, T, N))
    # equal up to float rounding: forward_actions computes the chosen action's outputs by their own GEMM
    assert torch.allclose(
        head.forward_actions(h, None, actions),
        z.gather(-2, actions[..., None, None].expand(B, T, N, 1, 4)).squeeze(-2),
        rtol=1e-6,
        atol=1e-6,
    )
    risk = make_risk("cvar", 0.5)
    assert torch.allclose(head.risk_value(h, risk), z[..., :2].mean(-1))  # weights 2 on taus < .5


def test_iqn_head_matches_the_definition() -> None:
    torch.manual_seed(0)
    head = IQNHead(H, A, n_cos=6)
    h, taus = torch.randn(B, T, N, H), torch.rand(B, T, 3)
    z = head(h, taus)
    assert z.shape == (B, T, N, A, 3)
    b, t, i, a, k = 1, 2, 3, 4, 1
    cos = torch.cos(math.pi * torch.arange(6) * taus[b, t, k])
    phi = torch.relu(head.phi(cos))
    assert torch.allclose(z[b, t, i, a, k], head.fc2(h[b, t, i] * phi)[a], atol=1e-6)


def test_iqn_forward_actions_equals_gathered_forward_and_gradients() -> None:
    torch.manual_seed(1)
    head = IQNHead(H, A)
    h = torch.randn(B, T, N, H, requires_grad=True)
    taus = head.train_taus((B, T), 7, torch.Generator().manual_seed(0))
    actions = torch.randint(0, A, (B, T, N))
    fast = head.forward_actions(h, taus, actions)
    slow = head(h, taus).gather(-2, actions[..., None, None].expand(B, T, N, 1, 7)).squeeze(-2)
    assert torch.allclose(fast, slow, atol=1e-6)
    g_fast = torch.autograd.grad(fast.pow(2).sum(), [h, *head.parameters()])
    g_slow = torch.autograd.grad(slow.pow(2).sum(), [h, *head.parameters()])
    assert all(torch.allclose(x, y, atol=1e-5) for x, y in zip(g_fast, g_slow))


@pytest.mark.parametrize("shape", [(B, 1), (1, 1), ()])
def test_iqn_broadcast_taus_equal_expanded_taus(shape: tuple[int, ...]) -> None:
    head = IQNHead(H, A)
    h, actions = torch.randn(B, T, N, H), torch.randint(0, A, (B, T, N))
    taus = torch.rand(*shape, 6)
    full = taus.expand(B, T, 6)
    assert torch.allclose(head(h, taus), head(h, full), atol=1e-6)
    assert torch.allclose(
        head.forward_actions(h, taus, actions), head.forward_actions(h, full, actions), atol=1e-6
    )


def test_iqn_train_taus_and_risk_value() -> None:
    head = IQNHead(H, A, n_approx=16)
    a = head.train_taus((B, T), 5, torch.Generator().manual_seed(3))
    b = head.train_taus((B, T), 5, torch.Generator().manual_seed(3))
    assert a.shape == (B, T, 5) and torch.equal(a, b) and ((a >= 0) & (a < 1)).all()
    h, risk = torch.randn(B, T, N, H), make_risk("wang", 0.75)
    value = head.risk_value(h, risk)
    assert value.shape == (B, T, N, A)
    assert torch.allclose(value, head(h, risk.quadrature(16)).mean(-1))
    assert torch.allclose(head.risk_value(h, risk, n_approx=4), head(h, risk.quadrature(4)).mean(-1))
