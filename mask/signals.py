"""Signals as exceptions: SIGTERM (a cluster scheduler, Ray stopping a worker) and SIGINT (Ctrl-C) end a run
cleanly instead of killing the process where it stands (``mask.tracked_run`` documents what a run does then).

Kept free of heavy imports (no torch): the sweep driver installs the handlers too.
"""

from __future__ import annotations

import contextlib
import signal
import threading

__all__ = ["Terminated", "deferred_signals", "raise_pending", "reinstall", "signal_handlers"]


class Terminated(BaseException):
    """The process was asked to end by a signal (SIGTERM, SIGINT). A BaseException, as KeyboardInterrupt is, so
    that no ``except Exception`` on the way swallows it. ``safe``: raised between two training steps, so the
    trainer's state may be checkpointed."""

    def __init__(self, signum: int, safe: bool = False):
        super().__init__(signal.Signals(signum).name)
        self.signum, self.safe = signum, safe

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


# Inside ``deferred_signals`` (a training loop) a signal is only noted; ``raise_pending`` raises it at the loop's
# next safe point, between two steps, so that the state then checkpointed is that of whole steps.
_SIGNALS: dict = {"deferring": False, "pending": None, "installed": ()}


def _on_signal(signum, frame) -> None:
    if _SIGNALS["deferring"]:
        _SIGNALS["pending"] = signum
        return
    raise Terminated(signum)


@contextlib.contextmanager
def signal_handlers(signals: tuple[int, ...] = (signal.SIGTERM, signal.SIGINT)):
    """Turn ``signals`` into ``Terminated`` for the block (restored after it). Only the main thread can set
    handlers: elsewhere this does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.signal(s, _on_signal) for s in signals}
    outer = _SIGNALS["installed"]
    _SIGNALS["installed"] = tuple(signals)
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        _SIGNALS["pending"], _SIGNALS["installed"] = None, outer


def reinstall() -> None:
    """Put the handlers of the enclosing ``signal_handlers`` back: ``ray.init`` installs its own for SIGTERM in
    the driver (it aborts the process), so the sweep driver calls this once Ray is up."""
    if threading.current_thread() is threading.main_thread():
        for s in _SIGNALS["installed"]:
            signal.signal(s, _on_signal)


@contextlib.contextmanager
def deferred_signals():
    before = _SIGNALS["deferring"]
    _SIGNALS["deferring"] = True
    try:
        yield
    finally:
        _SIGNALS["deferring"] = before


def raise_pending() -> None:
    signum = _SIGNALS["pending"]
    if signum is not None:
        _SIGNALS["pending"] = None
        raise Terminated(signum, safe=True)
