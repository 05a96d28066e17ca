"""MLflow queries: the only module of ``mask.reports`` that talks to the tracking store.

One ``search_runs`` per declared experiment (filtered by profile tag), then ``get_metric_history`` for the
few metric keys a report needs, and the episode-trace artifact of a handful of runs.

Results version: only runs whose ``schema.TAG_RESULTS_VERSION`` is the one the code gives their config now
(``mask.currency.is_current``: per component, so a bump of MASK's parts leaves QMIX's runs current) are
reported; runs of another version, or made before versions existed (no tag), are left out and named in the
reports' data notes. Numerics (float order, ``schema.TAG_NUMERICS``) may be mixed: every table names those its
runs carry (``numerics_line``).

Declared run keys: a run of a declared experiment counts only if its run key is one the experiment file gives
under the run's profile (``declared_keys``). A new default of one algorithm changes that algorithm's run keys
and no other's (``mask.config.ADDED_KEYS``), without a new results version: the runs made at the old default
stay in the store, under their experiment and series label, but are no longer the experiment's numbers (for
instance MASK's Figure 2 runs at an old default beside the runs at the new one). They are left out and named
with the runs of other results versions. An experiment no file declares (or a profile its file does not
have) keeps every run of the current results version.
"""

from __future__ import annotations

import json
import os
import tempfile
import tomllib
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from unittest import mock

import numpy as np
from mlflow import MlflowClient
from mlflow.entities import RunStatus, ViewType
from mlflow.environment_variables import MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR

from mask import currency, experiments, schema, store, tomlfile, tracking
from mask.reports.catalog import ExperimentSpec
from mask.traces import TRACE_ARTIFACT, Trace, parse_trace


def resolve_tracking_uri(tracking_uri: str | None = None) -> str:
    """``tracking_uri`` if given, else the project's store (``mask.store.tracking_uri``)."""
    return tracking_uri or store.tracking_uri()


def store_missing(tracking_uri: str) -> bool:
    """True for a SQLite store whose file does not exist (opening it would create an empty database)."""
    db = store.sqlite_path(tracking_uri)
    return db is not None and not db.exists()


@dataclass
class RunRecord:
    """One MLflow run: its identity, tags and the metric histories a report asked for."""

    run_id: str
    name: str
    status: str
    tags: dict[str, str]
    histories: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    params: dict[str, str] = field(default_factory=dict)  # the logged config (fetch_runs)

    @property
    def failed(self) -> bool:
        return self.status == RunStatus.to_string(RunStatus.FAILED)

    @property
    def finished(self) -> bool:
        return self.status == RunStatus.to_string(RunStatus.FINISHED)

    @property
    def seed(self) -> str:
        return self.tags.get(schema.TAG_SEED, "?")

    def describe(self) -> str:
        reason = self.tags.get(schema.TAG_FAILURE)
        text = f"{self.name} (run {self.run_id[:8]}, seed {self.seed}, {self.status}"
        return text + (f": {reason})" if reason else ")")


def profile_filter(profile: str) -> str:
    return f"tags.`{schema.TAG_PROFILE}` = '{profile}'"


def seed_curves(run_ids: list[str], metric: str) -> list[dict[int, float]]:
    """Per run: {t_env: value} of ``metric`` (the last value at each step)."""
    return [{int(m.step): float(m.value) for m in tracking.metric_history(rid, metric)} for rid in run_ids]


def is_current(tags: Mapping[str, str], params: Mapping[str, str] | None = None) -> bool:
    """True for a run of the results version the code gives its config (``mask.currency.is_current``)."""
    return currency.is_current(tags, params)


def numerics_counts(runs: Iterable[Mapping[str, str] | RunRecord]) -> str:
    """The numerics (``schema.TAG_NUMERICS``) of ``runs`` (tag dicts or records) with their counts, e.g.
    "1 (12 runs), none (3 runs)"; "none": made before numerics were recorded."""
    tags = [r.tags if isinstance(r, RunRecord) else r for r in runs]
    counts = Counter(t.get(schema.TAG_NUMERICS, "none") for t in tags)
    return ", ".join(f"{n} ({c} run{'' if c == 1 else 's'})" for n, c in sorted(counts.items())) or "no runs"


def numerics_line(runs: Iterable[Mapping[str, str] | RunRecord]) -> str:
    """The line a report prints to name the numerics of the runs it reports (``numerics_counts``)."""
    return (
        f"Numerics (float order, tag `{schema.TAG_NUMERICS}`, `mask/versions.py`; none: made before it was "
        f"recorded): {numerics_counts(runs)}."
    )


_DECLARED_FILES: dict[str, Path] = {}  # experiment name -> a file given to `mask figures` that declares it


def declare(path: str | os.PathLike) -> None:
    """Make the experiment file ``path`` (one outside ``studies/``, given to ``mask figures``) the one whose run
    keys ``declared_keys`` reads for its experiment."""
    _DECLARED_FILES[experiments.load_experiment(path).name] = Path(path)


def _file_of(experiment: str) -> Path | None:
    if experiment in _DECLARED_FILES:
        return _DECLARED_FILES[experiment]
    for path in sorted(tomlfile.studies_dir().glob("*.toml")):
        try:
            with open(path, "rb") as fh:
                data = tomllib.load(fh)
        except (OSError, tomllib.TOMLDecodeError):
            continue
        if "series" in data and data.get("experiment") == experiment:  # not a study or robustness file
            return path
    return None


@dataclass(frozen=True)
class Declared:
    """What an experiment file declares under a profile: its series labels and their run keys."""

    series: frozenset[str]
    keys: frozenset[str]


def declared_keys(experiment: str, profile: str) -> Declared | None:
    """The series and run keys the file declaring ``experiment`` gives under ``profile``; None when no file
    declares the experiment or the file has no such profile (then every current run counts)."""
    path = _file_of(experiment)
    if path is None:
        return None
    exp = experiments.load_experiment(path)
    if profile not in exp.profiles:
        return None
    specs = experiments.expand(exp, profile)
    return Declared(frozenset(s.series for s in specs), frozenset(s.run_key for s in specs))


def key_declared(tags: dict[str, str], declared: Declared | None) -> bool:
    """False for a run of a declared series whose run key the file no longer gives it (a series at an old
    default); True otherwise. A run of a series the file does not declare stays (the reports draw it as an extra
    series and say so), and so does a run without a run key (not made by ``mask train``)."""
    key = tags.get(schema.TAG_RUN_KEY)
    if declared is None or key is None or tags.get(schema.TAG_SERIES) not in declared.series:
        return True
    return key in declared.keys


def is_declared(
    tags: dict[str, str], declared: Declared | None, params: Mapping[str, str] | None = None
) -> bool:
    """True for a run of the current results version that ``key_declared`` keeps."""
    return is_current(tags, params) and key_declared(tags, declared)


def profile_runs(
    client: MlflowClient,
    experiment: str,
    profile: str,
    current_only: bool = True,
    finished_only: bool = False,
) -> list:
    """The MLflow runs of ``experiment`` tagged with profile ``profile`` whose run key the experiment's file
    declares (``declared_keys``); with ``current_only`` those of the current results version (``is_current``),
    with ``finished_only`` the FINISHED ones. The selection of the ablation, ladder and diagnosis reports."""
    mlflow_exp = client.get_experiment_by_name(experiment)
    if mlflow_exp is None:
        return []
    filt = profile_filter(profile) + (" and attributes.status = 'FINISHED'" if finished_only else "")
    keys = declared_keys(experiment, profile)
    return [
        run
        for run in _search(client, mlflow_exp.experiment_id, filt)
        if key_declared(run.data.tags, keys)
        and (not current_only or is_current(run.data.tags, run.data.params))
    ]


def history(client: MlflowClient, run_id: str, key: str) -> tuple[np.ndarray, np.ndarray]:
    """Steps and values sorted by step; a step logged twice (a resumed run) keeps its latest value."""
    latest: dict[int, tuple[int, float]] = {}
    for m in client.get_metric_history(run_id, key):
        if m.step not in latest or m.timestamp >= latest[m.step][0]:
            latest[m.step] = (m.timestamp, m.value)
    steps = np.array(sorted(latest), dtype=np.int64)
    return steps, np.array([latest[s][1] for s in steps], dtype=np.float64)


def _search(client: MlflowClient, experiment_id: str, filter_string: str):
    runs, token = [], None
    while True:
        page = client.search_runs(
            [experiment_id], filter_string, ViewType.ACTIVE_ONLY, max_results=1000, page_token=token
        )
        runs.extend(page)
        token = page.token
        if not token:
            return runs


def profiles_found(client: MlflowClient, experiments: tuple[ExperimentSpec, ...]) -> set[str]:
    """Every profile tag of a current run of the declared experiments (metadata only)."""
    out: set[str] = set()
    for spec in experiments:
        exp = client.get_experiment_by_name(spec.name)
        if exp is not None:
            out |= {
                run.data.tags[schema.TAG_PROFILE]
                for run in _search(client, exp.experiment_id, "")
                if schema.TAG_PROFILE in run.data.tags and is_current(run.data.tags, run.data.params)
            }
    return out


def count_runs(client: MlflowClient, experiments: tuple[ExperimentSpec, ...], profile: str) -> int:
    """Number of runs of ``profile`` in the declared experiments (metadata only, no histories)."""
    total = 0
    for spec in experiments:
        exp = client.get_experiment_by_name(spec.name)
        if exp is not None:
            runs = _search(client, exp.experiment_id, profile_filter(profile))
            total += sum(1 for run in runs if is_current(run.data.tags, run.data.params))
    return total


def fetch_runs(
    client: MlflowClient, spec: ExperimentSpec, profile: str, ignored: list[RunRecord] | None = None
) -> list[RunRecord]:
    """All runs of ``spec`` with budget ``profile``, the current results version and a declared run key
    (``declared_keys``), with the histories of ``spec.metrics``; the others are appended to ``ignored``
    (without histories)."""
    exp = client.get_experiment_by_name(spec.name)
    if exp is None:
        return []
    keys = declared_keys(spec.name, profile)
    records = []
    for run in _search(client, exp.experiment_id, profile_filter(profile)):
        rec = RunRecord(run.info.run_id, run.info.run_name or "", run.info.status, dict(run.data.tags))
        rec.params = dict(run.data.params)
        if not is_declared(rec.tags, keys, rec.params):
            if ignored is not None:
                ignored.append(rec)
            continue
        if not rec.failed:  # failed runs are only named, so their histories are not needed
            for key in spec.metrics:
                if key in run.data.metrics:
                    rec.histories[key] = history(client, rec.run_id, key)
        records.append(rec)
    return records


def fetch_trace(client: MlflowClient, run_id: str) -> dict | None:
    """The run's episode trace (``traces/episode.json``) as a dict, or ``None`` when it has none."""
    folder = str(Path(TRACE_ARTIFACT).parent)
    if not any(f.path == TRACE_ARTIFACT for f in client.list_artifacts(run_id, folder)):
        return None
    no_progress_bar = mock.patch.dict(os.environ, {MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR.name: "false"})
    with tempfile.TemporaryDirectory() as tmp, no_progress_bar:
        local = client.download_artifacts(run_id, TRACE_ARTIFACT, tmp)
        with open(local) as fh:
            return json.load(fh)


def load_trace(client: MlflowClient, run: RunRecord, notes: list[str]) -> Trace | None:
    """The run's parsed episode trace, or ``None`` when it has none or an invalid one (which adds a note)."""
    data = fetch_trace(client, run.run_id)
    if data is None:
        return None
    try:
        return parse_trace(data)
    except (ValueError, KeyError, TypeError) as err:
        notes.append(f"invalid {TRACE_ARTIFACT} in {run.describe()}: {err}")
        return None
