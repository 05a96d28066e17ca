"""Validation of environment parameters: every failure is a ``ValueError`` that names the parameter."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np


def merge(env: str, defaults: Mapping[str, Any], given: Mapping[str, Any], hints: Mapping[str, str]) -> dict:
    """``defaults`` updated by ``given``; an unknown keyword raises (with a hint for common mistakes)."""
    unknown = sorted(set(given) - set(defaults))
    if unknown:
        hint = "".join(f" ({hints[k]})" for k in unknown if k in hints)
        raise ValueError(
            f"{env}: unknown parameter(s) {unknown}; valid parameters are {sorted(defaults)}{hint}"
        )
    return {**defaults, **given}


def _is_int(x: Any) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


def positive_int(env: str, name: str, value: Any) -> int:
    if not _is_int(value) or int(value) < 1:
        raise ValueError(f"{env}: parameter '{name}' must be a positive int, got {value!r}")
    return int(value)


def int_list(env: str, name: str, value: Any, minimum: int) -> list[int]:
    if isinstance(value, (str, bytes)) or (not isinstance(value, Sequence) and not hasattr(value, "tolist")):
        raise ValueError(f"{env}: parameter '{name}' must be a list of ints, got {value!r}")
    items = list(value.tolist() if hasattr(value, "tolist") else value)
    if not items:
        raise ValueError(f"{env}: parameter '{name}' must not be empty")
    for x in items:
        if not _is_int(x) or int(x) < minimum:
            raise ValueError(f"{env}: parameter '{name}' must hold ints >= {minimum}, got {x!r} in {items}")
    return [int(x) for x in items]


def finite_float(env: str, name: str, value: Any) -> float:
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{env}: parameter '{name}' must be a number, got {value!r}") from None
    if isinstance(value, bool) or not math.isfinite(f):
        raise ValueError(f"{env}: parameter '{name}' must be a finite number, got {value!r}")
    return f


def choice(env: str, name: str, value: Any, options: Sequence[str]) -> str:
    if value not in options:
        raise ValueError(f"{env}: parameter '{name}' must be one of {list(options)}, got {value!r}")
    return value
