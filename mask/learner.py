"""One gradient step for every algorithm: (distributional) TD loss through the mixer + lambda_repr * L_repr.

The steps (spec algorithms.md 1.3, 2.5, 3.4-3.5; paper Algorithm 1):
1. online controller over the replayed sequences [B, T+1] -> per-agent quantiles of the taken actions;
2. target controller over the same sequences; risk-sensitive double-Q: a*_i = argmax_a rho(Z_i^online(a))
   over the available actions (the online network, detached), target quantiles gathered at a*;
3. mixers: theta_tot = Mixer(theta, s_t), target theta_tot = TargetMixer(Z_target(a*), s_{t+1});
4. targets: lambda-returns (lambda = 0 gives one-step targets), element-wise per target quantile;
5. loss: masked MSE for the scalar head, quantile Huber (weighting by the predicted fraction) otherwise;
6. L_repr (encoder algorithms): L_AE + lambda_pred L_pred + lambda_rew L_rew against the target encoder
   (``repr_loss="masia"``), or the paper's literal L_AE + lambda_pred latent-space L_pred (``"paper"``), both over
   MASIA's mask of the T+1 observations (the bootstrap observation after a terminal step is left out);
7. L_total = L_RL + w L_repr, w = lambda_repr (``repr_balance="fixed"``) or the balanced weight below; clip the
   global gradient norm; one optimiser step.

Loss balance on the shared modules. The encoder (and A-SIG's scorer, whose gate feeds the encoder) receive the
gradient of both losses. The quantile Huber loss has bounded gradients while L_repr is an uncapped MSE on raw
states and rewards, so a fixed weight sets a share that depends on the environment's scales: on Hallway Group at
lambda_repr = 1 the RL part was 1-3% of the gradient on the encoder and scorer, on MACF 0.1-0.2%. Every
``grad_share_interval`` updates the learner measures each loss's gradient on the shared modules (an extra
``autograd.grad`` of each loss, about one backward pass: ~1% of the update time at the default interval) and
returns the norms, their cosine and the RL share per module (``grad_*`` metrics). ``repr_balance="grad_ratio"``
uses the same measurements: w = min(lambda_repr, repr_grad_ratio * |g_RL| / |g_repr|) over the union of the
shared parameters, from exponential moving averages (0.9) of the measured norms, so that L_repr's weighted
gradient is ``repr_grad_ratio`` times the RL gradient whatever the scales. The measurement does not change the
update itself: with ``repr_balance="fixed"`` the numbers are those of an unmeasured update.
"""

from __future__ import annotations

import copy
import math
import time

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from mask.config import RunConfig
from mask.mac import Controller, masked_argmax
from mask.parts import lookup
from mask.parts.buffer import Batch
from mask.parts.channel import rate
from mask.parts.encoder import REPR_LOSSES, ReprModel
from mask.parts.losses import masked_mse, quantile_huber_loss
from mask.parts.mixers import make_mixer
from mask.parts.optim import OPTIMIZERS
from mask.parts.risk import make_risk


class DivergenceError(RuntimeError):
    """The loss became NaN or infinite."""


def lambda_returns(
    rewards: torch.Tensor,
    terminated: torch.Tensor,
    filled: torch.Tensor,
    target: torch.Tensor,
    gamma: float,
    lam: float,
) -> torch.Tensor:
    """TD(lambda) targets over padded episodes, bootstrapping correctly at each episode's own last step.

    G_t = m_t [r_t + gamma (1 - term_t) ((1 - lam m_{t+1}) Q_{t+1} + lam m_{t+1} G_{t+1})], with m the filled
    mask (m_{T} = 0). Where an episode ends in a true terminal this is exactly pymarl2's
    ``build_td_lambda_targets`` on the filled steps (tested); where it ends in a time-out that is bootstrapped
    (``bootstrap_on_truncation``) the last step bootstraps from Q at its own final observation, which pymarl2's
    recursion (built for time-outs treated as terminal) does not. lam = 0 gives one-step targets.

    rewards, terminated, filled [B, T]; target [B, T+1, Nq'] -> [B, T, Nq'].

    Computed as G_t = a_t + c_t G_{t+1} with a_t = m_t [r_t + gamma (1 - term_t)(1 - lam m_{t+1}) Q_{t+1}] and
    c_t = m_t gamma (1 - term_t) lam m_{t+1} prepared for all steps at once, so the backward scan is one fused
    op per step into a preallocated time-major buffer (the same recursion; only the rounding order differs).
    """
    r, term, m = (x.float().unsqueeze(-1) for x in (rewards, terminated, filled))
    m_next = torch.cat([m[:, 1:], torch.zeros_like(m[:, :1])], dim=1)
    w = m * (gamma * (1 - term))  # [B, T, 1]
    a = (m * r + w * (1 - lam * m_next) * target[:, 1:]).transpose(0, 1).contiguous()  # [T, B, Nq']
    if lam == 0:
        return a.transpose(0, 1)
    c = (w * (lam * m_next)).transpose(0, 1).contiguous()  # [T, B, 1]
    out = torch.empty_like(a)
    out[-1] = a[-1]  # m_T = 0: the last step bootstraps from Q only
    for t in range(a.shape[0] - 2, -1, -1):
        torch.addcmul(a[t], c[t], out[t + 1], out=out[t])
    return out.transpose(0, 1)


class RunningMeanStd(nn.Module):
    """EPyMARL's running reward statistics (Chan et al. parallel update), for ``standardise_rewards``."""

    def __init__(self):
        super().__init__()
        self.register_buffer("mean", torch.zeros((), dtype=torch.float64))
        self.register_buffer("var", torch.ones((), dtype=torch.float64))
        self.register_buffer("count", torch.full((), 1e-4, dtype=torch.float64))

    def update(self, x: torch.Tensor) -> None:
        x = x.double()
        b_mean, b_var, b_count = x.mean(), x.var(unbiased=False), x.numel()
        delta, total = b_mean - self.mean, self.count + b_count
        m2 = self.var * self.count + b_var * b_count + delta.pow(2) * self.count * b_count / total
        self.mean += delta * b_count / total
        self.var.copy_(m2 / total)
        self.count.fill_(total)

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        return ((x - self.mean) / self.var.clamp_min(1e-8).sqrt()).to(x.dtype)


__all__ = ["DivergenceError", "Learner", "RunningMeanStd", "lambda_returns"]


class Learner(nn.Module):
    """Online and target networks, the optimiser and the update rule of one run."""

    def __init__(
        self,
        cfg: RunConfig,
        n_agents: int,
        obs_dim: int,
        state_dim: int,
        n_actions: int,
        generator: torch.Generator,
    ):
        super().__init__()
        self.cfg, self.n_agents, self.n_actions = cfg, n_agents, n_actions
        self.generator = generator  # quantile fractions of the updates (the training stream)
        self.mac = Controller(cfg, n_agents, obs_dim, n_actions)
        self.mixer = make_mixer(cfg, n_agents, state_dim)
        self.repr = (
            ReprModel(
                n_agents,
                n_actions,
                state_dim,
                cfg.state_repre_dim,
                lambda_pred=cfg.lambda_pred,
                lambda_rew=cfg.lambda_rew,
            )
            if cfg.encoder
            else None
        )
        self.target_mac = copy.deepcopy(self.mac).requires_grad_(False)
        self.target_mixer = copy.deepcopy(self.mixer).requires_grad_(False)
        self.target_repr = copy.deepcopy(self.repr).requires_grad_(False) if self.repr else None
        self.reward_stats = RunningMeanStd()
        self.risk = make_risk(cfg.risk, cfg.risk_param)
        self.params = [p for m in (self.mac, self.mixer, self.repr) if m is not None for p in m.parameters()]
        self.optimiser = lookup(OPTIMIZERS, "optimizer", cfg.optimizer)(self.params, cfg)
        self.timings = {"forward": 0.0, "backward": 0.0, "total": 0.0}
        self.shared = self.shared_params()  # fixed for the learner's life: the measurement's parameter groups
        self.priorities: np.ndarray | None = (
            None  # the last update's per-episode priorities (update(priorities=))
        )
        self._updates = 0  # measurement cadence when the caller does not give it (``update(measure=None)``)
        if cfg.repr_balance == "grad_ratio" and self.repr is not None:
            # moving averages of |g_RL| and |g_repr| on the shared modules and the number of measurements:
            # part of the state (checkpointed), only for the balanced weight
            self.register_buffer("grad_ema", torch.zeros(3, dtype=torch.float64))

    def shared_params(self) -> dict[str, list[nn.Parameter]]:
        """The modules both L_RL and L_repr train: the encoder, and the A-SIG scorer when the channel has one."""
        out: dict[str, list[nn.Parameter]] = {}
        if self.mac.encoder is not None:
            out["encoder"] = list(self.mac.encoder.parameters())
        scorer = getattr(self.mac.channel, "scorer", None)
        if scorer is not None:
            out["scorer"] = list(scorer.parameters())
        return out

    def measure_grads(self, loss_rl: torch.Tensor, loss_repr: torch.Tensor) -> dict[str, torch.Tensor]:
        """Each loss's gradient on the shared modules (graph kept for the update's own backward): per module the
        norms |g_RL| and |g_repr| (unweighted) and their cosine, and the norms over the union ("all")."""
        groups = self.shared
        params = [p for ps in groups.values() for p in ps]
        grads = {}
        for name, loss in (("rl", loss_rl), ("repr", loss_repr)):
            got = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
            grads[name] = [
                torch.zeros_like(p).detach() if g is None else g.detach()
                for p, g in zip(params, got, strict=True)
            ]
        out: dict[str, torch.Tensor] = {}
        start = 0
        sq = {"rl": 0.0, "repr": 0.0}
        for module, ps in groups.items():
            sl = slice(start, start + len(ps))
            start += len(ps)
            g_rl = torch.cat([g.double().flatten() for g in grads["rl"][sl]])
            g_repr = torch.cat([g.double().flatten() for g in grads["repr"][sl]])
            n_rl, n_repr = g_rl.norm(), g_repr.norm()
            out[f"rl_{module}"], out[f"repr_{module}"] = n_rl, n_repr
            if n_rl > 0 and n_repr > 0:
                out[f"cos_{module}"] = g_rl.dot(g_repr) / (n_rl * n_repr)
            sq["rl"] += float(n_rl) ** 2
            sq["repr"] += float(n_repr) ** 2
        out["rl_all"] = torch.tensor(math.sqrt(sq["rl"]), dtype=torch.float64)
        out["repr_all"] = torch.tensor(math.sqrt(sq["repr"]), dtype=torch.float64)
        return out

    def repr_weight(self, measured: dict[str, torch.Tensor] | None) -> float:
        """The weight of L_repr in this update (``repr_balance``), after folding in this update's measurement."""
        cfg = self.cfg
        if cfg.repr_balance == "fixed":
            return cfg.lambda_repr
        ema = self.grad_ema
        if measured is not None:
            x = torch.stack([measured["rl_all"], measured["repr_all"]])
            ema[:2] = x if ema[2] == 0 else 0.9 * ema[:2] + 0.1 * x
            ema[2] += 1
        if ema[2] == 0 or ema[1] <= 0:
            return cfg.lambda_repr
        return min(cfg.lambda_repr, cfg.repr_grad_ratio * float(ema[0]) / float(ema[1]))

    def update_targets(self) -> None:
        """Hard copy of controller and mixer (and MASIA's momentum encoder/projection, momentum_tau = 1)."""
        self.target_mac.load_state_dict(self.mac.state_dict())
        self.target_mixer.load_state_dict(self.mixer.state_dict())
        if self.repr is not None:
            self.target_repr.load_state_dict(self.repr.state_dict())

    def _last_actions(self, actions: torch.Tensor) -> torch.Tensor | None:
        """One-hot of the previous action at each step ([B, T+1, N, A]; zeros at t = 0)."""
        if not self.mac.uses_last_action:
            return None
        onehot = F.one_hot(actions, self.n_actions).float()
        return torch.cat([torch.zeros_like(onehot[:, :1]), onehot[:, :-1]], dim=1)

    def update(
        self, batch: Batch, inject_nan: bool = False, measure: bool | None = None, priorities: bool = False
    ) -> dict[str, float]:
        """One gradient step. ``measure``: whether to measure each loss's gradient on the shared modules this
        update (None: every ``grad_share_interval``-th call of this learner; the trainer passes its own update
        counter's verdict, so that the cadence survives a resume). ``priorities``: also leave each sampled
        episode's priority in ``self.priorities`` ([B]: its mean absolute TD error over its steps, the return
        distributions' means compared), for a buffer that samples by priority."""
        cfg, t0 = self.cfg, time.perf_counter()
        if measure is None:
            measure = self._updates % cfg.grad_share_interval == 0
        self._updates += 1
        b, t = batch.reward.shape
        obs, state, avail, noise = batch.obs, batch.state, batch.avail, batch.noise
        actions, filled = batch.actions, batch.filled.float()
        last_actions = self._last_actions(actions)
        rewards = batch.reward
        if cfg.standardise_rewards:
            self.reward_stats.update(rewards[batch.filled])
            rewards = self.reward_stats.normalise(rewards)

        # the networks run on each episode's own steps only (observations 0..length; the rest is padding)
        lengths = batch.filled.sum(1) + 1
        online = self.mac(obs, noise, last_actions, lengths=lengths)
        head = self.mac.head
        # Quantile fractions shared by all agents (so that they can be mixed); drawn once per replayed episode
        # (tau_sample="episode": [B, 1, Nq], broadcast over time, T times cheaper) or per step ("step").
        tau_t = 1 if cfg.tau_sample == "episode" else t
        pred_taus = head.train_taus((b, tau_t), cfg.n_quantiles, self.generator)  # None for the scalar head
        theta = head.forward_actions(online.h[:, :-1], pred_taus, actions[:, :-1])  # [B, T, N, Nq]
        if pred_taus is not None:
            pred_taus = pred_taus.expand(b, t, -1)
        theta_tot = self.mixer(theta, state[:, :-1], pred_taus)  # [B, T, Nq]

        with torch.no_grad():
            target = self.target_mac(obs, noise, last_actions, lengths=lengths)
            if cfg.double_q:
                next_values = self.mac.risk_values(online.h.detach(), self.risk)
            else:
                next_values = self.target_mac.risk_values(target.h, self.risk)
            best = masked_argmax(next_values, avail)  # [B, T+1, N]
            target_taus = head.train_taus(
                (b, 1 if cfg.tau_sample == "episode" else t + 1), cfg.n_target_quantiles, self.generator
            )
            target_theta = self.target_mac.head.forward_actions(target.h, target_taus, best)
            if target_taus is not None:
                target_taus = target_taus.expand(b, t + 1, -1)
            target_tot = self.target_mixer(target_theta, state, target_taus)  # [B, T+1, Nq']
            targets = lambda_returns(rewards, batch.terminated, filled, target_tot, cfg.gamma, cfg.td_lambda)

        if priorities:
            with torch.no_grad():
                td = (targets.mean(-1) - theta_tot.mean(-1)).abs() * filled  # [B, T]
                self.priorities = (td.sum(1) / filled.sum(1).clamp_min(1.0)).numpy()
        if cfg.head == "q":
            loss_rl = masked_mse(theta_tot, targets, filled)
        else:
            loss_rl = quantile_huber_loss(
                theta_tot, pred_taus, targets, filled, weight_on=cfg.quantile_weight
            )
        stats = {"loss_rl": loss_rl}
        loss = loss_rl
        if self.repr is not None:
            # MASIA's mask over the T+1 observations: m_0 = 1, m_t = filled_{t-1} (1 - term_{t-1}), so the
            # bootstrap observation after a terminal step (or a time-out treated as terminal) is left out.
            alive = filled * (1 - batch.terminated.float())
            obs_mask = torch.cat([torch.ones_like(filled[:, :1]), alive], dim=1)
            actions_onehot = F.one_hot(actions, self.n_actions).float()
            if not lookup(REPR_LOSSES, "repr_loss", cfg.repr_loss).target_encoder:  # the paper's literal form
                repr_losses = self.repr.loss_paper(online.z, state, actions_onehot, obs_mask, cfg.pred_len)
            else:  # MASIA's, against the target encoder's projection
                with torch.no_grad():
                    target_proj = self.target_repr.project(target.z)
                rew_target = rewards if cfg.rew_pred_target == "rl" else batch.reward
                reward_pad = torch.cat([rew_target, torch.zeros_like(rew_target[:, :1])], dim=1)
                reward_mask = torch.cat([filled, torch.zeros_like(filled[:, :1])], dim=1)
                repr_losses = self.repr.loss(
                    online.z,
                    target_proj,
                    state,
                    actions_onehot,
                    reward_pad,
                    obs_mask,
                    cfg.pred_len,
                    reward_mask=reward_mask,
                )
            measured = None
            if measure and self.shared:
                measured = self.measure_grads(loss_rl, repr_losses["total"])
            weight = self.repr_weight(measured)
            loss = loss + weight * repr_losses["total"]
            if measured is not None:
                for module in self.shared:
                    n_rl, n_repr = measured[f"rl_{module}"], measured[f"repr_{module}"]
                    stats[f"grad_rl_{module}"] = n_rl
                    stats[f"grad_repr_{module}"] = n_repr
                    if f"cos_{module}" in measured:
                        stats[f"grad_cos_{module}"] = measured[f"cos_{module}"]
                    if n_rl + weight * n_repr > 0:
                        stats[f"grad_rl_share_{module}"] = n_rl / (n_rl + weight * n_repr)
            stats["repr_weight"] = torch.tensor(weight, dtype=torch.float64)
            stats.update(
                loss_repr=repr_losses["total"],
                loss_ae=repr_losses["ae"],
                loss_pred=repr_losses["pred"],
                loss_rew=repr_losses["rew"],
            )
        if inject_nan:
            loss = loss * torch.nan
        t1 = time.perf_counter()
        if not torch.isfinite(loss):
            raise DivergenceError(f"non-finite loss {loss.item()} (loss_rl {loss_rl.item()})")
        self.optimiser.zero_grad(set_to_none=True)
        loss.backward()
        t2 = time.perf_counter()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.params, cfg.grad_clip, foreach=True)
        self.optimiser.step()
        t3 = time.perf_counter()
        self.timings["forward"] += t1 - t0
        self.timings["backward"] += t2 - t1
        self.timings["total"] += t3 - t0
        out = {k: float(v.detach()) for k, v in stats.items()}
        out["loss"] = float(loss.detach())
        out["grad_norm"] = float(grad_norm) if math.isfinite(float(grad_norm)) else float("nan")
        out["scheduled_rate"] = float(rate(online.channel.scheduled[:, :-1], filled))
        scores = online.channel.scores
        if scores is not None:  # the scale the straight-through surrogate sees (its temperature is absolute)
            with torch.no_grad():
                c, m = scores[:, :-1].double(), filled.double()
                denom = m.sum().clamp_min(1.0)
                out["score_abs"] = float((c.abs().mean(-1) * m).sum() / denom)
                out["score_spread"] = float((c.std(-1, unbiased=False) * m).sum() / denom)
        return out
