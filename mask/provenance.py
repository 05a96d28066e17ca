"""Provenance of a run: the code's git commit and the versions of the packages it ran with (MLflow tags
``mask.git_commit`` and ``mask.version.<package>``)."""

from __future__ import annotations

import subprocess
import sys
from importlib import metadata
from pathlib import Path

PACKAGES = ("mask-repro", "torch", "numpy", "pettingzoo", "gymnasium", "mlflow", "ray", "optuna")


def git_commit() -> str:
    """HEAD of the checkout this package runs from (``-dirty`` with uncommitted changes to tracked files), or
    ``unknown`` for an installed package or when git is unavailable."""
    root = Path(__file__).resolve().parent.parent
    if not (root / "pyproject.toml").is_file():  # an installed package: not a checkout (site-packages)
        return "unknown"
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10, check=False
        )
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=10,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    if sha.returncode != 0:
        return "unknown"
    return sha.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")


def package_versions() -> dict[str, str]:
    """Python's version and each of ``PACKAGES``' (``not installed`` when missing)."""
    out = {"python": sys.version.split()[0]}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out
