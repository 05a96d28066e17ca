"""Counter-based random numbers for the batched environment cores.

Every environment copy owns a 64-bit ``key`` and a 64-bit ``counter``. Draw number ``n`` of a copy is
``splitmix64_mix(key + n * GOLDEN)``: the SplitMix64 sequence started at ``key``. A copy's stream therefore
depends only on its own key and counter, never on the batch size or on the other copies, and drawing for
B copies at once is a handful of vectorised ``uint64`` operations (a per-copy ``numpy.random.Generator``
looped in Python would dominate the step time at B = 1024).

Seeding (ARCHITECTURE.md section 1): a copy seeded with the integer ``s`` gets ``key = mix(s mod 2**64)``.
An int seed for B copies is expanded by :func:`copy_seeds`: copy 0 gets ``s`` itself (so ``num_envs = 1``
and the PettingZoo face agree), copy ``b > 0`` gets a seed hashed from ``(s, b)``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

_MASK64 = (1 << 64) - 1
GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_TWO_POW_M53 = 2.0**-53


def mix64(z: np.ndarray) -> np.ndarray:
    """SplitMix64 finaliser on a ``uint64`` array (wrapping arithmetic; arrays never warn on overflow)."""
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


def copy_seeds(seed: int | Sequence[int], num_envs: int) -> list[int]:
    """Per-copy integer seeds: a sequence is taken as given, an int ``s`` becomes ``[s, h(s,1), h(s,2), ...]``."""
    if isinstance(seed, (int, np.integer)):
        s = int(seed)
        if num_envs == 1:
            return [s]
        base = mix64(np.array([s & _MASK64], dtype=np.uint64))
        derived = mix64(base + np.arange(1, num_envs, dtype=np.uint64) * GOLDEN)
        return [s] + [int(d) for d in derived]
    seeds = [int(s) for s in seed]
    if len(seeds) != num_envs:
        raise ValueError(f"seed: expected an int or {num_envs} ints (one per copy), got {len(seeds)}")
    return seeds


def keys_from_seeds(seeds: Sequence[int]) -> np.ndarray:
    """The ``uint64`` key of each copy from its integer seed."""
    return mix64(np.array([s & _MASK64 for s in seeds], dtype=np.uint64))


def entropy_keys(num_envs: int) -> np.ndarray:
    """Fresh keys from OS entropy (used until the first seeded reset)."""
    return np.random.SeedSequence().generate_state(num_envs, dtype=np.uint64)


def uniform(key: np.ndarray, counter: np.ndarray, n: int) -> np.ndarray:
    """``[len(key), n]`` float64 draws in [0, 1) (top 53 bits) at positions ``counter .. counter+n-1``.

    The caller advances ``counter`` by ``n``.
    """
    offsets = _OFFSETS.get(n)
    if offsets is None:
        offsets = _OFFSETS[n] = np.arange(n, dtype=np.uint64) * GOLDEN
    bits = mix64((key + counter * GOLDEN)[:, None] + offsets)
    return (bits >> _S11).astype(np.float64) * _TWO_POW_M53


_OFFSETS: dict[int, np.ndarray] = {}  # n -> [0, 1, ..., n-1] * GOLDEN
