"""MLflow store resolution, run lookup by run key, and robust logging.

Where runs go:

* ``project_home()`` is ``$MASK_HOME`` if set, else the current working directory; ``runs_dir()`` is
  ``project_home() / "runs"``.
* ``tracking_uri()`` is ``$MLFLOW_TRACKING_URI`` if set (e.g. an MLflow server on a cluster), else a SQLite
  database ``sqlite:///<runs_dir>/mlflow.db`` (never a ``./mlruns`` file store, which MLflow 3.x deprecates).
  Artifacts of experiments created on a SQLite store live beside the database in ``<db dir>/artifacts`` and
  are set explicitly as the experiment's ``artifact_location``.

Concurrency: SQLite has one writer at a time and MLflow creates its schema (alembic migrations) lazily when
a store is first opened, which races when several processes start at once. ``ensure_store`` creates the
database under an exclusive file lock beside it (``<db>.lock``, ``fcntl.flock``), once per process, and every
call below retries transient SQLite errors ("database is locked", OperationalError) a bounded number of
times with exponential backoff and jitter. MLflow itself sets ``PRAGMA busy_timeout`` on each session, so
a retry is only needed when a writer waited longer than that.

Callers never need ``mlflow.set_tracking_uri``: every function works on an explicit ``MlflowClient``.
"""

from __future__ import annotations

import contextlib
import math
import os
import random
import re
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, TypeVar

import mask  # noqa: F401  (keeps MLflow telemetry off unless the user opted in)
from mask import schema

T = TypeVar("T")

DB_NAME = "mlflow.db"
ARTIFACTS_DIRNAME = "artifacts"

# MLflow's own limits (mlflow.utils.validation), checked against MLflow 3.18.
MAX_PARAMS_TAGS_PER_BATCH = 100
MAX_METRICS_PER_BATCH = 1000
MAX_PARAM_VAL_LENGTH = 6000
MAX_TAG_VAL_LENGTH = 8000

RETRY_ATTEMPTS = 8
RETRY_BASE_S = 0.2
RETRY_MAX_S = 10.0

_TRUNC_MARK = "...[truncated]"

# Per-process counters, for tests and diagnostics: how often a transient error was retried, and whether
# this process is the one that created the SQLite schema.
STATS = {"retries": 0, "created_store": 0}

_lock = threading.Lock()
_ensured: set[str] = set()
_clients: dict[str, Any] = {}


class TrackingError(RuntimeError):
    """The store cannot be used (bad URI, corrupt database, deleted experiment): the message is one line
    naming the store and the problem; the CLI prints it and exits 2."""


class BadNameError(ValueError):
    """An experiment name that cannot be used as a folder name (it becomes runs/checkpoints/<name>/)."""


# ---- where ------------------------------------------------------------------------------------------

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


def runs_dir() -> Path:
    return project_home() / "runs"


def default_tracking_uri() -> str:
    return f"sqlite:///{(runs_dir() / DB_NAME).as_posix()}"


def tracking_uri() -> str:
    """``$MLFLOW_TRACKING_URI`` if set, else ``sqlite:///<abs runs_dir>/mlflow.db``."""
    uri = os.environ.get("MLFLOW_TRACKING_URI", "").strip()
    return uri or default_tracking_uri()


def is_remote(uri: str) -> bool:
    return uri.startswith(("http://", "https://", "databricks"))


def sqlite_path(uri: str) -> Path | None:
    """The database file of a ``sqlite:///`` URI, else None."""
    if not uri.startswith("sqlite:"):
        return None
    from sqlalchemy.engine import make_url

    db = make_url(uri).database
    if not db or db == ":memory:":
        return None
    return Path(db).expanduser().resolve()


def shown_uri(uri: str) -> str:
    """``uri`` as written into reports and tags: a SQLite file under ``project_home()`` as
    ``sqlite:///$MASK_HOME/<path>`` (the same text on every machine, no folder of the machine that wrote it), a
    password in a server URL masked."""
    db = sqlite_path(uri)
    if db is not None and db.is_relative_to(project_home()):
        return f"sqlite:///$MASK_HOME/{db.relative_to(project_home()).as_posix()}"
    return re.sub(r"//([^:/@]+):[^@]*@", r"//\1:***@", uri)


def artifact_root(uri: str | None = None) -> str | None:
    """Artifact location for new experiments: ``$MASK_ARTIFACT_ROOT`` if set; beside the database for
    SQLite; None (the server decides, e.g. ``mlflow-artifacts:/``) for an MLflow server; else
    ``runs_dir()/artifacts``."""
    uri = uri or tracking_uri()
    explicit = os.environ.get("MASK_ARTIFACT_ROOT", "").strip()
    if explicit:
        return explicit
    if is_remote(uri):
        return None
    db = sqlite_path(uri)
    base = db.parent if db is not None else runs_dir()
    return (base / ARTIFACTS_DIRNAME).as_uri()


# ---- retries ----------------------------------------------------------------------------------------


def is_transient(exc: BaseException) -> bool:
    """A SQLite lock / operational error (possibly wrapped by MLflow) that is worth retrying."""
    import sqlalchemy.exc
    from mlflow.exceptions import MlflowException

    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, sqlalchemy.exc.OperationalError):
            return True
        if isinstance(e, MlflowException) and e.error_code == "TEMPORARILY_UNAVAILABLE":
            return True
        text = str(e).lower()
        if "database is locked" in text or "database is busy" in text or "operationalerror" in text:
            return True
        e = e.__cause__ or e.__context__
    return False


def retry(fn: Callable[..., T], *args: Any, attempts: int = RETRY_ATTEMPTS, **kwargs: Any) -> T:
    """Call ``fn`` and retry transient store errors with exponential backoff and full jitter."""
    for i in range(attempts):
        try:
            return fn(*args, **kwargs)
        except Exception as e:
            if i == attempts - 1 or not is_transient(e):
                raise
            STATS["retries"] += 1
            time.sleep(random.uniform(0.5, 1.0) * min(RETRY_MAX_S, RETRY_BASE_S * 2**i))
    raise AssertionError("unreachable")


# ---- the store ----------------------------------------------------------------------------------------


@contextlib.contextmanager
def _file_lock(path: Path):
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as fh:
        try:
            import fcntl
        except ImportError:  # pragma: no cover - Windows
            from filelock import FileLock

            with FileLock(str(path) + ".fl"):
                yield
            return
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


def _enable_wal(engine) -> None:
    """Switch the database to write-ahead logging (persistent in the file): readers no longer block the
    writer and each commit costs one append, which matters when many workers log at once. Local disks
    only (not NFS); set MASK_SQLITE_WAL=0 to keep SQLite's rollback journal."""
    import sqlalchemy

    with engine.connect() as conn:
        mode = conn.execute(sqlalchemy.text("PRAGMA journal_mode")).scalar()
        if str(mode).lower() != "wal":
            conn.execute(sqlalchemy.text("PRAGMA journal_mode=WAL"))


SQLITE_MAGIC = b"SQLite format 3\x00"


def _store_label(uri: str) -> str:
    origin = " (MLFLOW_TRACKING_URI)" if os.environ.get("MLFLOW_TRACKING_URI", "").strip() == uri else ""
    return f"MLflow store {uri}{origin}"


def _one_line(exc: BaseException) -> str:
    orig = getattr(exc, "orig", None)  # a SQLAlchemy error: the driver's own message, without the SQL
    if isinstance(orig, BaseException):
        exc = orig
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text[:300]}" if text else type(exc).__name__


def _check_sqlite_file(db: Path, uri: str) -> None:
    """A non-empty database file must start with SQLite's header; anything else is reported, not opened
    (SQLite and MLflow's migrations must never write into it)."""
    if db.is_dir():
        raise TrackingError(f"{_store_label(uri)}: {db} is a directory, not an SQLite database file")
    if not db.exists() or db.stat().st_size == 0:
        return
    try:
        with open(db, "rb") as fh:
            head = fh.read(len(SQLITE_MAGIC))
    except OSError as exc:
        raise TrackingError(f"{_store_label(uri)}: {db} cannot be read ({_one_line(exc)})") from None
    if head != SQLITE_MAGIC:
        raise TrackingError(
            f"{_store_label(uri)}: {db} is not an SQLite database (corrupt or another kind of "
            "file); move it aside (or restore a backup) to start a new store"
        )
    import sqlite3

    try:  # read-only: nothing is written into (or beside) a file that is not a sound MLflow store
        # immutable: no locks and no -wal / -shm files are created beside it (a WAL not yet checkpointed is
        # not seen: at worst a table is missed, and MLflow itself reports the problem)
        con = sqlite3.connect(f"{db.as_uri()}?mode=ro&immutable=1", uri=True)
        try:
            tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        finally:
            con.close()
    except sqlite3.DatabaseError as exc:
        if "locked" in str(exc) or "busy" in str(exc):
            return  # a writer at work: the store itself will wait for it
        raise TrackingError(
            f"{_store_label(uri)}: {db} cannot be read ({_one_line(exc)}); move it aside (or "
            "restore a backup) to start a new store"
        ) from None
    if tables and not tables & {"alembic_version", "experiments"}:
        raise TrackingError(
            f"{_store_label(uri)}: {db} is an SQLite database but not an MLflow store (tables: "
            f"{', '.join(sorted(tables)[:5])}); point MASK_HOME or MLFLOW_TRACKING_URI elsewhere"
        )
    _quick_check(db, uri)


_checked: set[Path] = set()


def _quick_check(db: Path, uri: str) -> None:
    """``PRAGMA quick_check`` (every page's structure, not the indexes' contents: linear in the file's size)
    over a read-only connection, once per process and database: a store damaged past its header is reported
    before anything writes into it. A connection that respects the writers' locks, not ``immutable``, so that
    a checkpoint of the write-ahead log in progress in another process is never read half-done; a store
    busy beyond the timeout is not checked (the next process will)."""
    import sqlite3

    with _lock:
        if db in _checked:
            return
    try:
        con = sqlite3.connect(f"{db.as_uri()}?mode=ro", uri=True, timeout=10.0)
        try:
            rows = [r[0] for r in con.execute("PRAGMA quick_check(5)")]
        finally:
            con.close()
    except sqlite3.DatabaseError as exc:
        text = str(exc)
        if "locked" in text or "busy" in text:
            return
        rows = [text]
    if rows != ["ok"]:
        raise TrackingError(
            f"{_store_label(uri)}: {db} is corrupt (SQLite quick_check: {' '.join(' '.join(rows).split())[:200]}); "
            "nothing was written to it: move it aside (or restore a backup) to start a new store, or try "
            "`sqlite3 <file> .recover` on a copy"
        )
    with _lock:
        _checked.add(db)


def store_error(exc: BaseException) -> TrackingError | None:
    """A TrackingError (one line) for an exception that says the SQLite store is damaged, found in ``exc``'s
    chain (a malformed page that quick_check could not see, met by a query), else None. The line quotes the
    database driver's own message, never the SQL statement around it."""
    import sqlite3

    import sqlalchemy.exc
    from mlflow.exceptions import MlflowException

    words = ("malformed", "not a database", "disk image")
    seen: set[int] = set()
    found: BaseException | None = None
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        orig = getattr(e, "orig", None)
        if isinstance(orig, sqlite3.DatabaseError) and any(w in str(orig) for w in words):
            found = orig
        elif isinstance(e, sqlite3.DatabaseError) and any(w in str(e) for w in words):
            found = e
        elif (
            found is None
            and isinstance(e, (sqlalchemy.exc.DatabaseError, MlflowException))
            and any(w in str(e) for w in words)
        ):
            found = sqlite3.DatabaseError(next(w for w in words if w in str(e)))
        e = e.__cause__ or e.__context__
    if found is None:
        return None
    return TrackingError(
        f"{_store_label(tracking_uri())} is corrupt ({_one_line(found)}); move it aside (or restore a backup) "
        "to start a new store"
    )


def check_store(uri: str | None = None) -> str:
    """Raise TrackingError (one line) if the store cannot be used, without creating or changing anything:
    a SQLite file is checked read-only, any other URI by building MLflow's client. Returns the URI."""
    from mlflow.tracking import MlflowClient

    uri = uri or tracking_uri()
    db = sqlite_path(uri)
    if db is not None:
        _check_sqlite_file(db, uri)
        return uri
    try:
        MlflowClient(tracking_uri=uri)
    except Exception as exc:  # noqa: BLE001
        raise TrackingError(f"{_store_label(uri)} cannot be used: {_describe_uri_error(uri, exc)}") from None
    return uri


def ensure_store(uri: str | None = None) -> str:
    """Create the SQLite database and run MLflow's schema migrations once, under an exclusive file lock
    (safe when several processes start at once). No-op for an MLflow server. Returns the URI."""
    uri = uri or tracking_uri()
    with _lock:
        if uri in _ensured:
            return uri
    db = sqlite_path(uri)
    if db is not None:
        from mlflow.store.tracking.sqlalchemy_store import SqlAlchemyStore

        with _file_lock(db.with_name(db.name + ".lock")):
            # Opening the store creates the tables and runs the migrations if needed, then verifies the
            # schema version; under the lock no other process is doing the same at this moment.
            _check_sqlite_file(db, uri)  # before SQLite or MLflow opens it: a bad file stays as it was
            (db.parent / ARTIFACTS_DIRNAME).mkdir(parents=True, exist_ok=True)
            if not (db.exists() and db.stat().st_size > 0):
                STATS["created_store"] += 1
            try:
                store = retry(SqlAlchemyStore, uri, artifact_root(uri))
                if os.environ.get("MASK_SQLITE_WAL", "1") not in ("0", "false", "no"):
                    _enable_wal(store.engine)
            except Exception as exc:  # noqa: BLE001
                raise TrackingError(
                    f"{_store_label(uri)} cannot be opened: {_one_line(exc)}; move the file "
                    "aside (or restore a backup) to start a new store"
                ) from None
            with contextlib.suppress(Exception):
                store.engine.dispose()
    with _lock:
        _ensured.add(uri)
    return uri


# ---- run leases ---------------------------------------------------------------------------------------

LEASES_DIRNAME = "leases"


def lease_path(run_key: str) -> Path:
    return home_path(LEASES_DIRNAME, check_name(run_key, "run key") + ".lock")


@contextlib.contextmanager
def lease(run_key: str, note: str = ""):
    """Try to take the lease of ``run_key``: an exclusive, non-blocking lock on ``runs/leases/<run key>.lock``,
    held until the block ends. Yields True if this process holds it, False if another process does (it is
    training that run now). The OS releases the lock when the holding process dies, so a killed run can be
    taken over at once; the files themselves stay (deleting a lock file races with its next user)."""
    path = lease_path(run_key)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows
        from filelock import FileLock, Timeout

        fl = FileLock(str(path) + ".fl")
        try:
            fl.acquire(timeout=0)
        except Timeout:
            yield False
            return
        try:
            yield True
        finally:
            fl.release()
        return
    with open(path, "a+") as fh:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            yield False
            return
        try:
            fh.seek(0)
            fh.truncate()
            fh.write(
                f"pid {os.getpid()} on {socket.gethostname()} since "
                f"{time.strftime('%Y-%m-%d %H:%M:%S')} {note}".rstrip()
                + "\n"
            )
            fh.flush()
            yield True
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


def lease_holder(run_key: str) -> str:
    """Who holds (or last held) the lease of ``run_key``, as its file says ("" if unknown)."""
    try:
        return lease_path(run_key).read_text().strip()
    except OSError:
        return ""


def lease_free(run_key: str) -> bool:
    """Whether nobody holds the lease of ``run_key`` at this moment (takes and releases it at once)."""
    with lease(run_key) as got:
        return got


def client(uri: str | None = None):
    """An ``MlflowClient`` for the resolved URI (the store is created first if it is SQLite)."""
    from mlflow.tracking import MlflowClient

    uri = ensure_store(uri)
    with _lock:
        c = _clients.get(uri)
        if c is None:
            try:
                c = MlflowClient(tracking_uri=uri)
            except Exception as exc:  # noqa: BLE001 - e.g. an unknown URI scheme
                raise TrackingError(
                    f"{_store_label(uri)} cannot be used: {_describe_uri_error(uri, exc)}"
                ) from None
            _clients[uri] = c
        return c


def _describe_uri_error(uri: str, exc: BaseException) -> str:
    text = str(exc)
    if "unsupported URI" in text or "Unexpected URI scheme" in text or "Could not find a registered" in text:
        scheme = uri.split(":", 1)[0] if ":" in uri else ""
        return (
            f"unsupported URI scheme {scheme!r}; use sqlite:///<path>, http(s)://<mlflow server>, "
            "postgresql://..., mysql://... (or unset MLFLOW_TRACKING_URI for runs/mlflow.db)"
        )
    return _one_line(exc)


def _c(c):
    return c if c is not None else client()


# ---- experiments and runs ------------------------------------------------------------------------------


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
    import tempfile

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
            from unittest import mock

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


def finite(value: float) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value)


# ---- the UI ---------------------------------------------------------------------------------------------


def ui_command(host: str = "127.0.0.1", port: int = 5000, uri: str | None = None) -> list[str]:
    uri = uri or tracking_uri()
    cmd = [
        sys.executable,
        "-m",
        "mlflow",
        "ui",
        "--backend-store-uri",
        uri,
        "--host",
        host,
        "--port",
        str(port),
    ]
    root = artifact_root(uri)
    if root and not is_remote(uri):
        cmd += ["--default-artifact-root", root]
    return cmd


UI_RUNS_QUERY = "workflowType=machine_learning"


def experiment_url(base: str, experiment_id: str, charts: bool = False) -> str:
    """The runs table (``charts``: the chart view) of one experiment in MLflow's UI. MLflow 3.18's UI keeps a
    global GenAI / model-training switch that defaults to GenAI: opened from its experiment list, or by the bare
    ``#/experiments/<id>`` link, an experiment lands on the GenAI overview ("send your first trace") whatever
    its ``mlflow.experimentKind`` tag says; ``workflowType=machine_learning`` opens the runs."""
    return f"{base}/#/experiments/{experiment_id}/runs?{UI_RUNS_QUERY}" + (
        "&compareRunsMode=CHART" if charts else ""
    )


def experiment_links(base: str, uri: str | None = None, limit: int = 20) -> list[str]:
    """One line per active experiment of the store: its name, run count and runs-table URL."""
    try:
        c = client(uri)
        exps = [e for e in retry(c.search_experiments) if e.name != "Default"][:limit]
        lines = []
        for e in exps:
            n = len(retry(c.search_runs, [e.experiment_id], "", max_results=1000))
            lines.append(f"  {e.name} ({n} runs): {experiment_url(base, e.experiment_id)}")
    except Exception:  # noqa: BLE001 - the links are a convenience; the server is what matters
        return []
    return (
        (["  experiments (runs tables; add &compareRunsMode=CHART for the charts):"] + lines) if lines else []
    )


def ui(host: str = "127.0.0.1", port: int = 5000) -> int:
    """Start ``mlflow ui`` over the project's store, bound to ``host`` (loopback by default), print the URL
    and wait until it is stopped (Ctrl-C). Returns its exit code."""
    uri = tracking_uri()
    if is_remote(uri):
        print(f"MLFLOW_TRACKING_URI points at a server already: open {uri}")
        return 0
    ensure_store(uri)
    cmd = ui_command(host, port, uri)
    print(f"MLflow UI over {uri}\n  open http://{host}:{port}  (Ctrl-C to stop)", flush=True)
    for line in experiment_links(f"http://{host}:{port}", uri):
        print(line, flush=True)
    import signal

    proc = subprocess.Popen(cmd, start_new_session=True)  # its own process group: the server and its workers

    def stop(*_):  # SIGTERM (e.g. `kill`, a supervisor) stops the server's whole group, as Ctrl-C does
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        return proc.wait()
    except KeyboardInterrupt:
        stop()
        proc.terminate()
        try:
            return proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            return proc.wait()
    finally:
        signal.signal(signal.SIGTERM, previous)
