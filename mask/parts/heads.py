"""Per-agent output heads: GRU hidden h [..., N, H] (+ quantile fractions) -> quantiles [..., N, A, Nq].

Spec: docs/ALGORITHMS.md §1.1 (QMIX fc2, oxwhirl/pymarl ``rnn_agent.py``), §2.1 (RiskQ
``riskq_agent_qrdqn.py`` "qrdqn_rnn" and ``iqn_rnn_agent.py``, xmu-rl-3dv/RiskQ) and §4 (IQN, google/dopamine).
All three heads share one interface so the learner never branches on the head type:

* ``head(h, taus)`` -> [..., N, A, Nq]; ``head.forward_actions(h, taus, actions [..., N])`` -> [..., N, Nq];
* ``head.train_taus(batch_shape, n, generator)`` -> fractions [*batch_shape, n] (None for the scalar head);
* ``head.risk_value(h, risk)`` -> [..., N, A], the value the agents act greedily on.

Quantile fractions are shared by all agents of a sample (no agent axis, spec §4): theta_tot(tau_k) = sum_i k_i
theta_i(tau_k) needs every agent evaluated at the same tau_k.

The slot's registry is ``HEADS`` (name -> class) at the end of the module; ``make_head`` builds one from a run
config. Each class declares ``distributional`` (whether a risk measure other than the mean means anything for it;
``mask.config`` checks it) and ``from_config``.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import nn

from mask.parts import lookup
from mask.parts.risk import RiskMeasure

if TYPE_CHECKING:
    from mask.config import RunConfig


class ScalarHead(nn.Module):
    """QMIX/MASIA fc2: Linear(H, A), returned as one "quantile" (Nq = 1). Only the neutral risk is meaningful."""

    n_quantiles = 1
    distributional = False

    @classmethod
    def from_config(cls, cfg: RunConfig, n_actions: int) -> ScalarHead:
        return cls(cfg.hidden_dim, n_actions)

    def __init__(self, hidden_dim: int, n_actions: int) -> None:
        super().__init__()
        self.n_actions = n_actions
        self.fc = nn.Linear(hidden_dim, n_actions)

    def forward(self, h: torch.Tensor, taus: torch.Tensor | None = None) -> torch.Tensor:
        return self.fc(h).unsqueeze(-1)

    def forward_actions(
        self, h: torch.Tensor, taus: torch.Tensor | None, actions: torch.Tensor
    ) -> torch.Tensor:
        return self(h).gather(-2, actions[..., None, None]).squeeze(-2)

    def train_taus(self, batch_shape: tuple[int, ...], n: int, generator: torch.Generator | None) -> None:
        return None

    def risk_value(self, h: torch.Tensor, risk: RiskMeasure) -> torch.Tensor:
        if not risk.is_neutral:
            raise ValueError(
                f"a scalar Q head has no return distribution; risk measure {risk} needs a "
                "distributional head (QR or IQN)"
            )
        return self.fc(h)


class QRHead(nn.Module):
    """RiskQ "qrdqn_rnn" head: Linear(H, A*Nq) reshaped action-major to [A, Nq] at fixed fractions (2k+1)/(2Nq).

    ``sort=True`` (RiskQ ``sort_quantiles: True``) sorts the Nq outputs ascending so the quantile function is
    monotone. ``taus`` passed to ``forward`` are ignored: the fractions are fixed.
    """

    distributional = True

    @classmethod
    def from_config(cls, cfg: RunConfig, n_actions: int) -> QRHead:
        return cls(cfg.hidden_dim, n_actions, cfg.n_quantiles, sort=cfg.sort_quantiles)

    def __init__(self, hidden_dim: int, n_actions: int, n_quantiles: int = 32, sort: bool = True) -> None:
        super().__init__()
        self.n_actions, self.n_quantiles, self.sort = n_actions, n_quantiles, sort
        self.fc = nn.Linear(hidden_dim, n_actions * n_quantiles)
        self.register_buffer(
            "taus", (2 * torch.arange(n_quantiles, dtype=torch.float32) + 1) / (2 * n_quantiles)
        )

    def forward(self, h: torch.Tensor, taus: torch.Tensor | None = None) -> torch.Tensor:
        z = self.fc(h).unflatten(-1, (self.n_actions, self.n_quantiles))
        return z.sort(dim=-1).values if self.sort else z

    def forward_actions(
        self, h: torch.Tensor, taus: torch.Tensor | None, actions: torch.Tensor
    ) -> torch.Tensor:
        """Quantiles of the given actions: only the chosen action's Nq outputs are computed (rows grouped by
        action, one Linear(H, Nq) per action: 1/A of the full layer's work, forward and backward), then sorted
        (sorting acts per action, so this equals gathering the sorted forward)."""
        hd, nq = h.shape[-1], self.n_quantiles
        rows, acts = h.reshape(-1, hd), actions.reshape(-1)
        order = torch.argsort(acts, stable=True)
        counts = torch.bincount(acts, minlength=self.n_actions).tolist()
        weight = self.fc.weight.view(self.n_actions, nq, hd)
        bias = self.fc.bias.view(self.n_actions, nq)
        chunks = rows.index_select(0, order).split(counts)
        grouped = torch.cat([F.linear(x, weight[a], bias[a]) for a, x in enumerate(chunks) if counts[a]])
        inverse = torch.empty_like(order)
        inverse[order] = torch.arange(order.shape[0], device=order.device)
        z = grouped.index_select(0, inverse).view(*actions.shape, nq)
        return z.sort(dim=-1).values if self.sort else z

    def train_taus(
        self, batch_shape: tuple[int, ...], n: int, generator: torch.Generator | None
    ) -> torch.Tensor:
        if n != self.n_quantiles:
            raise ValueError(f"a QR head has {self.n_quantiles} fixed fractions, {n} were requested")
        return self.taus.expand(*batch_shape, n)

    def risk_value(self, h: torch.Tensor, risk: RiskMeasure) -> torch.Tensor:
        return risk.value_fixed(self(h), self.taus)


class IQNHead(nn.Module):
    """IQN head (RiskQ ``iqn_rnn_agent.py``): Z(tau, a) = fc2(h * phi(tau))_a, phi = ReLU(Linear(n_cos, H)(cos)).

    cos_j(tau) = cos(pi j tau), j = 0..n_cos-1 (IQN paper indexing). ``taus`` are [..., Nq] with the leading
    dims of h without the agent axis (shared across agents), or any shape broadcastable to it: [B, 1, Nq]
    (one tau set per episode, shared over time) or [Nq] (shared by the whole batch, e.g. the risk quadrature).

    Efficiency (CPU): Z[n, a, k] = sum_h (W[a, h] h[n, h]) phi[k, h] + b[a] is evaluated as a matmul
    [..., N*A, H] @ [..., H, Nq], so the [..., N, Nq, H] product h * phi(tau) is never materialised;
    ``forward_actions`` gathers the fc2 rows of the chosen actions first ([..., N, H] @ [..., H, Nq]).
    Broadcast tau dims are folded into the matmul rows: per-step taus [B, T, Nq] cost B*T tiny matmuls and
    B*T*Nq embeddings, per-episode taus [B, 1, Nq] only B (about 6x faster for the head on CPU).
    Deviation from RiskQ: their controller's second agent call (which raises for iqn_rnn) does not exist here.
    """

    distributional = True

    @classmethod
    def from_config(cls, cfg: RunConfig, n_actions: int) -> IQNHead:
        return cls(cfg.hidden_dim, n_actions, n_approx=cfg.n_approx_quantiles)

    def __init__(self, hidden_dim: int, n_actions: int, n_cos: int = 64, n_approx: int = 32) -> None:
        super().__init__()
        self.n_actions, self.n_approx = n_actions, n_approx
        self.register_buffer("freqs", math.pi * torch.arange(n_cos, dtype=torch.float32))
        self.phi = nn.Linear(n_cos, hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, n_actions)

    def embed(self, taus: torch.Tensor) -> torch.Tensor:
        """phi(tau): [..., Nq] -> [..., Nq, H]."""
        return F.relu(self.phi(torch.cos(taus.unsqueeze(-1) * self.freqs)))

    def forward(self, h: torch.Tensor, taus: torch.Tensor) -> torch.Tensor:
        hw = h.unsqueeze(-2) * self.fc2.weight  # [..., N, A, H]
        z = self._contract(hw.flatten(-3, -2), taus)  # [..., N*A, Nq]
        return z.unflatten(-2, h.shape[-2:-1] + (self.n_actions,)) + self.fc2.bias[:, None]

    def forward_actions(self, h: torch.Tensor, taus: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Quantiles of the given actions only: h [..., N, H], taus [..., Nq], actions [..., N] -> [..., N, Nq]."""
        w = F.embedding(actions, self.fc2.weight)  # [..., N, H]
        b = F.embedding(actions, self.fc2.bias[:, None])  # [..., N, 1]
        return self._contract(h * w, taus) + b

    def _contract(self, x: torch.Tensor, taus: torch.Tensor) -> torch.Tensor:
        """x [*L, R, H] @ phi(taus)^T -> [*L, R, Nq], taus broadcastable to [*L, Nq].

        Trailing leading dims along which taus are broadcast (e.g. taus [B, 1, Nq] shared over time, or [Nq]
        shared by all) are folded into the rows, so the product is one GEMM per distinct tau set.
        """
        lead = x.shape[:-2]
        t_lead = (1,) * (len(lead) - taus.dim() + 1) + tuple(taus.shape[:-1])
        j = len(lead)
        while j > 0 and t_lead[j - 1] == 1:
            j -= 1
        phi = self.embed(taus.reshape(*t_lead[:j], taus.shape[-1]))  # [*t_lead[:j], Nq, H]
        rows = x.reshape(*lead[:j], -1, x.shape[-1])  # [*L[:j], prod(L[j:]) * R, H]
        # phi @ rows^T (not rows @ phi^T): the gradient reaching ReLU(phi) is then contiguous, ~3x faster backward
        out = (phi @ rows.transpose(-1, -2)).transpose(-1, -2)
        return out.reshape(*lead, x.shape[-2], taus.shape[-1])

    def train_taus(
        self, batch_shape: tuple[int, ...], n: int, generator: torch.Generator | None
    ) -> torch.Tensor:
        return torch.rand(*batch_shape, n, generator=generator, device=self.freqs.device)

    def risk_value(self, h: torch.Tensor, risk: RiskMeasure, n_approx: int | None = None) -> torch.Tensor:
        """mean_k Z(tau_k) at the risk quadrature; since fc2 is linear this is fc2(h * mean_k phi(tau_k)) exactly,
        one Linear instead of Nq evaluations."""
        taus = risk.quadrature(n_approx or self.n_approx).to(h.device)
        return self.fc2(h * self.embed(taus).mean(-2))


# The head slot: config value -> class (one line per head; docs/ARCHITECTURE.md, "Adding a part").
HEADS: dict[str, type[nn.Module]] = {"q": ScalarHead, "qr": QRHead, "iqn": IQNHead}


def make_head(cfg: RunConfig, n_actions: int) -> nn.Module:
    """The per-agent head ``cfg.head`` names; an unknown name is an error."""
    return lookup(HEADS, "head", cfg.head).from_config(cfg, n_actions)
