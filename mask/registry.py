"""The flat algorithm registry.

An algorithm is a short declaration (`AlgorithmSpec`) of which shared part fills each slot of the
architecture (channel, encoder with its representation loss, per-agent head, mixer, risk measure) plus its own
hyperparameters. There is one training loop for all of them. Adding an algorithm means adding one declaration
module and naming it in `_MODULES`; nothing else changes.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any

# Modules holding one declaration each (imported lazily so that `import mask` does not import them at start).
# The baselines are `mask.baselines` (the repository's baselines/ folder; see mask/__init__.py and pyproject).
_MODULES = (
    "mask.algorithm",
    "mask.baselines.qmix",
    "mask.baselines.riskq",
    "mask.baselines.masia",
    "mask.baselines.random_k",
)


@dataclass(frozen=True)
class AlgorithmSpec:
    """Which part fills each slot, the algorithm's own defaults, and where it comes from."""

    name: str
    channel: str  # "none" | "all" | "asig" | "random"
    encoder: bool  # MASIA attention aggregator + L_repr
    head: str  # "q" | "qr" | "iqn"
    mixer: str  # "qmix" | "riskq" | "mask"
    risk: str  # "neutral" | "cvar" | "wang" | "cpw"
    risk_param: float = 1.0
    defaults: dict[str, Any] = field(default_factory=dict)  # RunConfig overrides for every environment
    env_defaults: dict[str, dict[str, Any]] = field(default_factory=dict)  # per-environment overrides
    source: str = ""  # paper and code the declaration follows
    deviations: tuple[str, ...] = ()  # every deliberate difference from the original code
    uses_k: bool = False  # whether K (the channel access constraint) means anything for it

    def slots(self) -> dict[str, Any]:
        return {
            "channel": self.channel,
            "encoder": self.encoder,
            "head": self.head,
            "mixer": self.mixer,
            "risk": self.risk,
            "risk_param": self.risk_param,
        }


# The settings EPyMARL's qmix.yaml and MASIA's masia.yaml share (spec algorithms.md 1.5 and 3.6).
EPYMARL_DEFAULTS: dict[str, Any] = {
    "optimizer": "adam",
    "lr": 5e-4,
    "td_lambda": 0.0,
    "standardise_rewards": True,
    "epsilon_anneal_steps": 50_000,
    "target_update_interval": 200,
    "target_update_unit": "updates",
    "obs_last_action": False,
}

_REGISTRY: dict[str, AlgorithmSpec] = {}


def register(spec: AlgorithmSpec) -> AlgorithmSpec:
    if spec.name in _REGISTRY and _REGISTRY[spec.name] != spec:
        raise ValueError(f"algorithm '{spec.name}' is registered twice")
    _REGISTRY[spec.name] = spec
    return spec


def _load() -> None:
    for module in _MODULES:  # cheap once imported (sys.modules)
        importlib.import_module(module)


def names() -> tuple[str, ...]:
    _load()
    return tuple(_REGISTRY)


def get(name: str) -> AlgorithmSpec:
    _load()
    if name not in _REGISTRY:
        raise KeyError(f"unknown algorithm '{name}'; registered: {', '.join(_REGISTRY)}")
    return _REGISTRY[name]
