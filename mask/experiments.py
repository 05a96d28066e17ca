"""Declared experiment files (TOML in ``studies/``): finding, reading, validating and expanding them, for the
sweeps (``mask.sweep``), the Optuna studies (``mask.study``: the same reading and checks of its own file kind)
and the reports (``mask.reports.catalog``: the series each figure expects).

An experiment file declares a grid (see ``studies/fig2_hallway_group.toml``)::

    experiment = "fig2"            # MLflow experiment name
    env = "hallway_group"
    seeds = [1, 2, 3]
    [common]                       # config overrides for every series (optional)
    [[series]]                     # one curve; any config key; a list value for k gives one series per K
    label = "MASK (K={k})"
    algo = "mask"
    k = [0, 1, 2]

Budgets are profiles, declared once for every experiment file in ``studies/profiles.toml`` (``mask.profiles``):
``mask reproduce --profile short`` runs each file under the ``short`` table of that file. A file may add its own
``[profiles.<name>]`` (a profile of its own, or keys that override the shared profile of that name for this file).

Expansion: file x profile -> one ``RunSpec`` (series label, resolved config, run key, tags) per series and
seed. Layers (later wins): file ``env``, ``[common]``, profile, series; the config key ``profile`` and the tag
``schema.TAG_PROFILE`` are the profile's name.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mask import config, profiles, schema, tomlfile
from mask.tomlfile import flatten


class ExperimentError(tomlfile.FileError):
    """A bad experiment file or request: the message names the file and the offending entry."""


SCHEMA = tomlfile.Schema(
    "experiment file",
    frozenset(
        {
            "experiment",
            "description",
            "env",
            "seeds",
            "common",
            "profiles",
            "series",
            "metrics",
            "reproduce",
            "figure",
        }
    ),
    ("experiment", "env", "seeds", "series"),
    ExperimentError,
)


@dataclass
class RunSpec:
    experiment: str  # MLflow experiment name
    file: str
    profile: str
    series: str
    seed: int
    overrides: dict[str, Any]  # what resolve() gets (reproducible from the file)
    run_key: str
    t_max: int
    tags: dict[str, str] = field(default_factory=dict)

    @property
    def label(self) -> str:
        return f"{self.experiment} | {self.series} | seed {self.seed}"

    @property
    def uid(self) -> str:
        """Unique within a sweep: the same config may appear in two experiments (e.g. MASK K=4 in fig2 and
        fig4), and each experiment gets its own MLflow run and checkpoint."""
        return f"{self.experiment}/{self.run_key}"


@dataclass
class Experiment:
    name: str
    path: Path
    env: str
    seeds: list[int]
    common: dict[str, Any]
    profiles: dict[str, dict[str, Any]]
    series: list[dict[str, Any]]
    description: str = ""
    metrics: list[str] = field(default_factory=list)  # what its figures draw (default: the env's headline)
    reproduce: int | None = None  # its place in the paper's manifest (``manifest``), None: not in it
    figure: str | None = None  # the paper figure it draws (``mask.reports.catalog``), None: none


# ---- files --------------------------------------------------------------------------------------------


def int_list(value: Any, where: str) -> list[int]:
    return SCHEMA.seeds(value, where)


def load_experiment(path: str | os.PathLike) -> Experiment:
    path, data = SCHEMA.load(path)
    name = SCHEMA.name(data, "experiment", path)
    series = data["series"]
    if not isinstance(series, list) or not series or not all(isinstance(s, dict) for s in series):
        raise ExperimentError(f"{path}: 'series' must be a non-empty array of tables ([[series]])")
    own_profiles = SCHEMA.profiles(data, path)
    common = SCHEMA.table(data, "common", path)
    env = str(data["env"])
    shared = {p: prof.for_env(env) for p, prof in profiles.load().items()}
    merged = {p: prof for p, prof in shared.items() if prof is not None}
    for p, own in own_profiles.items():  # the file's own keys over the shared profile of that name
        merged[p] = {**merged.get(p, {}), **flatten(own)}
    return Experiment(
        name=name,
        path=path,
        env=env,
        seeds=int_list(data["seeds"], str(path)),
        common=flatten(common),
        profiles=merged,
        series=series,
        description=str(data.get("description", "")),
        metrics=SCHEMA.test_metrics(data.get("metrics", []), "metrics", path),
        reproduce=SCHEMA.reproduce(data, path),
        figure=figure_name(data, path),
    )


def figure_name(data: dict[str, Any], path: Path) -> str | None:
    """The file's ``figure = "<name>"``: the paper figure it draws, or None."""
    name = data.get("figure")
    if name is not None and (not isinstance(name, str) or not name.strip()):
        raise ExperimentError(f"{path}: 'figure' must be a non-empty string, got {name!r}")
    return None if name is None else name.strip()


@dataclass(frozen=True)
class ManifestEntry:
    """A file of the paper's manifest: an experiment (``kind`` "training") or robustness file with
    ``reproduce = <place>``, and the figure it draws (``figure``, training files only)."""

    path: Path
    kind: str
    place: int
    figure: str | None


def manifest() -> tuple[ManifestEntry, ...]:
    """The paper's manifest, read from ``studies/``: every file that declares ``reproduce``, the training files
    first, each kind in the order of its places. ``mask reproduce`` runs them in this order (a run key declared
    by several files is trained by the first); the reports draw the training files that declare a figure."""
    entries = []
    figures: dict[str, Path] = {}
    for path in sorted(tomlfile.studies_dir().glob("*.toml")):
        data = tomlfile.read(path, ExperimentError)
        place = SCHEMA.reproduce(data, path)
        if place is None:
            continue
        kind = str(data.get("kind", "training"))
        figure = figure_name(data, path) if kind == "training" else None
        if figure is not None and figure in figures:
            raise ExperimentError(f"{path}: figure {figure!r} is also declared by {figures[figure]}")
        if figure is not None:
            figures[figure] = path
        entries.append(ManifestEntry(path, kind, place, figure))
    return tuple(sorted(entries, key=lambda e: (e.kind != "training", e.place, e.path.name)))


def series_variants(entry: dict[str, Any], where: str) -> list[dict[str, Any]]:
    """A series entry -> one or more concrete entries (a list value for ``k`` expands)."""
    entry = flatten(entry)
    if "label" not in entry or not isinstance(entry["label"], str) or not entry["label"].strip():
        raise ExperimentError(f"{where}: every series needs a non-empty 'label'")
    if "algo" not in entry:
        raise ExperimentError(f"{where} '{entry['label']}': missing 'algo'")
    list_keys = [k for k, v in entry.items() if isinstance(v, list) and k != "seeds"]
    bad = [k for k in list_keys if k != "k"]
    if bad:
        raise ExperimentError(
            f"{where} '{entry['label']}': only 'k' (and 'seeds') may be a list, got a list for {bad}"
        )
    ks = entry["k"] if "k" in list_keys else [None]
    if not ks:
        raise ExperimentError(f"{where} '{entry['label']}': 'k' is an empty list")
    out = []
    for k in ks:
        e = dict(entry)
        if k is not None:
            e["k"] = k
        label = e["label"]
        try:
            e["label"] = label.format_map({kk: vv for kk, vv in e.items() if kk != "label"})
        except (KeyError, IndexError, ValueError) as exc:
            raise ExperimentError(f"{where} '{label}': bad placeholder in label: {exc}") from None
        if k is not None and e["label"] == label and len(ks) > 1:
            e["label"] = f"{label} (K={k})"
        out.append(e)
    return out


def expand(exp: Experiment, profile: str) -> list[RunSpec]:
    """All runs of ``exp`` under ``profile``: one per series and seed, each config resolved and validated."""
    if profile not in exp.profiles:
        raise ExperimentError(
            f"{exp.path}: no profile '{profile}' (declared: {', '.join(sorted(exp.profiles)) or 'none'})"
        )
    prof = dict(exp.profiles[profile])
    seeds = int_list(prof.pop("seeds"), f"{exp.path} [profiles.{profile}]") if "seeds" in prof else exp.seeds
    specs: list[RunSpec] = []
    seen_labels: dict[str, str] = {}
    seen_keys: dict[str, str] = {}
    for i, raw in enumerate(exp.series):
        where = f"{exp.path}: series[{i}]"
        for entry in series_variants(raw, where):
            label = entry.pop("label").strip()
            if label in seen_labels:
                raise ExperimentError(
                    f"{where} '{label}': duplicate series label (also {seen_labels[label]})"
                )
            seen_labels[label] = where
            series_seeds = int_list(entry.pop("seeds"), f"{where} '{label}'") if "seeds" in entry else seeds
            for seed in series_seeds:
                overrides = {"env": exp.env, "profile": profile, **exp.common, **prof, **entry, "seed": seed}
                try:
                    cfg = config.resolve(overrides)
                except config.ConfigError as exc:
                    raise ExperimentError(
                        f"{where} '{label}' (profile {profile}, seed {seed}): {exc}"
                    ) from None
                key = config.run_key(cfg)
                if key in seen_keys:
                    raise ExperimentError(
                        f"{where} '{label}' seed {seed}: same resolved config as {seen_keys[key]} (run key {key})"
                    )
                seen_keys[key] = f"'{label}' seed {seed}"
                tags = {
                    schema.TAG_EXPERIMENT: exp.name,
                    schema.TAG_SERIES: label,
                    schema.TAG_PROFILE: profile,
                }
                specs.append(
                    RunSpec(
                        exp.name, str(exp.path), profile, label, seed, overrides, key, int(cfg.t_max), tags
                    )
                )
    return specs


def expand_files(files: Iterable[str | os.PathLike], profile: str) -> list[RunSpec]:
    specs: list[RunSpec] = []
    names: dict[str, Path] = {}
    for f in files:
        exp = load_experiment(f)
        if exp.name in names and names[exp.name] != exp.path:
            raise ExperimentError(
                f"{exp.path}: experiment name '{exp.name}' is also used by {names[exp.name]}"
            )
        names[exp.name] = exp.path
        specs.extend(expand(exp, profile))
    return specs


def list_experiments() -> list[tuple[str, str, list[str]]]:
    """(file, experiment name, profiles) of every experiment file in ``studies/``."""
    out = []
    for f in sorted(tomlfile.studies_dir().glob("*.toml")):
        data = tomlfile.read(f, ExperimentError)
        if "series" in data:
            out.append((f.name, str(data.get("experiment", "?")), sorted(data.get("profiles", {}))))
    return out
