"""MASIA's attention aggregator over gated observations (``AttentionEncoder``) and its representation losses
(``ReprModel``).

Spec: docs/ALGORITHMS.md §3.2 (``ObAttnAEEnc``, chenf-ai/MASIA ``ob_attn_ae.py``) and §3.4
(``repr_train`` in ``masia_learner.py``, ``latent_models/mlp.py``); paper §"Self-Supervised Selective State
Aggregation". Shapes: B batch, T time, N agents, d_o obs dim, Dz = N * repr_dim.

Deviations from MASIA, deliberate:
* inputs are gated: x_i = concat(gate_i * o_i, onehot(i)); ``mask_ids=True`` also gates the id one-hot, and
  ``key_mask=True`` removes non-transmitting agents from the attention keys (MASIA has neither; both default
  off, so with gate = 1 this is exactly MASIA). With ``key_mask`` an all-silent step attends to nothing (U = 0).
* ``silence_flag=True`` (config ``silence="flag"``) appends the gate bit itself: x_i = concat(gate_i * o_i,
  gate_i, onehot(i)). With the paper's zero-fill (``silence="zero"``) a silent agent's slot equals the slot of
  an agent whose observation is zero (on Hallway Group an agent at the goal of a finished group, on MACF both
  cars at t = 0), and a granted slot whose observation is zero passes its gate no gradient. With the flag the two
  read differently, and the straight-through gradient reaches the gate through the bit as well.
* the GRUCell loop is one GRU over the whole sequence (``nn.GRU`` parameters and equations, run by
  ``mask.parts.gru``), so training unrolls in one call (on the packed valid steps in the learner).
* the reward term takes its own mask (``reward_mask``, default ``mask``) because the bootstrap step has no reward.

The representation-loss slot's registry is ``REPR_LOSSES`` (name -> ``ReprLoss``: whether it is trained against the
target encoder's projection, ``ReprModel.loss``, or in latent space, ``ReprModel.loss_paper``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from mask.parts.gru import Packing, run_gru


def mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.ReLU(), nn.Linear(d_hidden, d_out))


class AttentionEncoder(nn.Module):
    """Self-attention over agents -> GRU over time -> per-agent Linear(hidden, repr_dim) -> concat: z [B, T, Dz]."""

    def __init__(
        self,
        n_agents: int,
        obs_dim: int,
        attn_dim: int = 16,
        hidden_dim: int = 32,
        repr_dim: int = 8,
        mask_ids: bool = False,
        key_mask: bool = False,
        silence_flag: bool = False,
    ) -> None:
        super().__init__()
        self.silence_flag = silence_flag
        self.n_agents, self.hidden_dim, self.mask_ids, self.key_mask = (
            n_agents,
            hidden_dim,
            mask_ids,
            key_mask,
        )
        self.out_dim = n_agents * repr_dim
        d_x = obs_dim + n_agents + int(silence_flag)
        self.query, self.key = nn.Linear(d_x, attn_dim), nn.Linear(d_x, attn_dim)
        self.value = nn.Linear(d_x, hidden_dim)
        self.scale = 1.0 / math.sqrt(attn_dim)
        self.rnn = nn.GRU(hidden_dim, hidden_dim, batch_first=True)
        self.head = nn.Linear(hidden_dim, repr_dim)
        self.register_buffer("ids", torch.eye(n_agents))

    def inputs(self, obs: torch.Tensor, gate: torch.Tensor) -> torch.Tensor:
        """The per-agent slot x_i the attention reads: obs [..., N, d_o], gate [..., N] -> [..., N, d_x]."""
        n = obs.shape[-2]
        g = gate.unsqueeze(-1)
        ids = self.ids.expand(*obs.shape[:-1], n)
        parts = [g * obs] + ([g] if self.silence_flag else []) + [g * ids if self.mask_ids else ids]
        return torch.cat(parts, dim=-1)

    def forward(
        self,
        obs: torch.Tensor,
        gate: torch.Tensor,
        hidden: torch.Tensor | None = None,
        packing: Packing | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """obs [B, T, N, d_o], gate [B, T, N], hidden [B*N, hidden_dim] | None -> (z [B, T, Dz], hidden_out).
        With ``packing``: packed valid steps obs [P, N, d_o], gate [P, N] -> z [P, Dz]."""
        x = self.inputs(obs, gate)
        logits = self.query(x) @ self.key(x).transpose(-1, -2) * self.scale  # [..., N(query), N(key)]
        if self.key_mask:
            keep = (gate.detach() > 0.5).unsqueeze(-2)
            attn = torch.softmax(logits.masked_fill(~keep, torch.finfo(logits.dtype).min), -1) * keep
        else:
            attn = torch.softmax(logits, dim=-1)
        u = attn @ self.value(x)  # [..., N, hidden]
        e, h_out = run_gru(self.rnn, u, hidden, packing)
        z = self.head(e)  # [..., N, repr_dim]
        return z.flatten(-2), h_out


class ReprModel(nn.Module):
    """Decoder, projection P, predictor, transition model M and reward head for L_repr (spec §3.4).

    ``loss`` returns {"ae", "pred", "rew", "total"} with total = ae + lambda_pred * pred + lambda_rew * rew:
    * ae = masked mean_t mean_dims (D(z_t) - s_t)^2;
    * pred = sum_{k=0..K} masked mean_t ||Q_h(P(zhat^k_t)) - y_{t+k}||^2 (summed over the projection dims,
      mask m_{t+k}), zhat^0_t = z_t, zhat^{k+1}_t = zhat^k_t + M(zhat^k_t, a_{t+k}) (residual);
    * rew = sum_{k=0..K} masked mean_t (R(zhat^k_t) - r_{t+k})^2.
    The target projections y = P^-(E^-(x)) are computed by the caller under no_grad with the target encoder
    and ``project`` of the target copy.
    """

    def __init__(
        self,
        n_agents: int,
        n_actions: int,
        state_dim: int,
        repr_dim: int = 8,
        proj_dim: int = 32,
        model_hidden: int = 64,
        action_embed: int = 8,
        lambda_pred: float = 1.0,
        lambda_rew: float = 1.0,
    ) -> None:
        super().__init__()
        dz = n_agents * repr_dim
        self.lambda_pred, self.lambda_rew = lambda_pred, lambda_rew
        self.decoder = nn.Linear(dz, state_dim)
        self.projection = mlp(dz, 64, proj_dim)
        self.predictor = mlp(proj_dim, 64, proj_dim)
        self.action_embed = nn.Linear(n_actions, action_embed)
        self.action_net = nn.Sequential(nn.ReLU(), mlp(n_agents * action_embed, model_hidden, model_hidden))
        self.z_net = mlp(dz, model_hidden, model_hidden)
        self.next_net = mlp(2 * model_hidden, model_hidden, dz)
        self.reward_head = mlp(dz, 64, 1)

    def project(self, z: torch.Tensor) -> torch.Tensor:
        return self.projection(z)

    def transition(self, z: torch.Tensor, actions_onehot: torch.Tensor) -> torch.Tensor:
        """z [..., Dz], actions_onehot [..., N, A] -> zhat_next [..., Dz] (residual)."""
        a = self.action_net(self.action_embed(actions_onehot).flatten(-2))
        return z + self.next_net(torch.cat([self.z_net(z), a], dim=-1))

    def loss(
        self,
        z: torch.Tensor,
        target_proj: torch.Tensor,
        state: torch.Tensor,
        actions_onehot: torch.Tensor,
        reward: torch.Tensor,
        mask: torch.Tensor,
        pred_len: int = 2,
        reward_mask: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """z [B, T+1, Dz], target_proj [B, T+1, P], state [B, T+1, d_s], actions_onehot [B, T+1, N, A],
        reward [B, T+1], mask [B, T+1] (and reward_mask [B, T+1], default mask)."""
        mask = mask.float()
        reward_mask = mask if reward_mask is None else reward_mask.float()
        steps = z.shape[1]
        ae = _masked_mean(F.mse_loss(self.decoder(z), state, reduction="none").mean(-1), mask)
        pred = rew = z.new_zeros(())
        zhat, horizon = z, min(pred_len, steps - 1)
        for k in range(horizon + 1):  # zhat^k is defined for t = 0..T-k
            err = (self.predictor(self.project(zhat)) - target_proj[:, k:]).pow(2).sum(-1)
            pred = pred + _masked_mean(err, mask[:, k:])
            r_err = (self.reward_head(zhat).squeeze(-1) - reward[:, k:]).pow(2)
            rew = rew + _masked_mean(r_err, reward_mask[:, k:])
            if k < horizon:
                zhat = self.transition(zhat[:, :-1], actions_onehot[:, k : steps - 1])
        total = ae + self.lambda_pred * pred + self.lambda_rew * rew
        return {"ae": ae, "pred": pred, "rew": rew, "total": total}

    def loss_paper(
        self,
        z: torch.Tensor,
        state: torch.Tensor,
        actions_onehot: torch.Tensor,
        mask: torch.Tensor,
        pred_len: int = 2,
    ) -> dict[str, torch.Tensor]:
        """The paper's literal L_repr = L_AE + lambda_pred L_pred, with L_pred in latent space:

        L_pred = sum_{k=1..H} masked mean_t ||zhat^k_t - sg(z_{t+k})||^2, zhat^0_t = z_t,
        zhat^k_t = M(zhat^{k-1}_t, a_{t+k-1}) (the paper's L_xi(zhat^{t+k-1}, A^{t+k-1})), squared L2 summed over the
        Dz latent dims, mask m_{t+k}. No k = 0 term, no projection/predictor, no reward term. The target latent
        is the online encoder's z with the gradient stopped (the paper names no target encoder for L_repr).
        Same shapes as ``loss``; returns {"ae", "pred", "rew" (0), "total"}.
        """
        mask = mask.float()
        steps = z.shape[1]
        ae = _masked_mean(F.mse_loss(self.decoder(z), state, reduction="none").mean(-1), mask)
        pred = z.new_zeros(())
        target, zhat = z.detach(), z
        for k in range(1, min(pred_len, steps - 1) + 1):  # zhat^k is defined for t = 0..T-k
            zhat = self.transition(zhat[:, :-1], actions_onehot[:, k - 1 : steps - 1])
            pred = pred + _masked_mean((zhat - target[:, k:]).pow(2).sum(-1), mask[:, k:])
        total = ae + self.lambda_pred * pred
        return {"ae": ae, "pred": pred, "rew": z.new_zeros(()), "total": total}


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return (x * mask).sum() / mask.sum().clamp_min(1.0)


@dataclass(frozen=True)
class ReprLoss:
    """One representation loss of the registry: whether it is trained against the target encoder's projection
    (``ReprModel.loss``: the learner passes ``target_proj`` and the reward) or in latent space
    (``ReprModel.loss_paper``)."""

    target_encoder: bool
    doc: str


# The representation-loss slot: config value ``repr_loss`` -> its declaration (one line per loss).
REPR_LOSSES: dict[str, ReprLoss] = {
    "masia": ReprLoss(True, "MASIA's L_pred (k = 0..H, against the target encoder) + L_rew"),
    "paper": ReprLoss(False, "the paper's latent-space L_pred (k = 1..H)"),
}
