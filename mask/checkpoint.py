"""Checkpoint files: where a run's checkpoint lives, and how it is written and read.

A checkpoint is a dict of tensors and plain Python only (``Trainer.state_dict``), so that it loads with
``torch.load(weights_only=True)``; NumPy arrays travel as ``{"dtype", "data"}`` (``to_tensor`` /
``from_tensor``, uint64 through an int64 view). It is written atomically (a temporary file in the same folder,
then ``os.replace``), so a run killed while saving keeps its previous checkpoint.

Checksums (``save_checkpoint``): torch reads a file with bytes overwritten in the middle without complaint, and
a run resumed from it trains on garbage. So a run's folder keeps ``checkpoint.pt``, the one before it
(``checkpoint.prev.pt``) and ``checkpoint.sha256`` (``sha256sum`` format) with the SHA-256 of both, computed
from the bytes as written. A save writes the new file under a temporary name, moves the current file to
``checkpoint.prev.pt`` (if it still matches its checksum; a damaged one is dropped), records both digests
(atomically), then renames the new file into place; a kill at any point leaves a file whose digest is
recorded. A file is good when its digest is one the sums file records. ``resume_state`` reads the newest good
file, and for a damaged one raises one line offering the previous checkpoint or a fresh start. A folder
without a sums file (written before checksums were kept) is read unverified, as before.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mask import paths

CHECKPOINT_VERSION = 1
CHECKPOINT_NAME = "checkpoint.pt"
PREVIOUS_NAME = "checkpoint.prev.pt"  # the checkpoint before the newest one, kept for a damaged newest
SUMS_NAME = "checkpoint.sha256"  # "<sha256>  <file name>" per kept checkpoint
# What a resume reads: the newest good file, the previous one, or nothing (a fresh start).
RESUME_CHOICES = ("latest", "previous", "none")


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be read or does not belong to this run."""


def checkpoint_dir(experiment: str, key: str) -> Path:
    """``runs/checkpoints/<experiment>/<run key>/``; a name that is not a plain folder name
    (``paths.check_name``) is refused, so nothing is ever written outside ``runs/``."""
    return paths.home_path("checkpoints", paths.check_name(experiment), paths.check_name(key, "run key"))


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


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_sums(folder: Path) -> dict[str, str] | None:
    """file name -> recorded SHA-256 of the checkpoints in ``folder``; None if no sums file exists."""
    try:
        text = (folder / SUMS_NAME).read_text()
    except FileNotFoundError:
        return None
    except OSError:
        return {}
    out = {}
    for line in text.splitlines():
        parts = line.split()
        if len(parts) == 2 and len(parts[0]) == 64:
            out[parts[1]] = parts[0]
    return out


def _write_sums(folder: Path, sums: dict[str, str]) -> None:
    tmp = folder / (SUMS_NAME + ".tmp")
    tmp.write_text("".join(f"{digest}  {name}\n" for name, digest in sorted(sums.items())))
    os.replace(tmp, folder / SUMS_NAME)


def verify(path: Path) -> bool | None:
    """True if ``path``'s digest is one its folder's sums file records, False if not (damaged), None if the
    folder has no sums file (written before checksums were kept: nothing to check against)."""
    sums = read_sums(path.parent)
    if sums is None:
        return None
    return file_sha256(path) in set(sums.values())


def save_checkpoint(state: dict, path: Path) -> None:
    """Save ``state`` as the newest checkpoint ``path``, keeping the previous good one and both checksums (see
    the module doc for the order of the steps and why every interruption leaves a good file)."""
    folder = path.parent
    folder.mkdir(parents=True, exist_ok=True)
    prev = folder / PREVIOUS_NAME
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=path.name, suffix=".tmp")
    os.close(fd)
    try:
        torch.save(state, tmp)
        digest = file_sha256(Path(tmp))
        sums = read_sums(folder) or {}
        kept = {}
        if path.exists():
            current = file_sha256(path)
            if current in set(sums.values()) or not sums:  # good (or from before checksums): it becomes prev
                os.replace(path, prev)
                kept[PREVIOUS_NAME] = current
            else:  # damaged: dropped, the previous good file stays
                path.unlink()
        if PREVIOUS_NAME not in kept and prev.exists() and sums.get(PREVIOUS_NAME):
            kept[PREVIOUS_NAME] = sums[PREVIOUS_NAME]
        _write_sums(folder, {**kept, path.name: digest})
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def resume_state(path: Path, source: str = "latest") -> dict | None:
    """The checkpoint a run resumes from, or None (no checkpoint: a fresh start). ``source``: ``latest`` (the
    newest good file: ``path``, or the previous one if ``path`` is missing, as after a kill between the two
    renames), ``previous`` (``checkpoint.prev.pt``), ``none`` (start afresh). A damaged file is one
    CheckpointError line saying what can be done instead."""
    if source not in RESUME_CHOICES:
        raise CheckpointError(f"unknown checkpoint choice {source!r}; use one of {', '.join(RESUME_CHOICES)}")
    if source == "none":
        return None
    prev = path.parent / PREVIOUS_NAME
    if source == "previous":
        if not prev.exists():
            raise CheckpointError(f"there is no previous checkpoint {prev} to resume from")
        if verify(prev) is False:
            raise CheckpointError(
                f"the previous checkpoint {prev} is corrupt too (its SHA-256 is not the one recorded when it was "
                "written): start afresh with --from-checkpoint none"
            )
        return load_checkpoint(prev)
    if not path.exists():
        return load_checkpoint(prev) if prev.exists() and verify(prev) else None
    if verify(path) is False:
        offer = (
            f"resume from the previous checkpoint ({prev.name}, good) with --from-checkpoint previous, or start "
            "afresh with --from-checkpoint none"
            if prev.exists() and verify(prev)
            else "start afresh with --from-checkpoint none (there is no good previous checkpoint)"
        )
        raise CheckpointError(
            f"checkpoint {path} is corrupt or unreadable: its SHA-256 is not the one recorded when it was "
            f"written (damaged on disk since); {offer}"
        )
    return load_checkpoint(path)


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
