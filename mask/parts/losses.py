"""Losses: the quantile Huber loss and the masked MSE (the TD(lambda) targets the learner trains on are
``mask.learner.lambda_returns``; pymarl2's recursion they are tested against is ``tests/reference_targets.py``).

Spec: docs/ALGORITHMS.md §1.3-1.4 (pymarl ``q_learner.py``, hijkzzz/pymarl2
``utils/rl_utils.py`` ``build_td_lambda_targets``), §2.5 (RiskQ ``riskq_learner.py``) and §4 (IQN quantile Huber
loss, google/dopamine). All targets broadcast over an optional trailing quantile axis.
"""

from __future__ import annotations

import torch

QUANTILE_WEIGHTS = ("pred", "target")  # ``quantile_huber_loss(weight_on=...)``: the config's quantile_weight


def quantile_huber_loss(
    pred: torch.Tensor,
    pred_taus: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor,
    kappa: float = 1.0,
    weight_on: str = "pred",
) -> torch.Tensor:
    """Quantile Huber loss: delta_kj = sg(y_j) - theta_k, rho = |tau - 1[delta < 0]| * L_kappa(delta) / kappa,
    summed over predicted k, averaged over target j, masked mean over (B, T).

    pred, pred_taus [B, T, N]; target [B, T, N']; mask [B, T]. ``weight_on="pred"`` is the standard (IQN/QR-DQN)
    weighting by the predicted quantile's fraction tau_k; ``"target"`` reproduces RiskQ-as-released, where the
    fractions broadcast over the target axis (tau_j; needs N = N'), spec §2.5.6.

    Efficiency: the [B, T, N, N'] pairwise terms are built only for the steps with a non-zero mask (the others
    contribute exactly 0), a chunk of steps at a time (temporaries stay in cache), in one pass that also computes
    the gradient with respect to pred (the loss is a sum of per-pair terms), instead of ~10 materialised
    [B, T, N, N'] tensors forward and as many again backward. Gradients flow to ``pred`` only (targets and
    fractions carry none).
    """
    if weight_on == "pred":
        tau = pred_taus.unsqueeze(-1)
    elif weight_on == "target":
        if pred.shape[-1] != target.shape[-1]:
            raise ValueError(
                "weight_on='target' (RiskQ as released) needs as many target as predicted quantiles"
            )
        tau = pred_taus.unsqueeze(-2)
    else:
        raise ValueError(f"weight_on must be 'pred' or 'target', got {weight_on!r}")
    lead = pred.shape[:-1]
    tau = tau.detach().expand(*lead, *tau.shape[-2:])
    return _QuantileHuber.apply(
        pred, tau, target.detach().expand(*lead, target.shape[-1]), mask.float().expand(lead), float(kappa)
    )


_CHUNK_PAIRS = 1 << 17  # pairwise terms per chunk (512 KiB per float32 temporary)


class _QuantileHuber(torch.autograd.Function):
    """L = sum_{b,t} m_bt sum_k mean_j w_kj H(delta_kj) / kappa / sum(m), H(d) = c (d - c / 2), c = clamp(d, +-kappa)
    (= d^2 / 2 for |d| <= kappa, kappa (|d| - kappa / 2) beyond), w = |tau - 1[delta < 0]|;
    dL/dtheta_k = -sum_j w_kj c_kj / (N' kappa) * m_bt / sum(m)."""

    @staticmethod
    def forward(ctx, pred, tau, target, mask, kappa):
        nq, nt = pred.shape[-1], target.shape[-1]
        m = mask.reshape(-1)
        rows = m.nonzero().squeeze(-1)
        p = pred.reshape(-1, nq).index_select(0, rows)
        y = target.reshape(-1, nt).index_select(0, rows)
        tw = tau.reshape(-1, *tau.shape[-2:]).index_select(0, rows)
        per_row, grad_rows = p.new_empty(rows.shape[0]), torch.empty_like(p)
        step = max(1, _CHUNK_PAIRS // (nq * nt))
        for s in range(0, rows.shape[0], step):
            e = s + step
            delta = y[s:e].unsqueeze(-2) - p[s:e].unsqueeze(-1)  # [r, N, N']
            t = tw[s:e]
            w = torch.where(delta < 0, 1 - t, t)
            c = delta.clamp(-kappa, kappa)
            term = torch.add(delta, c, alpha=-0.5).mul_(c).mul_(w)  # w * H(delta)
            torch.sum(term.sum(-1), -1, out=per_row[s:e])
            torch.sum(c.mul_(w), -1, out=grad_rows[s:e])
        weights = m.index_select(0, rows) / m.sum().clamp_min(1.0)
        loss = (per_row * weights).sum() / (nt * kappa)
        grad = pred.new_zeros(m.shape[0], nq)
        grad.index_copy_(0, rows, grad_rows.mul_(weights.unsqueeze(-1)).div_(-(nt * kappa)))
        ctx.save_for_backward(grad)
        ctx.shape = pred.shape
        return loss

    @staticmethod
    def backward(ctx, grad_loss):
        (grad,) = ctx.saved_tensors
        return (grad * grad_loss).view(ctx.shape), None, None, None, None


def masked_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """sum mask * mean_trailing (pred - sg(target))^2 / sum mask; pred, target [B, T, ...], mask [B, T].
    (pymarl / EPyMARL form; pymarl2's extra factor 0.5 is left to the caller.)"""
    err = (pred - target.detach()).pow(2)
    err = err.reshape(*err.shape[:2], -1).mean(-1)
    mask = mask.float()
    return (err * mask).sum() / mask.sum().clamp_min(1.0)
