"""Results that travel in git: finished runs as small text files, and back into an MLflow store.

``mask export [--profile P]`` writes every FINISHED run of the declared experiments (the paper's, every file
in ``studies/``) and of ``mask train`` (experiment ``adhoc``) to
``$MASK_HOME/reports/<profile>/runs/<experiment>-<run key>.json``, one file per run; ``<profile>`` is the run's
``mask.budget`` tag. Beside it goes the run's policy, ``<experiment>-<run key>.policy.pt.xz`` (``mask.policy``:
the acting networks, float32, lzma; about 150 KB for MASK on Hallway Group), when the store has the run's
weights: its ``model.pt``, the policy an import logged, or else its final checkpoint in
``runs/checkpoints/<experiment>/<run key>/``. ``mask import PATH...`` (files, or folders whose ``*.json`` files
are read) loads such files into the current store (``mask.store.tracking_uri``), each policy as the run's
``policy.pt.xz`` artifact, from which ``mask eval`` and the robustness experiments act. ``make import``
imports every ``reports/*/runs``: on a new machine ``make import figures`` rebuilds every committed figure in
seconds, without training.

Names that become paths are checked as ``mask train`` checks them (``paths.check_name``): the experiment,
the run key and the budget tag of an imported file (they become ``runs/checkpoints/<experiment>/<run key>/``,
``runs/leases/<run key>.lock`` and ``reports/<budget>/``), the budget of every exported run, and every path
export writes must stay inside its folder; export works out every path before it writes the first file.

Import is idempotent by run key: a file whose run key already has a FINISHED run in its experiment is
skipped, so importing twice adds nothing, and ``mask reproduce`` skips an imported run as it skips one it
trained (same experiment, tags incl. ``mask.run_key``, params, status FINISHED). A run key that has a run in
another state (RUNNING, FAILED, KILLED) is not imported either (it would make two runs of one seed); the
import names it. Every file is read and validated completely before the first run is created: a malformed or
truncated file is refused with its name and nothing is imported. A run is marked FINISHED only after all of
its data is in; if the store fails half-way, the partial run is deleted.

File format ``mask.run.v1`` (UTF-8 JSON, keys sorted, one line per tag / param / metric; numbers as Python's
``json`` writes them, so non-finite values appear as ``NaN`` / ``Infinity``)::

    {
     "format": "mask.run.v1",
     "experiment": "fig2",                  # MLflow experiment name
     "run_key": "3f2a...",                  # = tags["mask.run_key"]
     "run_name": "mask-hallway_group-k4-s1",
     "status": "FINISHED",
     "start_time": 1718000000000,           # ms since the epoch (null if unknown)
     "end_time": 1718000360000,
     "tags": {"mask.algo": "mask", ...},    # every tag of the run (incl. mlflow.*), values as strings
     "params": {"lr": "0.0005", ...},
     "metrics": {                           # every metric's full history, sorted by (step, timestamp, value)
      "test/win_group_mean": {"step": [0, 10000, ...], "timestamp": [1718..., ...], "value": [0.0, 0.4, ...]},
      ...},
     "artifacts": {"config.json": {...}, "traces/episode.json": {...}},  # the run's small JSON artifacts
     "weights": {"file": "fig2-3f2a....policy.pt.xz", "format": "mask.policy.v1", "bytes": 154576,
                 "sha256": "..."}      # optional: the policy file beside this one, its size and SHA-256
    }

A file with ``weights`` is imported only if the policy file beside it has that size and digest and reads as a
policy; a file without (every run exported before policies travelled) is imported without weights, and
``mask import`` / ``mask eval`` say so.

Steps, timestamps and values are kept exactly (floats round-trip through ``repr``), so figures, tables and
claims built from an imported store equal those of the original. Checkpoints, optimiser and replay do not
travel, nor the learning-only networks (mixer, targets, representation model): an imported run can be
evaluated, rendered and stressed, not resumed.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import tempfile
from collections.abc import Callable, Collection, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mask import paths, schema, store, tracking

# Imported by the functions that use them: MLflow, mask.policy and mask.checkpoint (torch), unittest.mock (it
# imports asyncio) and the modules of the declared files (mask.envs: PettingZoo).

FORMAT = "mask.run.v1"
ARTIFACTS = ("config.json", "traces/episode.json")  # the JSON artifacts that travel (TRACE_ARTIFACT incl.)
RUNS_DIRNAME = "runs"
_KEYS = {
    "format",
    "experiment",
    "run_key",
    "run_name",
    "status",
    "start_time",
    "end_time",
    "tags",
    "params",
    "metrics",
    "artifacts",
}
_FINISHED = "FINISHED"
# What `mask export` / `mask import` move; a study's runs (mask.study_transfer) may also be KILLED or FAILED.
FINISHED_ONLY = (_FINISHED,)
_RUN_NAME_TAG = "mlflow.runName"
MAX_KEY_LENGTH = 250  # MLflow's limit on tag, param and metric names


class TransferError(ValueError):
    """A run file that cannot be imported, or a bad request; the message names the file."""


# ---- export --------------------------------------------------------------------------------------------


def declared_experiments() -> tuple[str, ...]:
    """The paper's experiments and every other experiment file declared in ``studies/`` (e.g. the ablation, the
    robustness evaluations)."""
    from mask import experiments, robustness
    from mask.reports import catalog

    names = [spec.name for spec in catalog.paper().experiments]
    names += [name for _, name, _ in experiments.list_experiments()]
    names += [robustness.load(p).name for p in robustness.declared()]
    return tuple(dict.fromkeys(names))


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _artifacts(client, run_id: str) -> dict[str, Any]:
    """The run's travelling JSON artifacts, parsed."""
    from unittest import mock

    from mlflow.environment_variables import MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR

    present = set()
    for folder in sorted({str(Path(a).parent) for a in ARTIFACTS}):  # "." is the artifact root
        listed = store.retry(client.list_artifacts, run_id, None if folder == "." else folder)
        present |= {f.path for f in listed if not f.is_dir}
    out = {}
    quiet = mock.patch.dict(os.environ, {MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR.name: "false"})
    with tempfile.TemporaryDirectory() as tmp, quiet:
        for path in ARTIFACTS:
            if path in present:
                local = store.retry(client.download_artifacts, run_id, path, tmp)
                with open(local) as fh:
                    out[path] = json.load(fh)
    return out


def run_document(client, run) -> dict[str, Any]:
    """One MLflow run as a ``mask.run.v1`` document (plain dict)."""
    run_id = run.info.run_id
    tags = dict(run.data.tags)
    metrics = {}
    for key in sorted(run.data.metrics):
        hist = sorted(
            store.retry(client.get_metric_history, run_id, key),
            key=lambda m: (m.step, m.timestamp, m.value),
        )
        metrics[key] = {
            "step": [int(m.step) for m in hist],
            "timestamp": [int(m.timestamp) for m in hist],
            "value": [float(m.value) for m in hist],
        }
    return {
        "format": FORMAT,
        "experiment": tags.get(schema.TAG_EXPERIMENT) or _experiment_name(client, run.info.experiment_id),
        "run_key": tags.get(schema.TAG_RUN_KEY, ""),
        "run_name": run.info.run_name or tags.get(_RUN_NAME_TAG, ""),
        "status": run.info.status,
        "start_time": run.info.start_time,
        "end_time": run.info.end_time,
        "tags": dict(sorted(tags.items())),
        "params": dict(sorted(run.data.params.items())),
        "metrics": metrics,
        "artifacts": _artifacts(client, run_id),
    }


_EXPERIMENT_NAMES: dict[tuple[str, str], str] = {}


def _experiment_name(client, experiment_id: str) -> str:
    key = (client.tracking_uri, experiment_id)
    if key not in _EXPERIMENT_NAMES:
        _EXPERIMENT_NAMES[key] = store.retry(client.get_experiment, experiment_id).name
    return _EXPERIMENT_NAMES[key]


def dumps(doc: dict[str, Any]) -> str:
    """The canonical text of a run document: deterministic, one line per tag, param, metric and artifact."""

    def one(x: Any) -> str:
        return json.dumps(x, sort_keys=True, ensure_ascii=False, separators=(", ", ": "))

    def table(name: str, items: dict[str, Any]) -> str:
        if not items:
            return f' "{name}": {{}}'
        body = ",\n".join(f"  {one(k)}: {one(v)}" for k, v in sorted(items.items()))
        return f' "{name}": {{\n{body}\n }}'

    scalars = [
        f" {one(k)}: {one(doc[k])}"
        for k in ("format", "experiment", "run_key", "run_name", "status", "start_time", "end_time")
    ]
    tables = [table(k, doc[k]) for k in ("tags", "params", "metrics", "artifacts")]
    if "weights" in doc:
        tables.append(f' "weights": {one(doc["weights"])}')
    return "{\n" + ",\n".join(scalars + tables) + "\n}\n"


def file_name(doc: dict[str, Any]) -> str:
    """``<experiment>-<run key>.json``, any character outside ``[A-Za-z0-9._-]`` replaced by ``_``."""
    return re.sub(r"[^A-Za-z0-9._-]", "_", f"{doc['experiment']}-{doc['run_key']}") + ".json"


@dataclass
class ExportResult:
    written: list[Path]
    unchanged: list[Path]
    weights: int = 0  # run files that carry the run's policy
    weight_bytes: int = 0  # their policy files' total size

    @property
    def files(self) -> list[Path]:
        return sorted(self.written + self.unchanged)


def exported_experiments() -> tuple[str, ...]:
    """What ``mask export`` writes: every declared experiment and the ad-hoc runs of ``mask train``."""
    return tuple(dict.fromkeys((*declared_experiments(), schema.DEFAULT_EXPERIMENT)))


def default_out_dir() -> Path:
    """``$MASK_HOME/reports`` (the working directory's ``reports`` when MASK_HOME is unset)."""
    return paths.project_home() / "reports"


def _inside(folder: Path, path: Path) -> bool:
    base = Path(os.path.abspath(folder))
    return Path(os.path.abspath(path)).is_relative_to(base)


def run_policy(client, run, experiment: str) -> bytes | None:
    """The compressed policy of a finished run, or None if the store has no weights of it: the run's own
    ``model.pt`` (the final networks the trainer logs), else the policy an import logged, else the run's
    final checkpoint in the store's run folder (``runs/checkpoints/<experiment>/<run key>/checkpoint.pt``)."""
    from unittest import mock

    from mask import checkpoint, policy

    run_id = run.info.run_id
    names = {f.path for f in store.retry(client.list_artifacts, run_id) if not f.is_dir}
    quiet = mock.patch.dict(os.environ, {"MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR": "false"})
    with tempfile.TemporaryDirectory() as tmp, quiet:
        if policy.POLICY_ARTIFACT in names:
            local = store.retry(client.download_artifacts, run_id, policy.POLICY_ARTIFACT, tmp)
            return Path(local).read_bytes()
        state = None
        if "model.pt" in names:
            import torch

            local = store.retry(client.download_artifacts, run_id, "model.pt", tmp)
            state = torch.load(local, map_location="cpu", weights_only=True)
        else:
            key = run.data.tags.get(schema.TAG_RUN_KEY, "")
            try:
                path = checkpoint.checkpoint_dir(experiment, key) / checkpoint.CHECKPOINT_NAME
            except paths.BadNameError:
                return None
            if not path.is_file() or checkpoint.verify(path) is False:  # none, or damaged on disk
                return None
            state = checkpoint.load_checkpoint(path)
            if state.get("run_key") != key:
                return None
    cfg = state.get("config") or _logged_config(client, run_id)
    if cfg is None or "learner" not in state:
        return None
    return policy.policy_bytes(cfg, policy.controller_state(state["learner"]))


def _logged_config(client, run_id: str) -> dict | None:
    with tempfile.TemporaryDirectory() as tmp:
        try:
            local = store.retry(client.download_artifacts, run_id, "config.json", tmp)
        except Exception:  # noqa: BLE001 - no config artifact: no policy either
            return None
        return json.loads(Path(local).read_text())


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text[:200]}" if text else type(exc).__name__


def policy_file_name(doc: dict[str, Any]) -> str:
    """The policy file beside a run file: ``<experiment>-<run key>.policy.pt.xz``."""
    from mask.policy import POLICY_SUFFIX

    return file_name(doc)[: -len(".json")] + POLICY_SUFFIX


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    tmp.replace(path)


def export_runs(
    out_dir: str | Path | None = None,
    profile: str | None = None,
    uri: str | None = None,
    echo: Callable[[str], None] = print,
    weights: bool = True,
    experiments: Sequence[str] | None = None,
    statuses: Sequence[str] = FINISHED_ONLY,
    run_ids: Collection[str] | None = None,
    flat: bool = False,
) -> ExportResult:
    """Write every FINISHED run of the exported experiments (of budget ``profile``, or all budgets) to
    ``out_dir/<budget>/runs/<experiment>-<run key>.json`` (``out_dir`` default ``$MASK_HOME/reports``), with
    the run's policy beside it when the store has its weights (``weights``). A file whose content would not
    change is left as is. Every path is worked out and checked before the first file is written: a budget tag
    that is not a plain folder name, or a path that would leave ``out_dir``, is a ``TransferError`` and
    nothing is written. ``experiments``: these experiment names instead of ``exported_experiments()``.
    For a study's runs (``mask.study_transfer``): ``statuses`` other than FINISHED (a pruned trial's runs are
    KILLED), only the runs ``run_ids``, and ``flat``: ``out_dir/runs/`` whatever the budget."""
    from mask import policy

    out = Path(out_dir) if out_dir is not None else default_out_dir()
    c = store.client(uri)
    result = ExportResult([], [])
    query = (
        f"attributes.status = '{_FINISHED}'"
        if tuple(statuses) == FINISHED_ONLY
        else "attributes.status != 'RUNNING'"  # filtered by ``statuses`` below
    )
    if profile:
        _check_path_name(profile, "profile", "reports/")
        query += f" and tags.`{schema.TAG_PROFILE}` = {tracking.quote(profile)}"
    planned: list[tuple[Path, str, bytes | None]] = []
    for name in experiments if experiments is not None else exported_experiments():
        exp = store.retry(c.get_experiment_by_name, name)
        if exp is None or exp.lifecycle_stage != "active":
            continue
        for run in sorted(tracking.search_runs(exp.experiment_id, query, c=c), key=lambda r: r.info.run_id):
            if run.info.status not in statuses or (run_ids is not None and run.info.run_id not in run_ids):
                continue
            if not run.data.tags.get(schema.TAG_RUN_KEY):
                echo(f"  skipped run {run.info.run_id} of {name}: no {schema.TAG_RUN_KEY} tag")
                continue
            profile_tag = run.data.tags.get(schema.TAG_PROFILE, "untagged")
            try:
                _check_path_name(
                    profile_tag, f"tag {schema.TAG_PROFILE} of run {run.info.run_id}", "reports/"
                )
                _check_path_name(run.data.tags[schema.TAG_RUN_KEY], f"run key of run {run.info.run_id}")
            except TransferError as exc:
                raise TransferError(f"nothing exported: {exc}") from None
            doc = run_document(c, run)
            doc["experiment"] = name
            data = None
            if weights and run.data.tags.get(schema.TAG_ROLE) != "eval":
                try:
                    data = run_policy(c, run, run.data.tags.get(schema.TAG_EXPERIMENT) or name)
                except Exception as exc:  # noqa: BLE001 - unreadable weights: the run travels without them
                    echo(f"  run {run.info.run_id} of {name} exported without weights: {_one_line(exc)}")
            path = (out if flat else out / profile_tag) / RUNS_DIRNAME / file_name(doc)
            if not _inside(out, path):
                raise TransferError(
                    f"nothing exported: run {run.info.run_id} would be written to {path}, outside {out}"
                )
            beside = path.with_name(policy_file_name(doc))
            if data is not None and beside.is_file():
                old = beside.read_bytes()
                if old != data and policy.same_policy(old, data):  # the same weights, another torch / liblzma
                    data = old
            if data is not None:
                doc["weights"] = {
                    "file": policy_file_name(doc),
                    "format": policy.POLICY_FORMAT,
                    "bytes": len(data),
                    "sha256": policy.sha256(data),
                }
            planned.append((path, dumps(doc), data))
    for path, text, data in planned:
        path.parent.mkdir(parents=True, exist_ok=True)
        changed = not (path.exists() and path.read_text(encoding="utf-8") == text)
        if data is not None:
            result.weights += 1
            result.weight_bytes += len(data)
            beside = path.with_name(policy_file_name(json.loads(text)))
            if not (beside.exists() and beside.read_bytes() == data):
                _write_atomic(beside, data)
                changed = True
        if not changed:
            result.unchanged.append(path)
            continue
        _write_atomic(path, text.encode("utf-8"))
        result.written.append(path)
    return result


# ---- validation -----------------------------------------------------------------------------------------


def _str_map(value: Any, what: str, limit: int) -> dict[str, str]:
    if not isinstance(value, dict):
        raise TransferError(f"'{what}' must be an object of strings")
    for k, v in value.items():
        if not isinstance(v, str):
            raise TransferError(f"{what} {k!r} must be a string, got {type(v).__name__}")
        if not k or len(k) > MAX_KEY_LENGTH:
            raise TransferError(f"{what} name {k[:40]!r} must have 1..{MAX_KEY_LENGTH} characters")
        if len(v) > limit:
            raise TransferError(f"{what} {k!r} is longer than MLflow's {limit} characters")
    return value


def _metrics(value: Any) -> dict[str, dict[str, list]]:
    if not isinstance(value, dict):
        raise TransferError("'metrics' must be an object")
    for key, hist in value.items():
        if not key or len(key) > MAX_KEY_LENGTH:
            raise TransferError(f"metric name {key[:40]!r} must have 1..{MAX_KEY_LENGTH} characters")
        if not isinstance(hist, dict) or set(hist) != {"step", "timestamp", "value"}:
            raise TransferError(f"metric {key!r} must be an object with exactly 'step', 'timestamp', 'value'")
        steps, stamps, values = hist["step"], hist["timestamp"], hist["value"]
        if not all(isinstance(x, list) for x in (steps, stamps, values)):
            raise TransferError(f"metric {key!r}: 'step', 'timestamp' and 'value' must be lists")
        if not len(steps) == len(stamps) == len(values):
            raise TransferError(
                f"metric {key!r}: 'step', 'timestamp' and 'value' differ in length "
                f"({len(steps)}, {len(stamps)}, {len(values)})"
            )
        if not all(_is_int(s) for s in steps) or not all(_is_int(t) and t >= 0 for t in stamps):
            raise TransferError(f"metric {key!r}: steps and timestamps must be integers")
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
            raise TransferError(f"metric {key!r}: values must be numbers")
    return value


def _check_path_name(value: str, what: str, under: str = "runs/") -> str:
    try:
        return paths.check_name(value, what, under)
    except paths.BadNameError as exc:
        raise TransferError(str(exc)) from None


def validate(doc: Any, statuses: Sequence[str] = FINISHED_ONLY) -> dict[str, Any]:
    """A ``mask.run.v1`` document checked completely; raises ``TransferError`` naming the first problem.
    ``statuses``: the run statuses accepted (FINISHED for `mask import`)."""
    if not isinstance(doc, dict):
        raise TransferError("not a run file (expected a JSON object)")
    if doc.get("format") != FORMAT:
        raise TransferError(f"not a {FORMAT} run file (format {doc.get('format')!r})")
    missing, unknown = _KEYS - set(doc), set(doc) - _KEYS - {"weights"}
    if missing:
        raise TransferError(f"missing key(s) {sorted(missing)}")
    if unknown:
        raise TransferError(f"unknown key(s) {sorted(unknown)}")
    for key in ("experiment", "run_key"):
        if not isinstance(doc[key], str) or not doc[key].strip():
            raise TransferError(f"'{key}' must be a non-empty string")
    # Every field that later names a folder or a file is checked as `mask train` checks it: the experiment
    # (runs/checkpoints/<experiment>/), the run key (runs/leases/<run key>.lock, the checkpoint folder) and the
    # budget tag (reports/<budget>/ of `mask export` and `mask figures`).
    _check_path_name(doc["experiment"], "experiment")
    _check_path_name(doc["run_key"], "run_key")
    if doc["status"] not in statuses:
        raise TransferError(f"only {'/'.join(statuses)} runs are imported, this one is {doc['status']!r}")
    tags = validate_content(doc)
    if tags.get(schema.TAG_RUN_KEY) != doc["run_key"]:
        raise TransferError(
            f"tag {schema.TAG_RUN_KEY} ({tags.get(schema.TAG_RUN_KEY)!r}) differs from "
            f"run_key {doc['run_key']!r}"
        )
    if schema.TAG_PROFILE in tags:
        _check_path_name(tags[schema.TAG_PROFILE], f"tag {schema.TAG_PROFILE}", "reports/")
    if tags.get(schema.TAG_EXPERIMENT, doc["experiment"]) != doc["experiment"]:
        raise TransferError(
            f"tag {schema.TAG_EXPERIMENT} ({tags[schema.TAG_EXPERIMENT]!r}) differs from "
            f"experiment {doc['experiment']!r}"
        )
    if "weights" in doc:
        _weights_entry(doc)
    artifacts = doc["artifacts"]
    if not isinstance(artifacts, dict):
        raise TransferError("'artifacts' must be an object")
    for path, content in artifacts.items():
        if path not in ARTIFACTS:
            raise TransferError(f"artifact {path!r} is not one that travels ({', '.join(ARTIFACTS)})")
        if not isinstance(content, dict):
            raise TransferError(f"artifact {path!r} must be a JSON object")
    return doc


def validate_content(doc: dict[str, Any]) -> dict[str, str]:
    """The run name, times, tags, params and metrics of a run document (also of one without a run key, such as
    a study's parent run); returns the tags."""
    if not isinstance(doc.get("run_name"), str):
        raise TransferError("'run_name' must be a string")
    for key in ("start_time", "end_time"):
        if doc.get(key) is not None and not (_is_int(doc[key]) and doc[key] >= 0):
            raise TransferError(f"'{key}' must be milliseconds since the epoch or null")
    tags = _str_map(doc.get("tags"), "tag", tracking.MAX_TAG_VAL_LENGTH)
    _str_map(doc.get("params"), "param", tracking.MAX_PARAM_VAL_LENGTH)
    _metrics(doc.get("metrics"))
    return tags


def _weights_entry(doc: dict[str, Any]) -> dict[str, Any]:
    from mask.policy import POLICY_FORMAT

    w = doc["weights"]
    if not isinstance(w, dict) or set(w) != {"file", "format", "bytes", "sha256"}:
        raise TransferError("'weights' must be an object with exactly 'file', 'format', 'bytes', 'sha256'")
    if w["file"] != policy_file_name(doc):  # a plain name beside the run file, never a path
        raise TransferError(f"'weights' file must be {policy_file_name(doc)!r}, got {w['file']!r}")
    if w["format"] != POLICY_FORMAT:
        raise TransferError(f"'weights' format must be {POLICY_FORMAT!r}, got {w['format']!r}")
    if not (_is_int(w["bytes"]) and w["bytes"] > 0):
        raise TransferError("'weights' bytes must be a positive integer")
    if not (isinstance(w["sha256"], str) and re.fullmatch(r"[0-9a-f]{64}", w["sha256"])):
        raise TransferError("'weights' sha256 must be 64 hexadecimal digits")
    return w


def read_weights(path: str | Path, doc: dict[str, Any]) -> bytes | None:
    """The policy file a validated run file names (beside it), checked against its size and SHA-256 and read
    as a policy; None if the run file carries no weights. ``TransferError`` names the file."""
    from mask import policy

    if "weights" not in doc:
        return None
    w = doc["weights"]
    beside = Path(path).with_name(w["file"])
    try:
        data = beside.read_bytes()
    except OSError as exc:
        raise TransferError(f"{path}: its weights {beside} cannot be read ({exc.strerror or exc})") from None
    if len(data) != w["bytes"] or policy.sha256(data) != w["sha256"]:
        raise TransferError(
            f"{beside}: checksum mismatch ({len(data)} bytes, expected {w['bytes']} with the SHA-256 its run "
            "file names): damaged or replaced"
        )
    try:
        policy.read_policy(data, str(beside))
    except policy.PolicyError as exc:
        raise TransferError(str(exc)) from None
    return data


def read_json(path: Path, error: type[Exception] = TransferError) -> Any:
    """The JSON document in ``path``; ``error`` (one line naming the file) if it cannot be read or parsed."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"{path}: cannot read: {exc}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise error(f"{path}: not valid JSON, truncated or damaged ({exc})") from None


def read(path: str | Path, statuses: Sequence[str] = FINISHED_ONLY) -> dict[str, Any]:
    """Read and validate one run file; ``TransferError`` names the file and the problem."""
    path = Path(path)
    doc = read_json(path)
    try:
        return validate(doc, statuses)
    except TransferError as exc:
        raise TransferError(f"{path}: {exc}") from None


def expand_paths(paths: Iterable[str | Path]) -> list[Path]:
    """Files as given; a folder gives its ``*.json`` files (sorted). A path that does not exist is an error."""
    files: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            files.extend(sorted(f for f in p.glob("*.json") if f.is_file()))
        elif p.is_file():
            files.append(p)
        else:
            raise TransferError(f"{p}: no such file or folder")
    return list(dict.fromkeys(files))


# ---- import ----------------------------------------------------------------------------------------------


@dataclass
class ImportResult:
    imported: list[Path]
    present: list[Path]  # a FINISHED run with that key is already in the store
    conflicts: list[str]  # a run in another state has that key: not imported (one line each)
    without_weights: list[Path] = field(default_factory=list)  # imported training runs with no policy file
    weights_added: int = 0  # runs already present without weights that got the policy their file carries


def load_all(
    paths: Sequence[str | Path], statuses: Sequence[str] = FINISHED_ONLY
) -> list[tuple[Path, dict[str, Any], bytes | None]]:
    """Every file (and the policy file it names) read and validated before anything is written; one error
    line naming every bad file. Returns (file, document, policy bytes or None) per distinct run."""
    files = expand_paths(paths)
    docs, errors = [], []
    weights: dict[Path, bytes | None] = {}
    for f in files:
        try:
            doc = read(f, statuses)
            weights[f] = read_weights(f, doc)
            docs.append((f, doc))
        except TransferError as exc:
            errors.append(str(exc))
    if errors:
        more = (
            f" (and {len(errors) - 1} more bad file(s): "
            + ", ".join(e.split(": ", 1)[0] for e in errors[1:])
            + ")"
            if len(errors) > 1
            else ""
        )
        raise TransferError(f"nothing imported: {errors[0]}{more}")
    seen: dict[tuple[str, str], tuple[Path, dict]] = {}
    unique = []
    for f, doc in docs:
        key = (doc["experiment"], doc["run_key"])
        if key in seen:
            if seen[key][1] != doc:
                raise TransferError(
                    f"nothing imported: {seen[key][0]} and {f} hold different runs with the same "
                    f"run key {doc['run_key']} in experiment {doc['experiment']}"
                )
            continue
        seen[key] = (f, doc)
        unique.append((f, doc, weights[f]))
    return unique


def _batches(tags: list, params: list, metrics: list):
    """MLflow's batch limits: at most 100 tags, 100 params and 1000 entities in all per ``log_batch``."""
    n, total = tracking.MAX_PARAMS_TAGS_PER_BATCH, tracking.MAX_METRICS_PER_BATCH
    while tags or params or metrics:
        t, tags, p, params = tags[:n], tags[n:], params[:n], params[n:]
        room = total - len(t) - len(p)
        m, metrics = metrics[:room], metrics[room:]
        yield t, p, m


def _has_weights(c, run_id: str) -> bool:
    from mask.policy import POLICY_ARTIFACT

    names = {f.path for f in store.retry(c.list_artifacts, run_id)}
    return bool(names & {POLICY_ARTIFACT, "model.pt"})


def _log_policy(c, run_id: str, weights: bytes) -> None:
    from mask.policy import POLICY_ARTIFACT

    with tempfile.TemporaryDirectory() as tmp:
        local = Path(tmp) / POLICY_ARTIFACT
        local.write_bytes(weights)
        store.retry(c.log_artifact, run_id, str(local))


def create_run(c, experiment_id: str, doc: dict[str, Any], weights: bytes | None = None) -> str:
    """One run with everything in the document (and its policy, as the artifact ``POLICY_ARTIFACT``); its
    status (FINISHED, or KILLED / FAILED for a study's runs) last; deleted again if the store fails half-way."""
    from mlflow.entities import Metric, Param, RunTag

    run_name = doc["run_name"] or doc["tags"].get(_RUN_NAME_TAG) or None
    tags = [RunTag(k, v) for k, v in sorted(doc["tags"].items()) if k != _RUN_NAME_TAG]
    params = [Param(k, v) for k, v in sorted(doc["params"].items())]
    metrics = [
        Metric(key, float(v), int(t), int(s))
        for key, h in sorted(doc["metrics"].items())
        for s, t, v in zip(h["step"], h["timestamp"], h["value"])
    ]
    run = store.retry(c.create_run, experiment_id, start_time=doc["start_time"], run_name=run_name)
    run_id = run.info.run_id
    try:
        for t, p, m in _batches(tags, params, metrics):
            store.retry(c.log_batch, run_id, metrics=m, params=p, tags=t)
        for path, content in sorted(doc["artifacts"].items()):
            store.retry(c.log_dict, run_id, content, path)
        if weights is not None:
            _log_policy(c, run_id, weights)
        store.retry(c.set_terminated, run_id, doc.get("status", _FINISHED), end_time=doc["end_time"])
    except BaseException:
        with contextlib.suppress(Exception):
            store.retry(c.delete_run, run_id)
        raise
    return run_id


def _existing(c, experiment_id: str) -> dict[str, Any]:
    """run key -> the newest active run with that key (as ``tracking.find_run`` picks it), one query."""
    out: dict[str, Any] = {}
    for run in tracking.search_runs(experiment_id, c=c):  # newest first
        out.setdefault(run.data.tags.get(schema.TAG_RUN_KEY, ""), run)
    return out


def import_runs(
    paths: Sequence[str | Path], uri: str | None = None, statuses: Sequence[str] = FINISHED_ONLY
) -> ImportResult:
    """Load run files into the store (see the module docstring). Raises ``TransferError`` (nothing imported)
    for a bad file. ``statuses``: the run statuses accepted (a study's runs: also KILLED and FAILED); a run
    already in the store with the file's status counts as present."""
    docs = load_all(paths, statuses)
    result = ImportResult([], [], [])
    if not docs:
        return result
    c = store.client(uri)
    names = sorted({doc["experiment"] for _, doc, _ in docs})
    exp_ids = {name: tracking.get_or_create_experiment(name, c=c) for name in names}
    runs = {name: _existing(c, exp_id) for name, exp_id in exp_ids.items()}
    todo = []
    for f, doc, weights in docs:
        existing = runs[doc["experiment"]].get(doc["run_key"])
        if existing is None:
            todo.append((f, doc, weights))
        elif existing.info.status == doc["status"]:
            result.present.append(f)
            if weights is not None and not _has_weights(c, existing.info.run_id):
                _log_policy(c, existing.info.run_id, weights)
                result.weights_added += 1
        else:
            result.conflicts.append(
                f"{f}: a {existing.info.status} run with run key {doc['run_key']} is already "
                f"in experiment {doc['experiment']} (run {existing.info.run_id}); not imported"
            )
    for f, doc, weights in todo:
        create_run(c, exp_ids[doc["experiment"]], doc, weights)
        result.imported.append(f)
        if weights is None and doc["tags"].get(schema.TAG_ROLE) != "eval":
            result.without_weights.append(f)
    return result
