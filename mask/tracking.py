"""MLflow experiments and runs: race-safe experiment creation, run lookup by run key, copying a finished run,
and batched logging within MLflow's limits.

Every function takes an optional ``MlflowClient`` (``c``; the project's store, ``mask.store.client()``, if
None) and retries a busy store (``mask.store.retry``).
"""

from __future__ import annotations

import os
import random
import tempfile
import time
from collections.abc import Iterable, Mapping
from typing import Any

from mask import schema
from mask.store import RETRY_ATTEMPTS, TrackingError, artifact_root, client, retry

# MLflow's own limits (mlflow.utils.validation), checked against MLflow 3.18.
MAX_PARAMS_TAGS_PER_BATCH = 100
MAX_METRICS_PER_BATCH = 1000
MAX_PARAM_VAL_LENGTH = 6000
MAX_TAG_VAL_LENGTH = 8000

_TRUNC_MARK = "...[truncated]"


def _c(c):
    return c if c is not None else client()


# MLflow 3's UI opens an experiment by its kind: untagged ones land on the GenAI onboarding page, this kind on
# the runs table and the metric charts of model training.
EXPERIMENT_KIND_TAG = "mlflow.experimentKind"
EXPERIMENT_KIND = "custom_model_development"


def get_or_create_experiment(name: str, c=None) -> str:
    """The id of experiment ``name``, created (with the artifact location beside the store) if missing.
    Race-safe: if another process creates it at the same moment, its id is returned."""
    from mlflow.exceptions import MlflowException

    c = _c(c)
    uri = c.tracking_uri
    for _ in range(RETRY_ATTEMPTS):
        exp = retry(c.get_experiment_by_name, name)
        if exp is not None:
            if exp.lifecycle_stage != "active":
                raise TrackingError(
                    f"MLflow experiment {name!r} (id {exp.experiment_id}) is deleted; restore it "
                    f"(`mlflow experiments restore --experiment-id {exp.experiment_id}`) or pick another name"
                )
            if (
                exp.tags.get(EXPERIMENT_KIND_TAG) != EXPERIMENT_KIND
            ):  # made by an older version of the project
                retry(c.set_experiment_tag, exp.experiment_id, EXPERIMENT_KIND_TAG, EXPERIMENT_KIND)
            return exp.experiment_id
        try:
            return retry(
                c.create_experiment,
                name,
                artifact_location=artifact_root(uri),
                tags={EXPERIMENT_KIND_TAG: EXPERIMENT_KIND},
            )
        except MlflowException:
            # Most likely created concurrently (unique name): look it up again.
            time.sleep(random.uniform(0.05, 0.3))
    exp = retry(c.get_experiment_by_name, name)
    if exp is None:
        raise TrackingError(f"could not create MLflow experiment {name!r} on {uri}")
    return exp.experiment_id


def quote(value: str) -> str:
    """``value`` as a quoted string literal of an MLflow search filter."""
    return "'" + str(value).replace("\\", "\\\\").replace("'", "\\'") + "'"


def search_runs(experiment_ids: str | Iterable[str], filter_string: str = "", c=None, max_results=None):
    """All active runs matching ``filter_string`` (paged), newest first."""
    c = _c(c)
    ids = [experiment_ids] if isinstance(experiment_ids, str) else list(experiment_ids)
    out, token = [], None
    while True:
        page = retry(
            c.search_runs,
            ids,
            filter_string=filter_string,
            max_results=min(max_results or 1000, 1000),
            order_by=["attributes.start_time DESC"],
            page_token=token,
        )
        out.extend(page)
        token = page.token
        if not token or (max_results and len(out) >= max_results):
            return out[:max_results] if max_results else out


def find_run(experiment_id: str, run_key: str, c=None):
    """The (newest) active run tagged ``schema.TAG_RUN_KEY == run_key`` in the experiment, or None."""
    runs = search_runs(experiment_id, f"tags.`{schema.TAG_RUN_KEY}` = {quote(run_key)}", c=c, max_results=1)
    return runs[0] if runs else None


def find_finished_anywhere(run_key: str, c=None):
    """A FINISHED active run tagged ``run_key`` in any experiment of the store, or None."""
    c = _c(c)
    ids = [e.experiment_id for e in retry(c.search_experiments)]
    if not ids:
        return None
    runs = search_runs(
        ids,
        f"tags.`{schema.TAG_RUN_KEY}` = {quote(run_key)} and attributes.status = 'FINISHED'",
        c=c,
        max_results=1,
    )
    return runs[0] if runs else None


def copy_run(source_run_id: str, experiment_id: str, tags: Mapping[str, Any] | None = None, c=None) -> str:
    """Copy a finished run into another experiment: params, tags (plus ``tags``, which win), every metric
    history with its steps and timestamps, and every artifact; the copy is tagged ``schema.TAG_COPIED_FROM``
    with the source run id and ends FINISHED. Used when the same run key (same resolved config, seed and
    results version, hence the same numbers) is declared by two experiments, so it is trained once."""
    from mlflow.entities import Metric

    c = _c(c)
    src = get_run(source_run_id, c=c)
    all_tags = {k: v for k, v in src.data.tags.items() if not k.startswith("mlflow.")}
    all_tags.update(tags or {})
    all_tags[schema.TAG_COPIED_FROM] = source_run_id
    run_id = create_run(experiment_id, src.info.run_name, all_tags, c=c)
    try:
        log_params(run_id, src.data.params, c=c)
        items = [
            Metric(m.key, m.value, m.timestamp, m.step)
            for key in src.data.metrics
            for m in metric_history(source_run_id, key, c=c)
        ]
        for chunk in _chunks(items, MAX_METRICS_PER_BATCH):
            retry(c.log_batch, run_id, metrics=chunk)
        if retry(c.list_artifacts, source_run_id):
            from unittest import mock  # it imports asyncio: not when this module is imported

            quiet = mock.patch.dict(os.environ, {"MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR": "false"})
            with tempfile.TemporaryDirectory() as tmp, quiet:
                local = retry(c.download_artifacts, source_run_id, "", tmp)
                retry(c.log_artifacts, run_id, local)
    except BaseException:
        retry(c.delete_run, run_id)  # nothing half-copied stays active
        raise
    set_terminated(run_id, "FINISHED", c=c)
    return run_id


def _str_val(value: Any, limit: int) -> str:
    s = value if isinstance(value, str) else str(value)
    return s if len(s) <= limit else s[: limit - len(_TRUNC_MARK)] + _TRUNC_MARK


def create_run(
    experiment_id: str, run_name: str | None = None, tags: Mapping[str, Any] | None = None, c=None
) -> str:
    """Create a run (status RUNNING) and return its id. Tag values are stringified."""
    c = _c(c)
    tags = {k: _str_val(v, MAX_TAG_VAL_LENGTH) for k, v in (tags or {}).items()}
    run = retry(c.create_run, experiment_id, tags=tags, run_name=run_name)
    return run.info.run_id


def _chunks(items: list, n: int):
    for i in range(0, len(items), n):
        yield items[i : i + n]


def log_params(run_id: str, params: Mapping[str, Any], c=None) -> None:
    """Log params in batches of at most 100; values are stringified and cut to MLflow's 6000 characters.
    Re-logging the same values (after a resume) is allowed by MLflow."""
    from mlflow.entities import Param

    c = _c(c)
    items = [Param(str(k), _str_val(v, MAX_PARAM_VAL_LENGTH)) for k, v in params.items()]
    for chunk in _chunks(items, MAX_PARAMS_TAGS_PER_BATCH):
        retry(c.log_batch, run_id, params=chunk)


def set_tags(run_id: str, tags: Mapping[str, Any], c=None) -> None:
    from mlflow.entities import RunTag

    c = _c(c)
    items = [RunTag(str(k), _str_val(v, MAX_TAG_VAL_LENGTH)) for k, v in tags.items()]
    for chunk in _chunks(items, MAX_PARAMS_TAGS_PER_BATCH):
        retry(c.log_batch, run_id, tags=chunk)


def log_metrics(
    run_id: str, metrics: Mapping[str, float], step: int, timestamp: int | None = None, c=None
) -> None:
    """Log several metrics at one step in one transaction (batches of at most 1000)."""
    from mlflow.entities import Metric

    c = _c(c)
    ts = int(time.time() * 1000) if timestamp is None else int(timestamp)
    items = [Metric(str(k), float(v), ts, int(step)) for k, v in metrics.items()]
    for chunk in _chunks(items, MAX_METRICS_PER_BATCH):
        retry(c.log_batch, run_id, metrics=chunk)


def metric_history(run_id: str, key: str, c=None) -> list:
    """The full history of one metric (``mlflow.entities.Metric``), sorted by step then timestamp."""
    hist = retry(_c(c).get_metric_history, run_id, key)
    return sorted(hist, key=lambda m: (m.step, m.timestamp))


def metric_steps(run_id: str, key: str, c=None) -> set[int]:
    """The steps at which ``key`` has been logged (to make re-logging after a resume idempotent)."""
    return {int(m.step) for m in metric_history(run_id, key, c=c)}


def set_terminated(run_id: str, status: str = "FINISHED", reason: str | None = None, c=None) -> None:
    """End a run with ``status`` (FINISHED, FAILED, KILLED); a FAILED run gets ``schema.TAG_FAILURE``."""
    c = _c(c)
    if status == "FAILED" or reason:
        set_tags(run_id, {schema.TAG_FAILURE: reason or "unknown failure"}, c=c)
    retry(c.set_terminated, run_id, status=status)


def log_artifact(run_id: str, path: str | os.PathLike, artifact_path: str | None = None, c=None) -> None:
    retry(_c(c).log_artifact, run_id, str(path), artifact_path)


def get_run(run_id: str, c=None):
    return retry(_c(c).get_run, run_id)
