"""The multi-agent controller: channel -> encoder -> agent network -> head, composed from a RunConfig.

Data flow of a step (all tensors batched over B and N; ``docs/ARCHITECTURE.md``): observations o [B,N,d_o] ->
channel (scores c, mask b, gate) -> encoder over the gated observations b*o -> z -> agent
concat(f_o(o_i), g_i * z, id_i) -> GRU -> head. In training the same modules run over whole replayed
sequences [B, T+1, ...] at once: every recurrent input is known in advance, so nn.GRU runs the sequence in one
call instead of a per-step Python loop. Acting is the same call with T = 1 and carried hidden states.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from mask.config import RunConfig
from mask.parts.agent import AgentNet
from mask.parts.channel import ChannelOut, channel_from_config
from mask.parts.encoder import AttentionEncoder
from mask.parts.gru import Packing
from mask.parts.heads import make_head
from mask.parts.risk import RiskMeasure


@dataclass
class Hidden:
    """Recurrent state carried between acting steps: [B*N, H] each (encoder None without an encoder)."""

    agent: torch.Tensor | None = None
    encoder: torch.Tensor | None = None


@dataclass
class ControllerOut:
    h: torch.Tensor  # [B, T, N, H] agent GRU outputs
    z: torch.Tensor | None  # [B, T, Dz] latent global state
    channel: ChannelOut  # per-step schedule, [B, T, N]
    hidden: Hidden


__all__ = [
    "Controller",
    "ControllerOut",
    "Hidden",
    "epsilon_greedy",
    "masked_argmax",
]


class Controller(nn.Module):
    def __init__(self, cfg: RunConfig, n_agents: int, obs_dim: int, n_actions: int):
        super().__init__()
        self.n_agents, self.n_actions = n_agents, n_actions
        self.channel = channel_from_config(cfg, n_agents, obs_dim)
        self.encoder = (
            AttentionEncoder(
                n_agents,
                obs_dim,
                repr_dim=cfg.state_repre_dim,
                mask_ids=cfg.mask_ids,
                key_mask=cfg.key_mask,
                silence_flag=cfg.silence == "flag",
            )
            if cfg.encoder
            else None
        )
        self.agent = AgentNet(
            obs_dim,
            n_agents,
            n_actions,
            cfg.hidden_dim,
            repr_dim=self.encoder.out_dim if self.encoder else None,
            obs_last_action=cfg.obs_last_action,
            obs_agent_id=cfg.obs_agent_id,
        )
        self.head = make_head(cfg, n_actions)
        self.uses_last_action = cfg.obs_last_action and self.encoder is None

    def forward(
        self,
        obs: torch.Tensor,
        noise: torch.Tensor,
        last_action: torch.Tensor | None = None,
        hidden: Hidden | None = None,
        lengths: torch.Tensor | None = None,
    ) -> ControllerOut:
        """obs [B, T, N, d_o], noise [B, T, N, 2], last_action one-hot [B, T, N, A] (or None).

        ``lengths`` [B] (optional): only steps t < lengths[b] are valid. The networks then run on the valid
        steps only (packed, ``mask.parts.gru.Packing``) and every output is zero (False) at the padding."""
        hidden = hidden or Hidden()
        if lengths is None:
            return self._forward(obs, noise, last_action, hidden, None)
        packing = Packing(lengths, obs.shape[1])
        out = self._forward(
            packing.pack(obs), packing.pack(noise), packing.pack(last_action), hidden, packing
        )
        ch = out.channel
        channel = ChannelOut(
            *(packing.unpack(x) for x in (ch.gate, ch.transmit, ch.scheduled, ch.scores, ch.delivered))
        )
        return ControllerOut(packing.unpack(out.h), packing.unpack(out.z), channel, out.hidden)

    def _forward(self, obs, noise, last_action, hidden: Hidden, packing: Packing | None) -> ControllerOut:
        ch = self.channel(obs, noise)
        z, enc_h = (None, None)
        if self.encoder is not None:
            z, enc_h = self.encoder(obs, ch.gate, hidden.encoder, packing)
        h, agent_h = self.agent(obs, z, last_action if self.uses_last_action else None, hidden.agent, packing)
        return ControllerOut(h, z, ch, Hidden(agent_h, enc_h))

    def risk_values(self, h: torch.Tensor, risk: RiskMeasure) -> torch.Tensor:
        """rho(Z_i(a)) for every agent and action: [..., N, A]."""
        return self.head.risk_value(h, risk)


def masked_argmax(values: torch.Tensor, avail: torch.Tensor) -> torch.Tensor:
    """argmax over available actions (ties to the lower index): values, avail [..., A] -> [...]."""
    return values.masked_fill(~avail, -torch.inf).argmax(-1)


def epsilon_greedy(
    values: torch.Tensor, avail: torch.Tensor, epsilon: float, explore_u: torch.Tensor, random_u: torch.Tensor
) -> torch.Tensor:
    """values, avail [B, N, A]; explore_u, random_u [B, N] uniform draws -> actions [B, N].

    A random action is drawn uniformly among the available ones (pymarl's EpsilonGreedyActionSelector)."""
    greedy = masked_argmax(values, avail)
    if epsilon <= 0:
        return greedy
    counts = avail.sum(-1)
    pick = (random_u * counts).long().clamp_max(counts - 1)  # index among the available actions
    order = torch.cumsum(avail.long(), -1) - 1  # rank of each available action
    random_actions = ((order == pick.unsqueeze(-1)) & avail).long().argmax(-1)
    return torch.where(explore_u < epsilon, random_actions, greedy)
