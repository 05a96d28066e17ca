"""Checkpoint files: where a run's checkpoint lives, and how it is written and read.

A checkpoint is a dict of tensors and plain Python only (``Trainer.state_dict``), so that it loads with
``torch.load(weights_only=True)``; NumPy arrays travel as ``{"dtype", "data"}`` (``to_tensor`` /
``from_tensor``, uint64 through an int64 view). It is written atomically (a temporary file in the same folder,
then ``os.replace``), so a run killed while saving keeps its previous checkpoint.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mask import tracking

CHECKPOINT_VERSION = 1
CHECKPOINT_NAME = "checkpoint.pt"


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be read or does not belong to this run."""


def checkpoint_dir(experiment: str, key: str) -> Path:
    """``runs/checkpoints/<experiment>/<run key>/``; a name that is not a plain folder name
    (``tracking.check_name``) is refused, so nothing is ever written outside ``runs/``."""
    return tracking.home_path(
        "checkpoints", tracking.check_name(experiment), tracking.check_name(key, "run key")
    )


def to_tensor(a: np.ndarray) -> dict:
    """A NumPy array as ``{"dtype", "data"}`` with a tensor ``data`` (uint64 as an int64 view)."""
    a = np.ascontiguousarray(a)
    if a.dtype == np.uint64:
        return {"dtype": "uint64", "data": torch.from_numpy(a.view(np.int64).copy())}
    return {"dtype": str(a.dtype), "data": torch.from_numpy(a.copy())}


def from_tensor(d: dict) -> np.ndarray:
    """The inverse of ``to_tensor``."""
    a = d["data"].numpy()
    return a.view(np.uint64).copy() if d["dtype"] == "uint64" else a.copy()


def load_checkpoint(path: Path) -> dict:
    """The checkpoint dict at ``path``; raises CheckpointError for a corrupt file or an unknown format."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises several types for truncated / garbage files
        raise CheckpointError(
            f"checkpoint {path} is corrupt or unreadable ({type(exc).__name__}: {exc}); "
            f"delete it to restart the run from scratch"
        ) from None
    if not isinstance(state, dict) or state.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(
            f"checkpoint {path} has an unknown format (expected version {CHECKPOINT_VERSION})"
        )
    return state


def atomic_save(obj: Any, path: Path) -> None:
    """``torch.save(obj, path)`` through a temporary file in the same folder: ``path`` is never half-written."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    os.close(fd)
    try:
        torch.save(obj, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
