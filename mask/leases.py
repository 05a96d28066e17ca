"""Run leases: which process is training a run key at this moment.

A lease is an exclusive, non-blocking ``flock`` on ``runs/leases/<run key>.lock``: ``train()`` holds the
lease of its run key while it trains, and a sweep leaves a run whose lease another process holds to that
process. The OS releases the lock when its process dies, so the lease of a killed run is free at once.
"""

from __future__ import annotations

import contextlib
import os
import socket
import time
from pathlib import Path

from mask.paths import check_name, home_path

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
