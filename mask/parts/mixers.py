"""Monotonic mixers: per-agent values/quantiles q [B, T, N, Nq] + state [B, T, d_s] (+ taus) -> [B, T, Nq].

Spec: docs/ALGORITHMS.md §1.2 (QMIX, oxwhirl/pymarl ``qmix.py``), §2.4 (RiskQ ``riskq_mixer.py``,
xmu-rl-3dv/RiskQ, type "weighted"), §2.3 and §6 (why MASK's weights are tau-independent by default).
Every mixer applies the same mixing to each quantile column k (a scalar Q is the case Nq = 1); all have
dQ_tot / dq_i >= 0.

The slot's registry is ``MIXERS`` (name -> class) at the end of the module; ``make_mixer`` builds one from a run
config. Each class declares ``accepts_heads``, the per-agent heads it can mix (``mask.config`` checks it), and
``from_config``, its constructor from a run config.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import nn

from mask.parts import lookup
from mask.parts.encoder import mlp

if TYPE_CHECKING:
    from mask.config import RunConfig


class QMixer(nn.Module):
    """QMIX hypernetwork mixer (2-layer hypernets, abs weights, ELU, V(s) bias), applied per quantile column."""

    accepts_heads = ("q",)
    accepts_reason = "it is non-linear per quantile column, so it mixes scalar values only"

    @classmethod
    def from_config(cls, cfg: RunConfig, n_agents: int, state_dim: int) -> QMixer:
        return cls(n_agents, state_dim, cfg.mixing_embed_dim, cfg.hypernet_embed)

    def __init__(self, n_agents: int, state_dim: int, embed_dim: int = 32, hypernet_embed: int = 64) -> None:
        super().__init__()
        self.n_agents, self.embed_dim = n_agents, embed_dim
        self.hyper_w1 = mlp(state_dim, hypernet_embed, n_agents * embed_dim)
        self.hyper_b1 = nn.Linear(state_dim, embed_dim)
        self.hyper_w2 = mlp(state_dim, hypernet_embed, embed_dim)
        self.value = mlp(state_dim, embed_dim, 1)

    def forward(self, q: torch.Tensor, state: torch.Tensor, taus: torch.Tensor | None = None) -> torch.Tensor:
        w1 = self.hyper_w1(state).abs().unflatten(-1, (self.n_agents, self.embed_dim))  # [B, T, N, E]
        hidden = F.elu(q.transpose(-1, -2) @ w1 + self.hyper_b1(state).unsqueeze(-2))  # [B, T, Nq, E]
        w2 = self.hyper_w2(state).abs().unsqueeze(-1)  # [B, T, E, 1]
        return (hidden @ w2).squeeze(-1) + self.value(state)


class RiskQMixer(nn.Module):
    """RiskQ "weighted" mixer: theta_tot(tau_k) = w(s) * sum_i lambda_i(s) theta_i(tau_k) + c(s).

    lambda = softmax_i(q(s) . key(u_i) / sqrt(16)) with q(s) = Linear(d_s, 32)-ReLU-Linear(32, 16) and
    key = Linear(u_dim, 16); u_i = the first ``agent_own_state_size`` * N state entries reshaped per agent (as
    released, RiskQ.yaml's ``agent_own_state_size: True`` makes u_i one scalar, hence the default 1);
    w(s) = |Linear(d_s, 32)-ReLU-Linear(32, 1)|, c(s) = Linear(d_s, 16)-ReLU-Linear(16, 1). One attention head.
    """

    accepts_heads = ("qr", "iqn")
    accepts_reason = "it mixes quantiles"

    @classmethod
    def from_config(cls, cfg: RunConfig, n_agents: int, state_dim: int) -> RiskQMixer:
        return cls(n_agents, state_dim)

    def __init__(
        self,
        n_agents: int,
        state_dim: int,
        agent_own_state_size: int = 1,
        query_hidden: int = 32,
        key_dim: int = 16,
        head_hidden: int = 32,
        bias_hidden: int = 16,
    ) -> None:
        super().__init__()
        if agent_own_state_size * n_agents > state_dim:
            raise ValueError(
                f"agent_own_state_size {agent_own_state_size} x {n_agents} agents exceeds the "
                f"state size {state_dim}"
            )
        self.n_agents, self.u_dim = n_agents, agent_own_state_size
        self.query = mlp(state_dim, query_hidden, key_dim)
        self.key = nn.Linear(agent_own_state_size, key_dim)
        self.scale = 1.0 / math.sqrt(key_dim)
        self.head = mlp(state_dim, head_hidden, 1)
        self.bias = mlp(state_dim, bias_hidden, 1)

    def forward(self, q: torch.Tensor, state: torch.Tensor, taus: torch.Tensor | None = None) -> torch.Tensor:
        u = state[..., : self.n_agents * self.u_dim].unflatten(-1, (self.n_agents, self.u_dim))
        logits = (self.key(u) @ self.query(state).unsqueeze(-1)).squeeze(-1) * self.scale  # [B, T, N]
        lam = torch.softmax(logits, dim=-1)
        mixed = (lam.unsqueeze(-1) * q).sum(-2)  # [B, T, Nq]
        return self.head(state).abs() * mixed + self.bias(state)


class MaskMixer(nn.Module):
    """MASK's monotonic distributional mixer theta_tot(tau) = sum_i k_i theta_i(tau) + c(s), k_i >= 0.

    k(s) = |Linear(d_s, 64)-ReLU-Linear(64, N)|, c(s) = Linear(d_s, 64)-ReLU-Linear(64, 1).

    Default: tau-independent weights k_i(s). Then for any distortion risk measure rho (linear in the quantile
    function at a shared tau set), rho(Z_tot) = sum_i k_i(s) rho(Z_i) + const(s), so each agent's greedy argmax of
    its own CVaR is the joint CVaR argmax (the risk-sensitive IGM the decentralised policy relies on), and
    theta_tot stays monotone in tau. The paper writes k_i(tau, s, omega); with ``tau_conditioned=True``
    k_i(tau, s) = |hyper([s, phi(tau)])| with the IQN cosine embedding phi -- more expressive, but only
    per-quantile monotonicity survives and the CVaR decomposition (hence decentralised argmax consistency) is
    lost, so it is an option, not the default. Deviation from the paper's equation: the state bias c(s)
    (tau-independent, as in RiskQ / QMIX's V(s)) is added.
    """

    accepts_heads = ("qr", "iqn")
    accepts_reason = "it mixes quantiles"

    @classmethod
    def from_config(cls, cfg: RunConfig, n_agents: int, state_dim: int) -> MaskMixer:
        return cls(n_agents, state_dim, cfg.hypernet_embed, tau_conditioned=cfg.mixer_tau_conditioned)

    def __init__(
        self,
        n_agents: int,
        state_dim: int,
        hypernet_embed: int = 64,
        tau_conditioned: bool = False,
        n_cos: int = 64,
        tau_embed: int = 64,
    ) -> None:
        super().__init__()
        self.tau_conditioned = tau_conditioned
        if tau_conditioned:
            self.register_buffer("freqs", math.pi * torch.arange(n_cos, dtype=torch.float32))
            self.tau_phi = nn.Sequential(nn.Linear(n_cos, tau_embed), nn.ReLU())
            self.hyper_k = mlp(state_dim + tau_embed, hypernet_embed, n_agents)
        else:
            self.hyper_k = mlp(state_dim, hypernet_embed, n_agents)
        self.bias = mlp(state_dim, hypernet_embed, 1)

    def agent_weights(self, state: torch.Tensor, taus: torch.Tensor | None = None) -> torch.Tensor:
        """k >= 0: [B, T, N] (default) or [B, T, Nq, N] (tau-conditioned)."""
        if not self.tau_conditioned:
            return self.hyper_k(state).abs()
        if taus is None:
            raise ValueError("a tau-conditioned MaskMixer needs the quantile fractions taus [B, T, Nq]")
        phi = self.tau_phi(torch.cos(taus.unsqueeze(-1) * self.freqs))  # [B, T or 1, Nq, E]
        phi = phi.expand(*state.shape[:-1], *phi.shape[-2:])
        s = state.unsqueeze(-2).expand(*phi.shape[:-1], state.shape[-1])
        return self.hyper_k(torch.cat([s, phi], dim=-1)).abs()

    def forward(self, q: torch.Tensor, state: torch.Tensor, taus: torch.Tensor | None = None) -> torch.Tensor:
        k = self.agent_weights(state, taus)
        mixed = (k * q.transpose(-1, -2)).sum(-1) if self.tau_conditioned else (k.unsqueeze(-1) * q).sum(-2)
        return mixed + self.bias(state)


# The mixer slot: config value -> class. Adding a mixer = its class (with ``accepts_heads`` and ``from_config``)
# + one line here + its tests (docs/ARCHITECTURE.md, "Adding a part").
MIXERS: dict[str, type[nn.Module]] = {"qmix": QMixer, "riskq": RiskQMixer, "mask": MaskMixer}


def make_mixer(cfg: RunConfig, n_agents: int, state_dim: int) -> nn.Module:
    """The mixer ``cfg.mixer`` names; an unknown name is an error."""
    return lookup(MIXERS, "mixer", cfg.mixer).from_config(cfg, n_agents, state_dim)
