"""Mixers: shapes, monotonicity dQ_tot/dq_i >= 0, and MASK's CVaR decomposition (spec §1.2, §2.3-2.4, §6)."""

import itertools

import pytest
import torch

from mask.parts.heads import IQNHead, QRHead
from mask.parts.mixers import MaskMixer, QMixer, RiskQMixer
from mask.parts.risk import make_risk

torch.set_num_threads(1)
B, T, N, NQ, DS = 3, 4, 3, 8, 7


def mixers() -> dict[str, torch.nn.Module]:
    return {
        "qmix": QMixer(N, DS),
        "riskq": RiskQMixer(N, DS, agent_own_state_size=2),
        "mask": MaskMixer(N, DS),
        "mask_tau": MaskMixer(N, DS, tau_conditioned=True),
    }


@pytest.mark.parametrize("name", ["qmix", "riskq", "mask", "mask_tau"])
def test_shapes_and_monotonicity(name: str) -> None:
    torch.manual_seed(0)
    mixer = mixers()[name]
    for _ in range(3):
        q = (3 * torch.randn(B, T, N, NQ)).requires_grad_(True)
        state, taus = torch.randn(B, T, DS), torch.rand(B, T, NQ)
        out = mixer(q, state, taus)
        assert out.shape == (B, T, NQ)
        for k in range(NQ):
            (grad,) = torch.autograd.grad(out[..., k].sum(), q, retain_graph=True)
            assert (grad >= 0).all()
            others = torch.ones(NQ, dtype=torch.bool)
            others[k] = False
            assert (grad[..., others] == 0).all()  # column k mixes quantile k only


def test_time_shared_taus_broadcast_in_tau_conditioned_mixer() -> None:
    mixer = MaskMixer(N, DS, tau_conditioned=True)
    q, state, taus = torch.randn(B, T, N, NQ), torch.randn(B, T, DS), torch.rand(B, 1, NQ)
    assert torch.allclose(mixer(q, state, taus), mixer(q, state, taus.expand(B, T, NQ)))
    with pytest.raises(ValueError, match="taus"):
        mixer(q, state)


def test_riskq_mixer_weights_are_state_only_and_sum_like_attention() -> None:
    mixer = RiskQMixer(N, DS)
    state = torch.randn(B, T, DS)
    q = torch.ones(B, T, N, NQ)
    out = mixer(q, state)  # sum_i lambda_i = 1, so theta_tot = |w(s)| + c(s) for every quantile
    assert torch.allclose(out, (mixer.head(state).abs() + mixer.bias(state)).expand(B, T, NQ), atol=1e-6)


@pytest.mark.parametrize("head_kind", ["iqn", "qr"])
def test_per_agent_cvar_argmax_is_joint_cvar_argmax(head_kind: str) -> None:
    torch.manual_seed(1)
    n_actions, hidden = 4, 16
    risk = make_risk("cvar", 0.25)
    mixer = MaskMixer(N, DS)
    head = IQNHead(hidden, n_actions) if head_kind == "iqn" else QRHead(hidden, n_actions, n_quantiles=NQ)
    for _ in range(10):
        h, state = torch.randn(N, hidden), torch.randn(1, 1, DS)
        taus = risk.quadrature(32) if head_kind == "iqn" else head.taus
        with torch.no_grad():
            z = head(h, taus)  # [N, A, Nq]
            per_agent = head.risk_value(h, risk).argmax(-1)
            best, best_value = None, -float("inf")
            for joint in itertools.product(range(n_actions), repeat=N):
                q = z[torch.arange(N), torch.tensor(joint)]  # [N, Nq]
                theta_tot = mixer(q[None, None], state)[0, 0]
                value = theta_tot.mean() if head_kind == "iqn" else risk.value_fixed(theta_tot, taus)
                if value > best_value:
                    best, best_value = joint, value
        assert tuple(per_agent.tolist()) == best
