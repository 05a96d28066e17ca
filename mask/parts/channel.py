"""The communication channel: who transmits its observation this step, the erasure model and the accounting.

Spec: docs/ALGORITHMS.md §5 (straight-through estimators) and §6 (A-SIG: scorer, central arbiter,
top-K); paper §"Arbiter-Assisted Semantic Information Gating". New code: no public repository implements A-SIG.

Kinds (the slot's registry ``CHANNELS``, name -> class, at the end of the module): "none" (nobody transmits;
QMIX, RiskQ), "all" (everybody; MASIA), "asig" (learned scores, central top-K arbiter, straight-through gradient;
MASK), "random" (K agents drawn uniformly each step; Random-K baseline). Each class declares ``needs_encoder``
(its gate feeds the encoder; ``mask.config`` checks it), ``access(k, n_agents)`` (the K it schedules) and
``from_config``.

Erasure: each agent's control signal reaches the arbiter with probability ``erasure_p``; an erased score arrives
as 0 and is ranked as 0 (so it can outrank a negative score), and an erased agent cannot transmit even if it is
selected. "all" and "random" apply the same rule to their (score-less) control signal.

All channel randomness comes in as ``noise`` [..., N, 2] of U(0, 1): column 0 is the erasure draw (delivered =
u < p), column 1 the random-K keys ("random") or the Gumbel uniforms ("asig" with ste="gumbel", training mode
only). The trainer stores the noise in replay, so masks are recomputed exactly from replayed sequences.
Decision: the Gumbel perturbation is taken from column 1 rather than from a separate generator, so that the
subset explored while acting is the one the learner recomputes. ``noise`` may be None when nothing random is
used (p = 1 and no random keys / Gumbel noise needed).

Ties are broken deterministically in favour of the lower agent index (stable descending sort, not torch.topk),
so exactly K agents are granted access: the paper's b_i = 1[c_i >= Rank_K(c)] with ties resolved by index.
Scores are computed in float64 and rounded to float32 (``ASIGChannel.score``) so that the schedule depends on
the observations and the weights only, never on the batch shape or the BLAS path.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import nn

from mask.parts import lookup

if TYPE_CHECKING:
    from mask.config import RunConfig

STE_KINDS = ("identity", "sigmoid", "gumbel")
STE_SCALES = ("absolute", "spread")  # the sigmoid surrogate's width: T, or T times the scores' spread
_EPS = 1e-6
_SPREAD_FLOOR = 1e-3  # width floor of scale="spread" when every received score is (nearly) equal


@dataclass
class ChannelOut:
    """gate [..., N] float: forward value exactly ``transmit`` (0/1), backward the STE gradient (asig only);
    transmit = scheduled & delivered; scheduled: granted by the arbiter; scores [..., N] as produced by the
    scorer (asig) else None; delivered: the control signal survived erasure."""

    gate: torch.Tensor
    transmit: torch.Tensor
    scheduled: torch.Tensor
    scores: torch.Tensor | None
    delivered: torch.Tensor


def top_k_mask(values: torch.Tensor, k: int) -> torch.Tensor:
    """Bool mask [..., N] of the k largest values along the last axis; ties go to the lower index."""
    order = torch.sort(values, dim=-1, descending=True, stable=True).indices
    mask = torch.zeros(values.shape, dtype=torch.bool, device=values.device)
    return mask.scatter(-1, order[..., :k], True)


class Channel(nn.Module):
    """Base: erasure draw and validation; subclasses decide ``scheduled`` (and asig the gate's gradient)."""

    needs_encoder = True  # the gate selects what the encoder sees (why: ``encoder_reason``)
    encoder_reason = "gates the encoder's input"

    @classmethod
    def access(cls, k: int, n_agents: int) -> int:
        """The K this channel schedules, given the config's K (already resolved from -1 to N)."""
        return k

    @classmethod
    def from_config(cls, cfg: RunConfig, n_agents: int, obs_dim: int) -> Channel:
        return cls(n_agents, cls.access(cfg.k_effective, n_agents), cfg.erasure_p)

    def __init__(self, n_agents: int, k: int, erasure_p: float = 1.0) -> None:
        super().__init__()
        if not 0 <= k <= n_agents:
            raise ValueError(f"channel access K must be in 0..{n_agents} (n_agents), got {k}")
        if not 0.0 <= erasure_p <= 1.0:
            raise ValueError(f"erasure_p is a delivery probability in [0, 1], got {erasure_p}")
        self.n_agents, self.k, self.erasure_p = n_agents, k, erasure_p

    def delivered(self, obs: torch.Tensor, noise: torch.Tensor | None) -> torch.Tensor:
        if noise is None:
            if self.erasure_p < 1.0:
                raise ValueError("erasure_p < 1 needs the channel noise tensor [..., N, 2]")
            return torch.ones(obs.shape[:-1], dtype=torch.bool, device=obs.device)
        if noise.shape != obs.shape[:-1] + (2,):
            raise ValueError(
                f"noise must have shape {tuple(obs.shape[:-1]) + (2,)}, got {tuple(noise.shape)}"
            )
        return noise[..., 0] < self.erasure_p

    def _out(self, scheduled: torch.Tensor, delivered: torch.Tensor) -> ChannelOut:
        transmit = scheduled & delivered
        return ChannelOut(transmit.float(), transmit, scheduled, None, delivered)


class SilentChannel(Channel):
    """ "none": nobody transmits (QMIX, RiskQ)."""

    needs_encoder = False

    @classmethod
    def access(cls, k: int, n_agents: int) -> int:
        return 0

    def forward(self, obs: torch.Tensor, noise: torch.Tensor | None = None) -> ChannelOut:
        delivered = self.delivered(obs, noise)
        return self._out(torch.zeros_like(delivered), delivered)


class BroadcastChannel(Channel):
    """ "all": every agent is scheduled; an erased agent's control signal is lost and it does not transmit."""

    encoder_reason = "broadcasts observations to the encoder"

    @classmethod
    def access(cls, k: int, n_agents: int) -> int:
        return n_agents

    def forward(self, obs: torch.Tensor, noise: torch.Tensor | None = None) -> ChannelOut:
        delivered = self.delivered(obs, noise)
        return self._out(torch.ones_like(delivered), delivered)


class RandomKChannel(Channel):
    """ "random": the K agents with the largest keys noise[..., 1] are scheduled (a uniform K-subset)."""

    def forward(self, obs: torch.Tensor, noise: torch.Tensor | None = None) -> ChannelOut:
        if noise is None:
            raise ValueError("the random-K channel needs the noise tensor [..., N, 2] (column 1: keys)")
        delivered = self.delivered(obs, noise)
        return self._out(top_k_mask(noise[..., 1], self.k), delivered)


class ASIGChannel(Channel):
    """A-SIG: scorer c_i = MLP(o_i) (Linear(d_o, hidden)-ReLU-Linear(hidden, 1)), central top-K arbiter over the
    received scores, hard 0/1 gate in the forward pass, straight-through gradient gate = hard + (s - sg(s)):

    * "identity" (Bengio et al. 2013): s = c.
    * "sigmoid" (default): s = sigmoid((c - t) / T), t = sg(midpoint of the K-th and (K+1)-th largest received
      scores). Bounded and centred on the decision boundary: agents near the cut get the largest gradient, and
      the gradient does not grow with the raw score scale (unlike identity), so it is the default. Its
      temperature is in score units (``scale="absolute"``): once the scores drift thousands apart (Adam's
      normalised steps keep moving weights along a vanishing gradient) the surrogate saturates and the scorer
      stops learning. ``scale="spread"`` divides by sg(std of the received scores over the agents), so T is
      relative to the scores' own spread and the surrogate cannot saturate by scale alone.
    * "gumbel" (ST Gumbel top-K): in training mode c + Gumbel noise (from noise[..., 1]) is ranked and
      s = sum of K successive softmaxes; in eval mode no noise.

    For K = 0 and K = N the arbiter's decision does not depend on the scores at all, so every variant passes
    no gradient (s = 0) rather than an arbitrary surrogate. Erased agents' received score is the constant 0.
    """

    @classmethod
    def from_config(cls, cfg: RunConfig, n_agents: int, obs_dim: int) -> ASIGChannel:
        return cls(
            n_agents,
            obs_dim,
            cls.access(cfg.k_effective, n_agents),
            cfg.erasure_p,
            ste=cfg.ste,
            temperature=cfg.ste_temperature,
            scorer_hidden=cfg.scorer_hidden,
            scale=cfg.ste_scale,
        )

    def __init__(
        self,
        n_agents: int,
        obs_dim: int,
        k: int,
        erasure_p: float = 1.0,
        ste: str = "sigmoid",
        temperature: float = 1.0,
        scorer_hidden: int = 64,
        scale: str = "absolute",
    ) -> None:
        super().__init__(n_agents, k, erasure_p)
        if scale not in STE_SCALES:
            raise ValueError(f"unknown surrogate scale {scale!r}; expected one of {STE_SCALES}")
        self.scale = scale
        if ste not in STE_KINDS:
            raise ValueError(f"unknown straight-through estimator {ste!r}; expected one of {STE_KINDS}")
        if temperature <= 0:
            raise ValueError(f"STE temperature must be > 0, got {temperature}")
        self.ste, self.temperature = ste, temperature
        self.scorer = nn.Sequential(nn.Linear(obs_dim, scorer_hidden), nn.ReLU(), nn.Linear(scorer_hidden, 1))

    def forward(self, obs: torch.Tensor, noise: torch.Tensor | None = None) -> ChannelOut:
        delivered = self.delivered(obs, noise)
        scores = self.score(obs)
        received = torch.where(delivered, scores, torch.zeros_like(scores))
        ranked = received
        if self.ste == "gumbel" and self.training:
            if noise is None:
                raise ValueError("the Gumbel STE in training mode needs the noise tensor (column 1)")
            ranked = received - torch.log(-torch.log(noise[..., 1].clamp(_EPS, 1 - _EPS)))
        scheduled = top_k_mask(ranked.detach(), self.k)
        transmit = scheduled & delivered
        hard = transmit.float()
        if self.k in (0, self.n_agents) or not torch.is_grad_enabled():
            # K = 0 or N: no gradient to pass. Without autograd (acting, the target pass) hard + (s - sg(s)) is
            # hard exactly (s - s = 0 for the finite surrogate), so the surrogate is not computed.
            gate = hard
        else:
            soft = self._surrogate(ranked)
            gate = hard + (soft - soft.detach())
        return ChannelOut(gate, transmit, scheduled, scores, delivered)

    def score(self, obs: torch.Tensor) -> torch.Tensor:
        """c_i = C_omega(o_i) [..., N], a function of the observation and the weights only.

        A float32 ``Linear`` gives two identical observations scores that are equal in one batch shape and one
        ulp apart in another (the BLAS kernel treats rows differently), so acting (B = 1, T = 1) and replay
        ([B, T+1]) could rank tied agents differently. The scorer is therefore evaluated in float64 and the score
        rounded to float32: the batch-shape noise (~1e-16 relative) is far below float32 resolution, so equal
        observations give bit-equal scores on both sides (exact ties then go to the lower index) and scores
        that differ only by float noise become equal. The gradient flows through the casts as usual.
        """
        x = obs.double()
        for layer in self.scorer:
            x = (
                F.linear(x, layer.weight.double(), layer.bias.double())
                if isinstance(layer, nn.Linear)
                else layer(x)
            )
        return x.squeeze(-1).to(obs.dtype)

    def _surrogate(self, c: torch.Tensor) -> torch.Tensor:
        if self.ste == "identity":
            return c
        if self.ste == "sigmoid":
            top = torch.sort(c.detach(), dim=-1, descending=True).values
            threshold = 0.5 * (top[..., self.k - 1] + top[..., self.k])
            width = self.temperature
            if self.scale == "spread":
                width = width * c.detach().std(-1, unbiased=False, keepdim=True).clamp_min(_SPREAD_FLOOR)
            return torch.sigmoid((c - threshold.unsqueeze(-1)) / width)
        alpha, soft = c, torch.zeros_like(c)
        for _ in range(self.k):
            p = torch.softmax(alpha / self.temperature, dim=-1)
            soft = soft + p
            alpha = alpha + torch.log((1 - p).clamp_min(_EPS))
        return soft


# The channel slot: config value -> class (one line per channel; docs/ARCHITECTURE.md, "Adding a part").
CHANNELS: dict[str, type[Channel]] = {
    "none": SilentChannel,
    "all": BroadcastChannel,
    "asig": ASIGChannel,
    "random": RandomKChannel,
}


def channel_from_config(cfg: RunConfig, n_agents: int, obs_dim: int) -> Channel:
    """The channel ``cfg.channel`` names, with the K it schedules (``access``); an unknown name is an error."""
    return lookup(CHANNELS, "channel", cfg.channel).from_config(cfg, n_agents, obs_dim)


def scheduled_rate(out: ChannelOut, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Fraction of (valid step, agent) pairs granted access by the arbiter; ``valid`` [...] masks steps."""
    return rate(out.scheduled, valid)


def communication_rate(out: ChannelOut, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Post-erasure communication rate: fraction of (valid step, agent) pairs that actually transmitted."""
    return rate(out.transmit, valid)


def rate(flags: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Fraction of the (valid step, agent) pairs of ``flags`` [..., N] that are set; ``valid`` [...] masks steps
    (the learner's ``scheduled_rate`` over the replayed steps uses it)."""
    f = flags.float()
    if valid is None:
        return f.mean()
    v = valid.float().unsqueeze(-1).expand_as(f)
    return (f * v).sum() / v.sum().clamp_min(1.0)
