"""Where the project's files live, and which names may become folders there.

* ``project_home()`` is ``$MASK_HOME`` if set, else the current working directory; ``runs_dir()`` is
  ``project_home() / "runs"``: the MLflow store, checkpoints, leases and the Optuna storage are below it.
* ``check_name`` accepts an experiment name, run key or profile only if it can be a folder or file name, and
  ``home_path`` refuses any path that would lead outside ``runs_dir()``.
"""

from __future__ import annotations

import os
import re
from pathlib import Path


class BadNameError(ValueError):
    """An experiment name that cannot be used as a folder name (it becomes runs/checkpoints/<name>/)."""


# An experiment name becomes a folder (runs/checkpoints/<experiment>/): letters, digits, '_', '-', '.', starting
# with a letter or digit, at most 100 characters, no '..'.
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,99}")


def check_name(name: object, what: str = "experiment name", under: str = "runs/") -> str:
    """``name`` if it is a usable experiment name (or run key, budget: any name that becomes a folder or a file
    under ``under``), else BadNameError saying what is allowed."""
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name) or ".." in name:
        raise BadNameError(
            f"bad {what} {name!r}: use 1-100 letters, digits, '_', '-' or '.', starting with a letter or digit "
            f"(no path separators, no '..'): it becomes a folder under {under}"
        )
    return name


def home_path(*parts: str) -> Path:
    """``runs_dir() / parts...``, refusing anything that would lead outside ``runs_dir()`` (checked on the
    normalised path, so that a symlink the user made inside runs/, e.g. checkpoints on another disk, still works)."""
    base = runs_dir()
    path = Path(os.path.normpath(base.joinpath(*parts)))
    if not path.is_relative_to(base) or any(not p or p in (".", "..") for p in parts):
        raise BadNameError(f"path {'/'.join(parts)!r} would leave {base}")
    return path


def project_home() -> Path:
    """``$MASK_HOME`` if set, else the current working directory (absolute)."""
    home = os.environ.get("MASK_HOME")
    return Path(home).expanduser().resolve() if home else Path.cwd().resolve()


def under_home(path: str | os.PathLike) -> str | None:
    """``path`` relative to ``project_home()`` (POSIX), taken as written (made absolute, symlinks kept), else
    resolved; None when it is outside."""
    home = project_home()
    for p in (Path(os.path.abspath(Path(path).expanduser())), Path(path).expanduser().resolve()):
        if p.is_relative_to(home):
            return p.relative_to(home).as_posix()
    return None


def shown_path(path: str | os.PathLike) -> str:
    """``path`` as written into tags and exported files: relative to ``project_home()`` when it is inside (the
    same text on every machine that has the checkout), else absolute."""
    rel = under_home(path)
    return rel if rel is not None else os.path.abspath(Path(path).expanduser())


def runs_dir() -> Path:
    return project_home() / "runs"
