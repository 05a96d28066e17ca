"""The optimiser slot: ``OPTIMIZERS`` (the config value ``optimizer`` -> a constructor taking the parameters and
the run config). One fused kernel (Adam) / multi-tensor ops (RMSprop) instead of ~10 ops per parameter tensor:
the same update rule (foreach is bitwise equal to the per-tensor loop, fused Adam equal to ~1 ulp)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from mask.config import RunConfig


def _adam(params, cfg: RunConfig) -> torch.optim.Optimizer:
    return torch.optim.Adam(params, lr=cfg.lr, fused=True)


def _rmsprop(params, cfg: RunConfig) -> torch.optim.Optimizer:
    return torch.optim.RMSprop(params, lr=cfg.lr, alpha=cfg.rmsprop_alpha, eps=cfg.optim_eps, foreach=True)


OPTIMIZERS = {"adam": _adam, "rmsprop": _rmsprop}
