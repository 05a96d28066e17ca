"""The MLflow store: where it is, opening it once (file lock, integrity checks), its client, and retrying
calls while SQLite is busy.

Where runs go:

* ``tracking_uri()`` is ``$MLFLOW_TRACKING_URI`` if set (e.g. an MLflow server on a cluster), else a SQLite
  database ``sqlite:///<runs_dir>/mlflow.db`` (``mask.paths.runs_dir``; never a ``./mlruns`` file store, which
  MLflow 3.x deprecates). Artifacts of experiments created on a SQLite store live beside the database in
  ``<db dir>/artifacts`` and are set explicitly as the experiment's ``artifact_location``.

Concurrency: SQLite has one writer at a time and MLflow creates its schema (alembic migrations) lazily when
a store is first opened, which races when several processes start at once. ``ensure_store`` creates the
database under an exclusive file lock beside it (``<db>.lock``, ``fcntl.flock``), once per process, and
``retry`` retries transient SQLite errors ("database is locked", OperationalError) a bounded number of
times with exponential backoff and jitter. MLflow itself sets ``PRAGMA busy_timeout`` on each session, so
a retry is only needed when a writer waited longer than that.

Integrity: a database file that is not a sound MLflow store (not SQLite, another program's tables, pages
damaged past the header) is refused read-only with ``TrackingError``, before SQLite or MLflow writes into it.

Callers never need ``mlflow.set_tracking_uri``: ``client()`` is an explicit ``MlflowClient``.
"""

from __future__ import annotations

import contextlib
import os
import random
import re
import sqlite3
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import mask  # noqa: F401  (keeps MLflow telemetry off unless the user opted in)
from mask.paths import runs_dir, under_home

T = TypeVar("T")

DB_NAME = "mlflow.db"
ARTIFACTS_DIRNAME = "artifacts"

RETRY_ATTEMPTS = 8
RETRY_BASE_S = 0.2
RETRY_MAX_S = 10.0

# Per-process counters, for tests and diagnostics: how often a transient error was retried, and whether
# this process is the one that created the SQLite schema.
STATS = {"retries": 0, "created_store": 0}

_lock = threading.Lock()
_ensured: set[str] = set()
_clients: dict[str, Any] = {}


class TrackingError(RuntimeError):
    """The store cannot be used (bad URI, corrupt database, deleted experiment): the message is one line
    naming the store and the problem; the CLI prints it and exits 2."""


# ---- where --------------------------------------------------------------------------------------------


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
    password in a server URL masked. A file under ``project_home()`` as written counts too when a folder on the
    way is a symlink elsewhere (e.g. ``runs/`` shared between checkouts): its resolved path is not under it."""
    if sqlite_path(uri) is not None:
        from sqlalchemy.engine import make_url

        rel = under_home(make_url(uri).database)
        if rel is not None:
            return f"sqlite:///$MASK_HOME/{rel}"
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

    try:  # read-only: nothing is written into (or beside) a file that is not a sound MLflow store
        tables = _table_names(db)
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


def _table_names(db: Path) -> set[str]:
    """The tables of SQLite file ``db``, read without writing anything.

    First over an ``immutable`` connection: no locks, and no -wal / -shm files created beside a file that may
    not be a store at all (a WAL not yet checkpointed is not seen: at worst a table is missed, and MLflow
    itself reports the problem). ``immutable`` also promises SQLite that nobody writes the file, which is
    false for a store in use: another process checkpointing its WAL at that moment makes the read see pages
    half-written ("database disk image is malformed"; eight processes opening a fresh store at once met it).
    So a failed read is repeated over a read-only connection that respects the writers' locks, and only its
    error is the file's."""

    def read(params: str, timeout: float = 5.0) -> set[str]:
        with contextlib.closing(sqlite3.connect(f"{db.as_uri()}?{params}", uri=True, timeout=timeout)) as con:
            return {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}

    try:
        return read("mode=ro&immutable=1")
    except sqlite3.DatabaseError:
        return read("mode=ro", timeout=10.0)


_checked: set[Path] = set()


def _quick_check(db: Path, uri: str) -> None:
    """``PRAGMA quick_check`` (every page's structure, not the indexes' contents: linear in the file's size)
    over a read-only connection, once per process and database: a store damaged past its header is reported
    before anything writes into it. A connection that respects the writers' locks, not ``immutable``, so that
    a checkpoint of the write-ahead log in progress in another process is never read half-done; a store
    busy beyond the timeout is not checked (the next process will)."""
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
