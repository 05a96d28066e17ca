"""A study that continues on another machine: ``mask study-export FILE`` writes an Optuna study (every trial)
and its MLflow runs to files, ``mask study-import FILE`` loads them into another machine's Optuna storage and
MLflow store, and ``mask study FILE`` there continues the study: a few trials per machine allocation.

Layout (``<study>`` is the Optuna study name: ``lambda_repr``, or ``lambda_repr-quick`` for a profile)::

    reports/studies/<study>/study.json                            the study and its trials (mask.study.v1)
    reports/studies/<study>/runs/<experiment>-<run key>.json      each trial run (mask.run.v1, mask/transfer.py)
    reports/studies/<study>/runs/<experiment>-<run key>.policy.pt.xz   its policy, when the store has it

A folder of its own beside the study's reports (``reports/study_<name>.md``), not ``reports/<budget>/runs/``:
a pruned trial's runs are KILLED, which ``mask import`` / ``make import`` refuse for every other run, and the
study's runs belong to its trials (their run ids are rewritten on import), not to a figure. ``--out DIR`` puts
``studies/<study>/`` under DIR instead of ``$MASK_HOME/reports``.

``study.json`` (UTF-8 JSON, keys sorted)::

    {
     "format": "mask.study.v1",
     "study": "lambda_repr",                    # the Optuna study name
     "optuna_version": "5.1.0",                  # of the exporting machine
     "spec": {"experiment": ..., "env": ..., "algo": ..., "seeds": [...], "metric": ..., "direction": ...,
              "objective": ..., "params": {...}, "fixed": {...}},   # what the trials mean (SPEC_KEYS)
     "user_attrs": {...},                        # the study's
     "parent": {... a mask.run.v1 run document without run key ...} | null,   # the MLflow parent run
     "trials": [{"number": 0, "state": "COMPLETE", "values": [0.61], "params": {"lambda_repr": 0.03},
                 "distributions": {"lambda_repr": <optuna.distributions.distribution_to_json, parsed>},
                 "intermediate_values": {"0": 0.0, "10000": 0.2}, "user_attrs": {...}, "system_attrs": {...},
                 "datetime_start": "2026-...", "datetime_complete": "2026-...",
                 "runs": [{"run_id": "<id in the exporting store>", "run_key": "...",
                           "file": "runs/<experiment>-<run key>.json" | null}]},   # one per user attr run_ids
                ...]
    }

Trials go through Optuna's public API only (``optuna.trial.create_trial``, ``Study.add_trial``,
``Study.enqueue_trial``), added in order into a study of the same name, so every trial keeps its number (which
the MLflow runs' ``mask.trial`` tags name):

- COMPLETE, PRUNED and FAIL trials keep their state, values, parameters and distributions, intermediate values,
  user and system attributes and times: the sampler and the median pruner see them as on the first machine,
  and ``mask study`` counts them towards ``n_trials``, so none is run again.
- A WAITING trial (enqueued, not started) stays WAITING with its fixed parameters.
- A trial RUNNING at export becomes FAIL, and a WAITING copy of its parameters is enqueued after the others
  (user attr ``study.RETRY_OF`` = its number), as Optuna's heartbeat does for a trial whose driver died on the
  same machine: it runs again and the failed one does not count towards ``n_trials``. Not COMPLETE (it has no
  value), and not skipped (the trials after it would change numbers). Its runs stay behind (a running trial has
  recorded none; checkpoints do not travel), so the copy trains them again.

MLflow: the runs of every finished trial (its user attr ``run_ids``: FINISHED, or KILLED for a pruned trial,
FAILED for a seed that diverged) travel as ``mask.run.v1`` files through ``mask.transfer``; the parent run
inside ``study.json``. Import creates them (idempotent by run key), points each trial run's
``mlflow.parentRunId`` at the parent in the new store, and rewrites each trial's ``run_ids`` to the run ids of
the new store: the report reads the curves through them, and it equals the report the first machine would
write (the storage it names is ``sqlite:///$MASK_HOME/...``, the same text on every machine).

Sampler: Optuna keeps no sampler state but the trials; ``mask.study`` seeds the TPE sampler anew for each
trial from the study's ``sampler_seed`` and the trial's number (``mask.study.trial_seed``), so a study continued
here suggests what it would have suggested on the exporting machine, and what one uninterrupted process would.

Import checks everything before its first write and names the first problem in one line: a file that is not
JSON or not ``mask.study.v1``, a study name other than the study file's (with its profile), a ``spec`` that
differs from the study file's, a trial Optuna refuses, a run file that is damaged or belongs to another study, a
store whose study of that name has other trials, a run key whose run in the store has another status. A store
that has the study may hold it already: its trials must equal the file's first trials (number, state,
parameters, values, intermediate values; a trial that was WAITING in the file may have run since), and only the
file's later trials are added. So importing a file twice adds nothing, and a file exported after more trials
extends the study. Trials are added one at a time: an import stopped half-way leaves the file's first trials,
and the same command completes it.
"""

from __future__ import annotations

import datetime as dt
import json
import re
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mask import schema, store, study, study_file, tracking, transfer

FORMAT = "mask.study.v1"
STUDIES_DIRNAME = "studies"
STUDY_FILE = "study.json"
RUN_STATUSES = ("FINISHED", "KILLED", "FAILED")  # the runs of finished trials: complete, pruned, diverged
SPEC_KEYS = ("experiment", "env", "algo", "seeds", "metric", "direction", "objective", "params", "fixed")
_KEYS = {"format", "study", "optuna_version", "spec", "user_attrs", "parent", "trials"}
_TRIAL_KEYS = {
    "number",
    "state",
    "values",
    "params",
    "distributions",
    "intermediate_values",
    "user_attrs",
    "system_attrs",
    "datetime_start",
    "datetime_complete",
    "runs",
}
_STATES = ("COMPLETE", "PRUNED", "FAIL", "WAITING", "RUNNING")
_RUN_FILE = re.compile(r"runs/[A-Za-z0-9._-]+\.json")
_PARENT_ROLE = "study_parent"


class StudyTransferError(ValueError):
    """An export or import that cannot be done; the message names the file or store and the problem."""


def study_dir(spec: study_file.StudySpec, out_dir: str | Path | None = None) -> Path:
    """``<out_dir>/studies/<study>/`` (``out_dir`` default ``$MASK_HOME/reports``)."""
    return (
        (Path(out_dir) if out_dir is not None else transfer.default_out_dir()) / STUDIES_DIRNAME / spec.name
    )


def spec_doc(spec: study_file.StudySpec) -> dict[str, Any]:
    """What the trials of a study mean, as JSON: two declarations with the same one can share trials."""
    return json.loads(json.dumps({k: getattr(spec, k) for k in SPEC_KEYS}, sort_keys=True))


def _same(a: Any, b: Any) -> bool:
    """Equal as JSON (NaN equals NaN, key order ignored)."""
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def _existing_study(spec: study_file.StudySpec, storage: str):
    """The Optuna study of that name on the storage, or None."""
    import optuna

    if spec.name not in optuna.get_all_study_names(storage=storage):
        return None
    return optuna.load_study(study_name=spec.name, storage=storage)


def _parent(c, exp_id: str, name: str):
    flt = (
        f"tags.`{schema.TAG_ROLE}` = '{_PARENT_ROLE}' and tags.`{schema.TAG_STUDY}` = {tracking.quote(name)}"
    )
    runs = tracking.search_runs(exp_id, flt, c=c, max_results=1)
    return runs[0] if runs else None


def _time(x: dt.datetime | None) -> str | None:
    return x.isoformat() if x is not None else None


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)


# ---- export --------------------------------------------------------------------------------------------


@dataclass
class ExportOutcome:
    path: Path
    trials: int
    runs: int  # run files the trials name
    states: dict[str, int] = field(default_factory=dict)


def export_study(spec: study_file.StudySpec, out_dir: str | Path | None = None) -> ExportOutcome:
    """Write ``study.json`` and the trial runs to ``study_dir(spec, out_dir)`` (see the module docstring): the
    run files first, ``study.json`` last, so it never names a file that is not there."""
    from optuna.distributions import distribution_to_json

    storage = study_file.storage_url(spec)
    ostudy = _existing_study(spec, storage)
    if ostudy is None:
        raise StudyTransferError(
            f"no study '{spec.name}' in the Optuna storage {store.shown_uri(storage)}: nothing to export "
            f"(run `mask study {spec.path}` first)"
        )
    folder = study_dir(spec, out_dir)
    trials = ostudy.get_trials(deepcopy=False)
    db = store.sqlite_path(store.tracking_uri())
    has_store = db is None or db.exists()
    c = store.client() if has_store else None
    runs: dict[str, tuple[str | None, str | None]] = {}  # old run id -> (run key, file)
    for t in trials:
        if t.state.name not in ("COMPLETE", "PRUNED", "FAIL"):
            continue
        for rid in t.user_attrs.get("run_ids") or []:
            key = file = None
            if rid and c is not None:
                try:
                    run = store.retry(c.get_run, rid)
                except Exception:  # noqa: BLE001 - a run deleted from the store: the trial names none
                    run = None
                if run is not None:
                    key = run.data.tags.get(schema.TAG_RUN_KEY) or None
                    if key and run.info.status in RUN_STATUSES:
                        doc = {"experiment": spec.experiment, "run_key": key}
                        file = f"{transfer.RUNS_DIRNAME}/{transfer.file_name(doc)}"
            if rid:
                runs[rid] = (key, file)
    wanted = {rid for rid, (_, file) in runs.items() if file}
    parent = None
    if c is not None:
        exp = store.retry(c.get_experiment_by_name, spec.experiment)
        if exp is not None:
            p = _parent(c, exp.experiment_id, spec.name)
            parent = transfer.run_document(c, p) if p is not None else None
    if wanted:
        try:
            result = transfer.export_runs(
                folder,
                experiments=[spec.experiment],
                statuses=RUN_STATUSES,
                run_ids=wanted,
                flat=True,
            )
        except transfer.TransferError as exc:
            raise StudyTransferError(str(exc)) from None
        written = {f.relative_to(folder).as_posix() for f in result.files}
        for rid in wanted:
            if runs[rid][1] not in written:  # not exported after all (e.g. a name export refuses)
                runs[rid] = (runs[rid][0], None)
    docs = []
    for t in trials:
        ids = (t.user_attrs.get("run_ids") or []) if t.state.name in ("COMPLETE", "PRUNED", "FAIL") else []
        docs.append(
            {
                "number": t.number,
                "state": t.state.name,
                "values": list(t.values) if t.values is not None else None,
                "params": t.params,
                "distributions": {k: json.loads(distribution_to_json(d)) for k, d in t.distributions.items()},
                "intermediate_values": {str(k): v for k, v in sorted(t.intermediate_values.items())},
                "user_attrs": t.user_attrs,
                "system_attrs": t.system_attrs,
                "datetime_start": _time(t.datetime_start),
                "datetime_complete": _time(t.datetime_complete),
                "runs": [
                    {
                        "run_id": rid,
                        "run_key": runs.get(rid, (None, None))[0],
                        "file": runs.get(rid, (None, None))[1],
                    }
                    for rid in ids
                ],
            }
        )
    import optuna

    doc = {
        "format": FORMAT,
        "study": spec.name,
        "optuna_version": optuna.__version__,
        "spec": spec_doc(spec),
        "user_attrs": ostudy.user_attrs,
        "parent": parent,
        "trials": docs,
    }
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / STUDY_FILE
    _write_atomic(path, json.dumps(doc, sort_keys=True, indent=1, ensure_ascii=False) + "\n")
    states: dict[str, int] = {}
    for t in docs:
        states[t["state"]] = states.get(t["state"], 0) + 1
    return ExportOutcome(path, len(docs), sum(1 for t in docs for r in t["runs"] if r["file"]), states)


# ---- reading and checking ------------------------------------------------------------------------------


def _check_trial(t: Any, i: int) -> None:
    if not isinstance(t, dict):
        raise StudyTransferError(f"trial {i} must be an object")
    missing, unknown = _TRIAL_KEYS - set(t), set(t) - _TRIAL_KEYS
    if missing or unknown:
        raise StudyTransferError(
            f"trial {i}: "
            + (f"missing key(s) {sorted(missing)}" if missing else f"unknown key(s) {sorted(unknown)}")
        )
    if t["number"] != i:
        raise StudyTransferError(
            f"trial {i} has number {t['number']!r}: the trials must be numbered 0, 1, 2, ..."
        )
    if t["state"] not in _STATES:
        raise StudyTransferError(f"trial {i}: state {t['state']!r} is not one of {', '.join(_STATES)}")
    for key in ("params", "distributions", "intermediate_values", "user_attrs", "system_attrs"):
        if not isinstance(t[key], dict):
            raise StudyTransferError(f"trial {i}: '{key}' must be an object")
    if t["values"] is not None and not (
        isinstance(t["values"], list) and len(t["values"]) == 1 and isinstance(t["values"][0], (int, float))
    ):
        raise StudyTransferError(f"trial {i}: 'values' must be null or a list of one number (one objective)")
    for step, v in t["intermediate_values"].items():
        if not re.fullmatch(r"-?[0-9]+", step) or not isinstance(v, (int, float)) or isinstance(v, bool):
            raise StudyTransferError(f"trial {i}: intermediate value {step!r}: {v!r} is not step: number")
    if not isinstance(t["runs"], list):
        raise StudyTransferError(f"trial {i}: 'runs' must be a list")
    for r in t["runs"]:
        if not isinstance(r, dict) or set(r) != {"run_id", "run_key", "file"}:
            raise StudyTransferError(
                f"trial {i}: each of 'runs' must have exactly 'run_id', 'run_key', 'file'"
            )
        if r["file"] is not None and not (isinstance(r["file"], str) and _RUN_FILE.fullmatch(r["file"])):
            raise StudyTransferError(f"trial {i}: run file {r['file']!r} is not runs/<name>.json")
        if r["file"] is not None and not isinstance(r["run_key"], str):
            raise StudyTransferError(f"trial {i}: run file {r['file']} has no run key")


def validate(doc: Any) -> dict[str, Any]:
    """A ``mask.study.v1`` document checked in its structure; ``StudyTransferError`` names the first problem."""
    if not isinstance(doc, dict):
        raise StudyTransferError("not a study file (expected a JSON object)")
    if doc.get("format") != FORMAT:
        raise StudyTransferError(f"not a {FORMAT} study file (format {doc.get('format')!r})")
    missing, unknown = _KEYS - set(doc), set(doc) - _KEYS
    if missing:
        raise StudyTransferError(f"missing key(s) {sorted(missing)}")
    if unknown:
        raise StudyTransferError(f"unknown key(s) {sorted(unknown)}")
    if not isinstance(doc["study"], str) or not isinstance(doc["spec"], dict):
        raise StudyTransferError("'study' must be a string and 'spec' an object")
    if not isinstance(doc["user_attrs"], dict) or not isinstance(doc["trials"], list):
        raise StudyTransferError("'user_attrs' must be an object and 'trials' a list")
    for i, t in enumerate(doc["trials"]):
        _check_trial(t, i)
    if doc["parent"] is not None:
        if not isinstance(doc["parent"], dict):
            raise StudyTransferError("'parent' must be a run document or null")
        try:
            transfer.validate_content(doc["parent"])
        except transfer.TransferError as exc:
            raise StudyTransferError(f"parent run: {exc}") from None
    return doc


def read(path: Path) -> dict[str, Any]:
    doc = transfer.read_json(path, StudyTransferError)
    try:
        return validate(doc)
    except StudyTransferError as exc:
        raise StudyTransferError(f"{path}: {exc}") from None


@dataclass
class _Planned:
    """One trial of the import: a FrozenTrial to add, or parameters to enqueue (the copy of a trial that was
    running), with what an existing store's trial of that number must show to be the same trial."""

    number: int
    frozen: Any = None  # optuna.trial.FrozenTrial
    enqueue: dict[str, Any] | None = None
    retry_of: int | None = None
    runs: list[dict[str, Any]] = field(default_factory=list)

    def matches(self, t) -> bool:
        if t.number != self.number:
            return False
        if self.enqueue is not None:  # the copy of an interrupted trial, maybe run since
            return t.user_attrs.get(study.RETRY_OF) == self.retry_of
        f = self.frozen
        if f.state.name == "WAITING":  # enqueued in the file, maybe run since
            return _same(t.system_attrs.get("fixed_params"), f.system_attrs.get("fixed_params"))
        return t.state == f.state and _same(
            [t.params, t.values, sorted(t.intermediate_values.items())],
            [f.params, f.values, sorted(f.intermediate_values.items())],
        )


def _plan(doc: dict[str, Any]) -> list[_Planned]:
    """The trials to add, each checked by Optuna (``create_trial`` validates) before anything is written."""
    from optuna.distributions import json_to_distribution
    from optuna.trial import TrialState, create_trial

    planned, retries = [], []
    for t in doc["trials"]:
        n = t["number"]
        running = t["state"] == "RUNNING"
        state = TrialState.FAIL if running else TrialState[t["state"]]
        try:
            dists = {k: json_to_distribution(json.dumps(d)) for k, d in t["distributions"].items()}
            frozen = create_trial(
                state=state,
                values=None if running else t["values"],
                params=t["params"],
                distributions=dists,
                user_attrs=t["user_attrs"],
                system_attrs=t["system_attrs"],
                intermediate_values={int(k): float(v) for k, v in t["intermediate_values"].items()},
            )
            start = dt.datetime.fromisoformat(t["datetime_start"]) if t["datetime_start"] else None
            end = dt.datetime.fromisoformat(t["datetime_complete"]) if t["datetime_complete"] else None
        except (ValueError, TypeError, KeyError) as exc:
            raise StudyTransferError(f"trial {n}: Optuna refuses it: {exc}") from None
        if state != TrialState.WAITING:
            frozen.datetime_start = start or frozen.datetime_start
            frozen.datetime_complete = (end or frozen.datetime_start) if state.is_finished() else None
        planned.append(_Planned(n, frozen=frozen, runs=t["runs"]))
        if running:
            retries.append((n, t["params"]))
    for n, params in retries:
        planned.append(_Planned(len(planned), enqueue=params, retry_of=n))
    return planned


def _source(spec: study_file.StudySpec, source: str | Path | None) -> Path:
    p = Path(source) if source is not None else study_dir(spec)
    return p / STUDY_FILE if p.is_dir() or source is None else p


# ---- import --------------------------------------------------------------------------------------------


@dataclass
class ImportOutcome:
    path: Path
    added: int  # trials added to the Optuna study
    present: int  # trials the store had already
    runs_imported: int
    runs_present: int
    retries: int = 0  # copies of running trials enqueued
    created_study: bool = False


def import_study(spec: study_file.StudySpec, source: str | Path | None = None) -> ImportOutcome:
    """Load an exported study into this machine's Optuna storage (``study_file.storage_url``) and MLflow store (see
    the module docstring). ``source``: ``study.json`` or its folder (default ``study_dir(spec)``)."""
    path = _source(spec, source)
    if not path.is_file():
        raise StudyTransferError(
            f"{path}: no such study file (export it with `mask study-export {spec.path}`)"
        )
    doc = read(path)
    if doc["study"] != spec.name:
        raise StudyTransferError(
            f"{path}: holds study '{doc['study']}', not '{spec.name}' of {spec.path} (profile {spec.profile})"
        )
    mine = spec_doc(spec)
    differ = [k for k in SPEC_KEYS if not _same(doc["spec"].get(k), mine[k])]
    if differ:
        raise StudyTransferError(
            f"{path}: study '{spec.name}' was exported from another declaration: {', '.join(differ)} "
            f"differ(s) from {spec.path}"
        )
    try:
        planned = _plan(doc)
    except StudyTransferError as exc:
        raise StudyTransferError(f"{path}: {exc}") from None
    # the run files, read and checked completely (policies incl.), and that they belong to this study
    files = {r["file"]: r for p in planned for r in p.runs if r["file"]}
    paths = [path.parent / f for f in sorted(files)]
    try:
        loaded = transfer.load_all(paths, RUN_STATUSES) if paths else []
    except transfer.TransferError as exc:
        raise StudyTransferError(str(exc)) from None
    by_key = {d["run_key"]: d for _, d, _ in loaded}
    for p in planned:
        for r in p.runs:
            if not r["file"]:
                continue
            d = by_key.get(r["run_key"])
            if d is None:  # the file holds another run than the one the trial names
                raise StudyTransferError(
                    f"{path.parent / r['file']}: not the run {r['run_key']} that trial {p.number} names"
                )
            tags = d["tags"]
            if (
                d["experiment"] != spec.experiment
                or d["run_key"] != r["run_key"]
                or tags.get(schema.TAG_STUDY) != spec.name
                or tags.get(schema.TAG_TRIAL) != str(p.number)
            ):
                raise StudyTransferError(
                    f"{path.parent / r['file']}: not a run of trial {p.number} of study '{spec.name}' "
                    f"(experiment {d['experiment']}, study tag {tags.get(schema.TAG_STUDY)!r}, trial tag "
                    f"{tags.get(schema.TAG_TRIAL)!r}, run key {d['run_key']})"
                )
    parent_doc = doc["parent"]
    if parent_doc is not None and parent_doc.get("tags", {}).get(schema.TAG_STUDY) != spec.name:
        raise StudyTransferError(f"{path}: its parent run is not the parent run of study '{spec.name}'")
    # the Optuna storage: a study of that name must hold the file's first trials
    storage = study_file.storage_url(spec)
    existing = _existing_study(spec, storage)
    have = existing.get_trials(deepcopy=False) if existing is not None else []
    if existing is not None:
        if existing.direction.name.lower() != spec.direction:
            raise StudyTransferError(
                f"the Optuna storage {store.shown_uri(storage)} has a study '{spec.name}' that is "
                f"{existing.direction.name.lower()}d, not {spec.direction}d: not imported"
            )
        for p, t in zip(planned, have):
            if not p.matches(t):
                raise StudyTransferError(
                    f"the Optuna storage {store.shown_uri(storage)} already has a study '{spec.name}' with "
                    f"other trials (trial {t.number} is {t.state.name} with {t.params} there, "
                    f"{(p.frozen.state.name if p.frozen is not None else 'WAITING')} in {path}): not imported; "
                    "import into a fresh store (MASK_HOME, MASK_OPTUNA_STORAGE)"
                )
    # the MLflow store: a run key of the file must not have a run in another state
    store.check_store()  # a bad or damaged store: TrackingError, one line
    db = store.sqlite_path(store.tracking_uri())
    exp = None
    if db is None or db.exists():
        exp = store.retry(store.client().get_experiment_by_name, spec.experiment)
    if exp is not None:
        for f, d, _ in loaded:
            run = tracking.find_run(exp.experiment_id, d["run_key"])
            if run is not None and run.info.status != d["status"]:
                raise StudyTransferError(
                    f"{f}: experiment {spec.experiment} already has a {run.info.status} run "
                    f"{run.info.run_id} with run key {d['run_key']}, the file a {d['status']} one: not imported"
                )
    # ---- writes, each idempotent: runs by run key, the parent by its tags, trials by number ----
    store.ensure_store()
    c = store.client()
    result = (
        transfer.import_runs(paths, statuses=RUN_STATUSES) if paths else transfer.ImportResult([], [], [])
    )
    exp_id = tracking.get_or_create_experiment(spec.experiment)
    parent = _parent(c, exp_id, spec.name)
    if parent is None and parent_doc is not None:
        status = "FINISHED" if parent_doc.get("status") == "FINISHED" else "KILLED"
        parent_id = transfer.create_run(c, exp_id, {**parent_doc, "status": status})
    else:
        parent_id = parent.info.run_id if parent is not None else None
    ids: dict[str, str] = {}
    for d in (d for _, d, _ in loaded):
        run = tracking.find_run(exp_id, d["run_key"], c=c)
        if run is None:
            continue
        ids[d["run_key"]] = run.info.run_id
        if parent_id and run.data.tags.get("mlflow.parentRunId") != parent_id:
            tracking.set_tags(run.info.run_id, {"mlflow.parentRunId": parent_id})
    created = existing is None
    ostudy = existing if existing is not None else study._make_study(spec, storage)
    added = retries = 0
    for p in planned[len(have) :]:
        if p.enqueue is not None:
            ostudy.enqueue_trial(p.enqueue, user_attrs={study.RETRY_OF: p.retry_of})
            retries += 1
        else:
            f = p.frozen
            if p.runs:  # the run ids of this store, by run key
                f.user_attrs = {**f.user_attrs, "run_ids": [ids.get(r["run_key"]) for r in p.runs]}
            ostudy.add_trial(f)
        added += 1
    for k, v in doc["user_attrs"].items():
        if k not in ostudy.user_attrs:
            ostudy.set_user_attr(k, v)
    return ImportOutcome(
        path,
        added,
        min(len(have), len(planned)),
        len(result.imported),
        len(result.present),
        retries,
        created,
    )


# ---- the commands --------------------------------------------------------------------------------------


def _run(path: str, profile: str, action: Callable[[study_file.StudySpec], Any]):
    """The study file's spec and ``action(spec)``'s result, or None after printing the one-line error."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    try:
        spec = study_file.load_study(path, profile)
        return spec, action(spec)
    except (study_file.StudyError, StudyTransferError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return None


def run_export(path: str, *, profile: str = study_file.DEFAULT_PROFILE, out_dir: str | None = None) -> int:
    """``mask study-export FILE [--profile P] [--out DIR]``: exit 0, or 2 with one line naming the problem."""
    done = _run(path, profile, lambda spec: export_study(spec, out_dir))
    if done is None:
        return 2
    spec, res = done
    states = ", ".join(f"{n} {s}" for s, n in sorted(res.states.items()))
    print(
        f"[study {spec.name}] exported {res.trials} trial(s) ({states or 'none'}) and {res.runs} run file(s) to {res.path}"
    )
    return 0


def run_import(path: str, *, profile: str = study_file.DEFAULT_PROFILE, source: str | None = None) -> int:
    """``mask study-import FILE [--profile P] [--from PATH]``: exit 0, or 2 with one line naming the problem
    (nothing written)."""
    done = _run(path, profile, lambda spec: import_study(spec, source))
    if done is None:
        return 2
    spec, res = done
    print(
        f"[study {spec.name}] imported {res.path}: {res.added} trial(s) added"
        + (f" (incl. {res.retries} interrupted trial(s) enqueued again)" if res.retries else "")
        + f", {res.present} already present; {res.runs_imported} run(s) imported, {res.runs_present} already "
        f"present; continue with `mask study {spec.path}"
        + (f" --profile {profile}`" if profile != study_file.DEFAULT_PROFILE else "`")
    )
    return 0
