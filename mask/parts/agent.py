"""The recurrent per-agent network (shared parameters across agents): inputs -> fc1 + ReLU -> GRU -> h.

Spec: docs/ALGORITHMS.md §1.1 (QMIX ``rnn_agent.py``, oxwhirl/pymarl) and §3.3 (MASIA
``masia_agent.py``, chenf-ai/MASIA); paper §"Risk-Sensitive Policy Head". Two input forms:

* with an encoder (``repr_dim`` = Dz given): concat(f_o(o_i), g_i * z, onehot(i)), f_o = Linear(d_o, 32) with no
  activation, g_i = sigmoid(Linear(d_o + N, Dz)(concat(o_i, onehot(i)))) (MASIA's weighting vector);
* without (QMIX, RiskQ): concat(o_i, [onehot(a_i^{t-1})], [onehot(i)]).

The output layer lives in ``mask.parts.heads``. Deviation: pymarl's GRUCell loop is one GRU over the whole
sequence (the ``nn.GRU``'s parameters and equations, run by ``mask.parts.gru`` with a hand-written backward);
acting calls it with T = 1 and the carried hidden state; the learner runs it on the packed valid steps.
"""

from __future__ import annotations

import torch
from torch import nn

from mask.parts.gru import Packing, run_gru


class AgentNet(nn.Module):
    def __init__(
        self,
        obs_dim: int,
        n_agents: int,
        n_actions: int,
        hidden_dim: int = 64,
        repr_dim: int | None = None,
        obs_embed_dim: int = 32,
        obs_last_action: bool = False,
        obs_agent_id: bool = True,
    ) -> None:
        super().__init__()
        self.n_agents, self.n_actions, self.hidden_dim = n_agents, n_actions, hidden_dim
        self.repr_dim, self.obs_last_action, self.obs_agent_id = repr_dim, obs_last_action, obs_agent_id
        if repr_dim is not None:
            self.obs_embed = nn.Linear(obs_dim, obs_embed_dim)
            self.z_gate = nn.Linear(obs_dim + n_agents, repr_dim)
            d_in = obs_embed_dim + repr_dim + n_agents
        else:
            d_in = obs_dim + n_actions * obs_last_action + n_agents * obs_agent_id
        self.fc1 = nn.Linear(d_in, hidden_dim)
        self.rnn = nn.GRU(hidden_dim, hidden_dim, batch_first=True)
        self.register_buffer("ids", torch.eye(n_agents))

    def forward(
        self,
        obs: torch.Tensor,
        z: torch.Tensor | None = None,
        last_action_onehot: torch.Tensor | None = None,
        hidden: torch.Tensor | None = None,
        packing: Packing | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """obs [B, T, N, d_o], z [B, T, Dz] | None, last_action_onehot [B, T, N, A] | None (zeros at t = 0),
        hidden [B*N, H] | None -> (h [B, T, N, H], hidden_out [B*N, H]).

        With ``packing`` the inputs are packed valid steps ([P, N, d_o], [P, Dz], [P, N, A]) and h is [P, N, H]."""
        n = obs.shape[-2]
        ids = self.ids.expand(*obs.shape[:-1], n)
        if self.repr_dim is not None:
            if z is None:
                raise ValueError("this agent consumes the encoder's z; pass z [B, T, Dz]")
            gate = torch.sigmoid(self.z_gate(torch.cat([obs, ids], dim=-1)))
            parts = [self.obs_embed(obs), gate * z.unsqueeze(-2), ids]
        else:
            parts = [obs]
            if self.obs_last_action:
                if last_action_onehot is None:
                    raise ValueError("obs_last_action=True needs last_action_onehot [B, T, N, A]")
                parts.append(last_action_onehot)
            if self.obs_agent_id:
                parts.append(ids)
        x = torch.relu(self.fc1(torch.cat(parts, dim=-1)))
        return run_gru(self.rnn, x, hidden, packing)
