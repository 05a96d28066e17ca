"""Reference targets for the tests: pymarl2's TD(lambda) recursion and the one-step target, written as the
originals do (spec algorithms.md §1.3-1.4, hijkzzz/pymarl2 ``utils/rl_utils.py`` ``build_td_lambda_targets``).
The learner's own targets are ``mask.learner.lambda_returns`` (a fused backward scan); these are its oracle."""

from __future__ import annotations

import torch


def _trail(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """Append singleton axes to x [B, T] so it broadcasts against like [B, T, ...]."""
    return x.reshape(x.shape + (1,) * (like.dim() - x.dim()))


def one_step_targets(
    rewards: torch.Tensor, terminated: torch.Tensor, target: torch.Tensor, gamma: float
) -> torch.Tensor:
    """y_t = r_t + gamma (1 - term_t) target_{t+1}: rewards, terminated [B, T], target [B, T+1, (Nq')]."""
    nxt = target[:, 1:]
    return _trail(rewards, nxt) + gamma * (1 - _trail(terminated.float(), nxt)) * nxt


def td_lambda_targets(
    rewards: torch.Tensor,
    terminated: torch.Tensor,
    mask: torch.Tensor,
    target: torch.Tensor,
    gamma: float,
    lam: float,
) -> torch.Tensor:
    """pymarl2 ``build_td_lambda_targets``: G_T = target_T (1 - sum_t term_t); for t = T-1..0:
    G_t = lam gamma G_{t+1} + mask_t [r_t + (1 - lam) gamma (1 - term_t) target_{t+1}]. Returns G_{0..T-1}.

    rewards, terminated, mask [B, T]; target [B, T+1, (Nq')] -> [B, T, (Nq')].
    """
    steps = rewards.shape[1]
    r, term, m = (_trail(x.float(), target) for x in (rewards, terminated, mask))
    g = target[:, steps] * (1 - term.sum(1))
    out = []
    for t in range(steps - 1, -1, -1):
        g = lam * gamma * g + m[:, t] * (r[:, t] + (1 - lam) * gamma * (1 - term[:, t]) * target[:, t + 1])
        out.append(g)
    return torch.stack(out[::-1], dim=1)
