"""The replay slot: ``BUFFERS`` (the config value ``buffer`` -> class), built by ``buffer_from_config``.

``EpisodeBuffer`` ("uniform") is pymarl's EpisodeBatch/ReplayBuffer as preallocated NumPy arrays. Episodes are
stored whole, padded to the environment's episode limit L: observation-like fields have L + 1 steps (the last
one is the bootstrap observation), transition fields have L. Sampling draws `batch_size` distinct episodes
uniformly from the stored ones (FIFO capacity) and cuts the batch to its longest episode.

What a buffer declares: ``from_config(cfg, spec, seed)``; ``new_episode_arrays``, ``add``, ``can_sample``,
``sample`` (a ``Batch`` whose ``index`` names the sampled slots), ``state_dict`` / ``load_state_dict`` (the
checkpoint: tensors only); and ``wants_priorities``. A buffer that samples by priority sets it: after each update
the trainer then passes back the learner's priority of every sampled episode (``Learner.update(...,
priorities=True)`` leaves them in ``learner.priorities``) through ``update_priorities(batch.index, priorities)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from mask.parts import lookup

if TYPE_CHECKING:
    from mask.config import RunConfig
    from mask.envs import EnvSpec

# field name -> (steps: "obs" = L + 1 observation-like steps, "tr" = L transitions; dtype)
_FIELDS = {
    "obs": ("obs", np.float32),
    "state": ("obs", np.float32),
    "avail": ("obs", np.bool_),
    "noise": ("obs", np.float32),  # channel noise (erasure draw, random-K keys), replayed exactly
    "actions": ("obs", np.int64),  # step L is padding so that actions align with observations
    "reward": ("tr", np.float32),
    "terminated": ("tr", np.bool_),  # ends the bootstrap (true terminal, or time-out if not bootstrapped)
    "filled": ("tr", np.bool_),
}


@dataclass
class Batch:
    """A sampled batch as torch tensors: [B, T+1, ...] for observation-like fields, [B, T] for transitions."""

    obs: torch.Tensor
    state: torch.Tensor
    avail: torch.Tensor
    noise: torch.Tensor
    actions: torch.Tensor
    reward: torch.Tensor
    terminated: torch.Tensor
    filled: torch.Tensor
    index: np.ndarray | None = None  # the buffer slots sampled (for update_priorities)


class EpisodeBuffer:
    """Uniform replay of whole episodes (FIFO capacity)."""

    wants_priorities = False  # uniform sampling: the learner computes no priorities

    @classmethod
    def from_config(cls, cfg: RunConfig, spec: EnvSpec, seed: int) -> EpisodeBuffer:
        return cls(
            cfg.buffer_size,
            spec.episode_limit,
            spec.n_agents,
            spec.obs_dim,
            spec.state_dim,
            spec.n_actions,
            seed,
        )

    def __init__(
        self,
        capacity: int,
        episode_limit: int,
        n_agents: int,
        obs_dim: int,
        state_dim: int,
        n_actions: int,
        seed: int,
    ):
        self.capacity, self.limit = capacity, episode_limit
        shapes = {
            "obs": (n_agents, obs_dim),
            "state": (state_dim,),
            "avail": (n_agents, n_actions),
            "noise": (n_agents, 2),
            "actions": (n_agents,),
            "reward": (),
            "terminated": (),
            "filled": (),
        }
        self.data = {
            name: np.zeros((capacity, episode_limit + (1 if steps == "obs" else 0), *shapes[name]), dtype)
            for name, (steps, dtype) in _FIELDS.items()
        }
        self.lengths = np.zeros(capacity, np.int64)
        self.size = 0  # episodes stored
        self.next = 0  # slot the next episode goes to
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 0xB0FF]))

    def new_episode_arrays(self, num: int) -> dict[str, np.ndarray]:
        """Scratch arrays for `num` episodes in progress (same layout as one stored episode each)."""
        return {name: np.zeros((num, *arr.shape[1:]), arr.dtype) for name, arr in self.data.items()}

    def add(self, episode: dict[str, np.ndarray], length: int) -> None:
        """Store one finished episode (arrays shaped like one slot; steps beyond `length` are ignored)."""
        slot = self.next
        for name, arr in self.data.items():
            arr[slot] = 0
            steps = length + 1 if _FIELDS[name][0] == "obs" else length
            arr[slot, :steps] = episode[name][:steps]
        self.lengths[slot] = length
        self.next = (self.next + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def can_sample(self, batch_size: int) -> bool:
        return self.size >= batch_size

    def sample(self, batch_size: int) -> Batch:
        idx = self.rng.choice(self.size, size=batch_size, replace=False)
        t = int(self.lengths[idx].max())
        out = {}
        for name, arr in self.data.items():
            steps = t + 1 if _FIELDS[name][0] == "obs" else t
            out[name] = torch.from_numpy(np.ascontiguousarray(arr[idx, :steps]))
        return Batch(**out, index=idx)

    def update_priorities(self, index: np.ndarray, priorities: np.ndarray) -> None:
        """The learner's priorities of the episodes in slots ``index`` (unused by uniform sampling)."""

    # -- checkpointing (tensors only, so that torch.load(weights_only=True) reads it) -------------------
    def state_dict(self) -> dict:
        n = self.size
        # Store the occupied slots only; slot order is kept so FIFO replacement continues identically.
        return {
            "data": {k: torch.from_numpy(v[:n].copy()) for k, v in self.data.items()},
            "lengths": torch.from_numpy(self.lengths[:n].copy()),
            "size": n,
            "next": self.next,
            "rng": rng_state(self.rng),
        }

    def load_state_dict(self, state: dict) -> None:
        n = int(state["size"])
        for k, v in state["data"].items():
            self.data[k][:n] = v.numpy()
        self.lengths[:n] = state["lengths"].numpy()
        self.size, self.next = n, int(state["next"])
        self.rng = rng_from_state(state["rng"])


# The replay slot: config value -> class (one line per buffer; docs/ARCHITECTURE.md, "Adding a part").
BUFFERS: dict[str, type[EpisodeBuffer]] = {"uniform": EpisodeBuffer}


def buffer_from_config(cfg: RunConfig, spec: EnvSpec, seed: int) -> EpisodeBuffer:
    """The replay buffer ``cfg.buffer`` names, for an environment of ``spec``; an unknown name is an error."""
    return lookup(BUFFERS, "buffer", cfg.buffer).from_config(cfg, spec, seed)


def rng_state(rng: np.random.Generator) -> dict:
    """A NumPy generator's state as plain ints/strings (PCG64 state ints exceed int64: kept as strings)."""
    s = rng.bit_generator.state
    return {
        "bit_generator": s["bit_generator"],
        "state": str(s["state"]["state"]),
        "inc": str(s["state"]["inc"]),
        "has_uint32": int(s["has_uint32"]),
        "uinteger": int(s["uinteger"]),
    }


def rng_from_state(d: dict) -> np.random.Generator:
    rng = np.random.default_rng()
    rng.bit_generator.state = {
        "bit_generator": d["bit_generator"],
        "state": {"state": int(d["state"]), "inc": int(d["inc"])},
        "has_uint32": int(d["has_uint32"]),
        "uinteger": int(d["uinteger"]),
    }
    return rng
