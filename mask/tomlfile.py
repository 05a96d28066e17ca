"""The declared files (TOML in ``studies/``): where they live, reading one, and the pieces every kind shares.

The kinds: experiment files (``mask.experiments``), robustness files (``mask.robustness``), study files
(``mask.study_file``) and the profiles (``studies/profiles.toml``, ``mask.profiles``). Each kind raises its own
subclass of ``FileError``; every message names the file and the offending entry. The checks the kinds share
(allowed and required keys, the ``[profiles.<name>]`` tables, name, table, integer and test-metric values) are
one ``Schema`` per kind.
"""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mask import paths
from mask import schema as tags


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


@dataclass(frozen=True)
class Schema:
    """The shape of one kind of declared file and the checks of its values; every error is ``error`` and names
    the file. ``profile_keys``: the keys a ``[profiles.<name>]`` table may hold (None: any)."""

    kind: str  # "experiment file", "study file", ...
    keys: frozenset[str]  # the allowed top-level keys
    required: tuple[str, ...]
    error: type[FileError] = FileError
    profile_keys: frozenset[str] | None = None

    def load(self, name: str | os.PathLike) -> tuple[Path, dict[str, Any]]:
        """Find and read the file and check its top-level keys."""
        path, data = self.read(name)
        self.check(data, path)
        return path, data

    def read(self, name: str | os.PathLike) -> tuple[Path, dict[str, Any]]:
        path = find_file(name, self.error, self.kind)
        return path, read(path, self.error)

    def check(self, data: dict[str, Any], path: Path) -> None:
        """No unknown top-level key, every required one."""
        unknown = set(data) - self.keys
        if unknown:
            raise self.error(
                f"{path}: unknown top-level key(s) {sorted(unknown)}; allowed: {sorted(self.keys)}"
            )
        for key in self.required:
            if key not in data:
                raise self.error(f"{path}: missing required key '{key}'")

    def table(self, data: dict[str, Any], key: str, path: Path) -> dict[str, Any]:
        """The table ``key`` ({} when absent)."""
        value = data.get(key, {})
        if not isinstance(value, dict):
            raise self.error(f"{path}: '{key}' must be a table")
        return value

    def profiles(self, data: dict[str, Any], path: Path) -> dict[str, dict[str, Any]]:
        """The file's own ``[profiles.<name>]`` tables, each holding only ``profile_keys`` (when set)."""
        value = data.get("profiles", {})
        if not isinstance(value, dict) or not all(isinstance(v, dict) for v in value.values()):
            raise self.error(f"{path}: 'profiles' must be tables ([profiles.<name>])")
        for name, table in value.items():
            bad = set(table) - self.profile_keys if self.profile_keys is not None else set()
            if bad:
                raise self.error(
                    f"{path}: [profiles.{name}] unknown key(s) {sorted(bad)}; allowed: {sorted(self.profile_keys)}"
                )
        return value

    def name(self, data: dict[str, Any], key: str, path: Path) -> str:
        """A non-empty name that becomes a folder (``paths.check_name``)."""
        value = data[key]
        if not isinstance(value, str) or not value.strip():
            raise self.error(f"{path}: '{key}' must be a non-empty string")
        try:
            return paths.check_name(value.strip(), f"'{key}' name")
        except paths.BadNameError as exc:
            raise self.error(f"{path}: {exc}") from None

    def integer(self, value: Any, where: str, minimum: int, what: str) -> int:
        """An integer >= ``minimum`` (not a bool); ``what`` says what it must be in the message."""
        if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
            raise self.error(f"{where} must be {what}, got {value!r}")
        return value

    def test_metrics(self, value: Any, key: str, path: Path) -> list[str]:
        """A list of test metrics (``test/...``)."""
        if not isinstance(value, list) or not all(
            isinstance(m, str) and m.startswith(tags.TEST_PREFIX) for m in value
        ):
            raise self.error(f"{path}: '{key}' must be a list of test metrics ({tags.TEST_PREFIX}...)")
        return list(value)

    def reproduce(self, data: dict[str, Any], path: Path) -> int | None:
        """The file's ``reproduce = <n>``: its place in the paper's manifest (``mask reproduce``), or None."""
        place = data.get("reproduce")
        if place is None:
            return None
        return self.integer(
            place, f"{path}: 'reproduce'", 1, "a positive integer (its place in `mask reproduce`)"
        )

    def seeds(self, value: Any, where: str) -> list[int]:
        return seeds(value, where, self.error)
