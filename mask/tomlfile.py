"""The declared files (TOML in ``studies/``): where they live, reading one, and the pieces every kind shares.

The kinds: experiment files (``mask.experiments``), robustness files (``mask.robustness``), study files
(``mask.study``) and the profiles (``studies/profiles.toml``, ``mask.profiles``). Each kind raises its own
subclass of ``FileError``; every message names the file and the offending entry.
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path
from typing import Any


class FileError(ValueError):
    """A bad declared file or request: the message names the file and the offending entry."""


def source_root() -> Path | None:
    """The repository checkout this package runs from (``pyproject.toml`` beside ``mask/``), or None for an
    installed package."""
    root = Path(__file__).resolve().parents[1]
    return root if (root / "pyproject.toml").is_file() and (root / "studies").is_dir() else None


def studies_dir() -> Path:
    """The declared files: the repository's ``studies/`` folder in a source checkout, the package data
    ``mask/studies/`` in an installed wheel (pyproject: package-dir ``mask.studies = "studies"``)."""
    root = source_root()
    return root / "studies" if root is not None else Path(__file__).resolve().parent / "studies"


def find_file(
    name: str | os.PathLike, error: type[FileError] = FileError, what: str = "experiment file"
) -> Path:
    """A path as given (relative to the working directory), else a name inside ``studies_dir()``; a path
    ``studies/<file>`` names the packaged file when there is no such file here (an installed package)."""
    p = Path(name).expanduser()
    candidates = [p, studies_dir() / p, studies_dir() / (str(p) + ".toml")]
    if len(p.parts) > 1 and p.parts[0] == "studies":
        rest = Path(*p.parts[1:])
        candidates += [studies_dir() / rest, studies_dir() / (str(rest) + ".toml")]
    for c in candidates:
        if c.is_file():
            return c.resolve()
    known = ", ".join(sorted(f.name for f in studies_dir().glob("*.toml")))
    raise error(f"no such {what}: {str(name)!r} (looked in . and {studies_dir()}; known: {known})")


def read(path: Path, error: type[FileError] = FileError) -> dict[str, Any]:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{path}: not valid TOML: {exc}") from None


def flatten(table: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """TOML dotted keys (``env.n_groups = 3``) parse as nested tables: flatten them back to ``env.n_groups``
    (a table under ``env_params`` stays a table)."""
    out: dict[str, Any] = {}
    for k, v in table.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and key != "env_params":
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


def seeds(value: Any, where: str, error: type[FileError] = FileError) -> list[int]:
    """``seeds``: an integer or a non-empty list of distinct integers."""
    vals = value if isinstance(value, list) else [value]
    if not vals or not all(isinstance(v, int) and not isinstance(v, bool) for v in vals):
        raise error(f"{where}: 'seeds' must be an integer or a non-empty list of integers, got {value!r}")
    if len(set(vals)) != len(vals):
        raise error(f"{where}: 'seeds' has duplicates: {value!r}")
    return list(vals)
