"""The learning update as it was before the performance work (main @ ff80b6d), kept as the reference the
optimised update is tested against (tests/test_update_equivalence.py).

Copied in their original, straightforward form: ``Learner.update`` (without the optimiser step: it returns the
losses and leaves the clipped gradients in ``.grad``), ``lambda_returns``, the quantile Huber loss, the QR
head's ``forward_actions`` and the controller's forward pass with ``nn.GRU`` (AgentNet, AttentionEncoder) over the
padded sequences. Parts the performance work did not change (channel, ReprModel.loss, mixers, the IQN and
scalar heads, masked_mse) are called on the learner's own modules.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from mask.mac import masked_argmax
from mask.parts.heads import QRHead
from mask.parts.losses import masked_mse


def lambda_returns(rewards, terminated, filled, target, gamma: float, lam: float):
    steps = rewards.shape[1]
    r, term, m = (x.float().unsqueeze(-1) for x in (rewards, terminated, filled))
    m_next = torch.cat([m[:, 1:], torch.zeros_like(m[:, :1])], dim=1)
    g = torch.zeros_like(target[:, 0])
    out = []
    for t in range(steps - 1, -1, -1):
        nxt = (1 - lam * m_next[:, t]) * target[:, t + 1] + lam * m_next[:, t] * g
        g = m[:, t] * (r[:, t] + gamma * (1 - term[:, t]) * nxt)
        out.append(g)
    return torch.stack(out[::-1], dim=1)


def quantile_huber_loss(pred, pred_taus, target, mask, kappa: float = 1.0, weight_on: str = "pred"):
    delta = target.detach().unsqueeze(-2) - pred.unsqueeze(-1)  # [B, T, N, N']
    if weight_on == "pred":
        tau = pred_taus.unsqueeze(-1)
    elif weight_on == "target":
        tau = pred_taus.unsqueeze(-2)
    else:
        raise ValueError(weight_on)
    huber = F.huber_loss(delta, torch.zeros_like(delta), reduction="none", delta=kappa) / kappa
    per_step = ((tau - (delta < 0).float()).abs() * huber).mean(-1).sum(-1)  # [B, T]
    mask = mask.float()
    return (per_step * mask).sum() / mask.sum().clamp_min(1.0)


def forward_actions(head, h, taus, actions):
    if isinstance(head, QRHead):
        z = head.fc(h).unflatten(-1, (head.n_actions, head.n_quantiles))
        z = z.gather(-2, actions[..., None, None].expand(*actions.shape, 1, head.n_quantiles)).squeeze(-2)
        return z.sort(dim=-1).values if head.sort else z
    return head.forward_actions(h, taus, actions)


def agent_forward(agent, obs, z=None, last_action_onehot=None):
    b, t, n, _ = obs.shape
    ids = agent.ids.expand(b, t, n, n)
    if agent.repr_dim is not None:
        gate = torch.sigmoid(agent.z_gate(torch.cat([obs, ids], dim=-1)))
        parts = [agent.obs_embed(obs), gate * z.unsqueeze(-2), ids]
    else:
        parts = [obs]
        if agent.obs_last_action:
            parts.append(last_action_onehot)
        if agent.obs_agent_id:
            parts.append(ids)
    x = torch.relu(agent.fc1(torch.cat(parts, dim=-1)))
    seq = x.transpose(1, 2).reshape(b * n, t, agent.hidden_dim)
    out, _ = agent.rnn(seq)
    return out.reshape(b, n, t, agent.hidden_dim).transpose(1, 2)


def encoder_forward(enc, obs, gate):
    b, t, n, _ = obs.shape
    g = gate.unsqueeze(-1)
    ids = enc.ids.expand(b, t, n, n)
    flag = [g] if enc.silence_flag else []  # silence=flag: the gate bit beside the gated observation
    x = torch.cat([g * obs, *flag, g * ids if enc.mask_ids else ids], dim=-1)
    logits = enc.query(x) @ enc.key(x).transpose(-1, -2) * enc.scale
    if enc.key_mask:
        keep = (gate.detach() > 0.5).unsqueeze(-2)
        attn = torch.softmax(logits.masked_fill(~keep, torch.finfo(logits.dtype).min), -1) * keep
    else:
        attn = torch.softmax(logits, dim=-1)
    u = attn @ enc.value(x)
    seq = u.transpose(1, 2).reshape(b * n, t, enc.hidden_dim)
    e, _ = enc.rnn(seq)
    z = enc.head(e.reshape(b, n, t, enc.hidden_dim).transpose(1, 2))
    return z.flatten(-2)


def controller_forward(mac, obs, noise, last_action):
    ch = mac.channel(obs, noise)
    z = encoder_forward(mac.encoder, obs, ch.gate) if mac.encoder is not None else None
    h = agent_forward(mac.agent, obs, z, last_action if mac.uses_last_action else None)
    return h, z, ch


def reference_update(learner, batch) -> dict[str, float]:
    """Learner.update of ff80b6d up to (and including) gradient clipping; returns the losses as floats and
    leaves the gradients in the parameters' ``.grad``. Uses ``learner.generator`` for the quantile fractions."""
    self, cfg = learner, learner.cfg
    b, t = batch.reward.shape
    obs, state, avail, noise = batch.obs, batch.state, batch.avail, batch.noise
    actions, filled = batch.actions, batch.filled.float()
    last_actions = None
    if self.mac.uses_last_action:
        onehot = F.one_hot(actions, self.n_actions).float()
        last_actions = torch.cat([torch.zeros_like(onehot[:, :1]), onehot[:, :-1]], dim=1)
    rewards = batch.reward
    if cfg.standardise_rewards:
        self.reward_stats.update(rewards[batch.filled])
        rewards = self.reward_stats.normalise(rewards)

    online_h, online_z, online_ch = controller_forward(self.mac, obs, noise, last_actions)
    head = self.mac.head
    tau_t = 1 if cfg.tau_sample == "episode" else t
    pred_taus = head.train_taus((b, tau_t), cfg.n_quantiles, self.generator)
    theta = forward_actions(head, online_h[:, :-1], pred_taus, actions[:, :-1])
    if pred_taus is not None:
        pred_taus = pred_taus.expand(b, t, -1)
    theta_tot = self.mixer(theta, state[:, :-1], pred_taus)

    with torch.no_grad():
        target_h, target_z, _ = controller_forward(self.target_mac, obs, noise, last_actions)
        if cfg.double_q:
            next_values = self.mac.risk_values(online_h.detach(), self.risk)
        else:
            next_values = self.target_mac.risk_values(target_h, self.risk)
        best = masked_argmax(next_values, avail)
        target_taus = head.train_taus(
            (b, 1 if cfg.tau_sample == "episode" else t + 1), cfg.n_target_quantiles, self.generator
        )
        target_theta = forward_actions(self.target_mac.head, target_h, target_taus, best)
        if target_taus is not None:
            target_taus = target_taus.expand(b, t + 1, -1)
        target_tot = self.target_mixer(target_theta, state, target_taus)
        targets = lambda_returns(rewards, batch.terminated, filled, target_tot, cfg.gamma, cfg.td_lambda)

    if cfg.head == "q":
        loss_rl = masked_mse(theta_tot, targets, filled)
    else:
        loss_rl = quantile_huber_loss(theta_tot, pred_taus, targets, filled, weight_on=cfg.quantile_weight)
    stats = {"loss_rl": loss_rl}
    loss = loss_rl
    if self.repr is not None:
        # results version 2: MASIA's mask (the bootstrap observation after a terminal step left out) and the
        # paper's literal L_repr as an option
        alive = filled * (1 - batch.terminated.float())
        obs_mask = torch.cat([torch.ones_like(filled[:, :1]), alive], dim=1)
        actions_onehot = F.one_hot(actions, self.n_actions).float()
        if cfg.repr_loss == "paper":
            repr_losses = self.repr.loss_paper(online_z, state, actions_onehot, obs_mask, cfg.pred_len)
        else:
            with torch.no_grad():
                target_proj = self.target_repr.project(target_z)
            rew_target = rewards if cfg.rew_pred_target == "rl" else batch.reward
            reward_pad = torch.cat([rew_target, torch.zeros_like(rew_target[:, :1])], dim=1)
            reward_mask = torch.cat([filled, torch.zeros_like(filled[:, :1])], dim=1)
            repr_losses = self.repr.loss(
                online_z,
                target_proj,
                state,
                actions_onehot,
                reward_pad,
                obs_mask,
                cfg.pred_len,
                reward_mask=reward_mask,
            )
        # the weight of an unmeasured update: lambda_repr (fixed), or under repr_balance=grad_ratio the one the
        # learner's running gradient norms give (that rule is tested in tests/test_calibration.py)
        loss = loss + self.repr_weight(None) * repr_losses["total"]
        stats.update(
            loss_repr=repr_losses["total"],
            loss_ae=repr_losses["ae"],
            loss_pred=repr_losses["pred"],
            loss_rew=repr_losses["rew"],
        )
    self.optimiser.zero_grad(set_to_none=True)
    loss.backward()
    grad_norm = torch.nn.utils.clip_grad_norm_(self.params, cfg.grad_clip)
    out = {k: float(v.detach()) for k, v in stats.items()}
    out["loss"] = float(loss.detach())
    out["grad_norm"] = float(grad_norm)
    out["scheduled_rate"] = float(
        (online_ch.scheduled[:, :-1].float() * filled.unsqueeze(-1)).sum()
        / (filled.sum() * self.n_agents).clamp_min(1)
    )
    return out
