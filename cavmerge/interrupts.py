"""Ctrl-C that stops: SIGINT is recorded, and honoured between steps.

CasADi polls Python's signal handlers during a solve and, when the default handler
raises `KeyboardInterrupt`, ends that solve as failed and carries on (it prints
``KeyboardInterrupt`` and returns): a run then finishes with one spoiled step instead
of stopping. Inside `deferred_sigint` the SIGINT handler only records the signal, so
every solve finishes normally; the loops that own the work (a run's steps, a training's
env steps) call `raise_if_interrupted` between steps, which raises `KeyboardInterrupt`
there, at a point where nothing is half done.

Only the main thread can install a signal handler; elsewhere (and where SIGINT is
ignored, as in a sweep's workers) `deferred_sigint` leaves the handler as it is.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType

_pending = threading.Event()
_depth = 0


def _record(signum: int, frame: FrameType | None) -> None:
    _pending.set()


@contextmanager
def deferred_sigint(raise_pending: bool = True) -> Iterator[None]:
    """SIGINT sets a flag instead of raising; `raise_if_interrupted` raises it.

    A SIGINT still pending when the block ends is raised there as `KeyboardInterrupt`
    (unless the block already ends with an exception), or, with ``raise_pending=False``
    (the block's own last check decided), dropped."""
    global _depth
    installed = False
    old = None
    if _depth == 0 and threading.current_thread() is threading.main_thread():
        old = signal.getsignal(signal.SIGINT)
        if old is not signal.SIG_IGN:
            _pending.clear()
            signal.signal(signal.SIGINT, _record)
            installed = True
    _depth += 1
    try:
        yield
    finally:
        _depth -= 1
        if installed:
            signal.signal(signal.SIGINT, old)
    if raise_pending:
        raise_if_interrupted()
    else:
        _pending.clear()


def interrupted() -> bool:
    """Whether a SIGINT arrived inside `deferred_sigint` and was not raised yet."""
    return _pending.is_set()


def raise_if_interrupted() -> None:
    """Raise `KeyboardInterrupt` if a SIGINT is pending (and clear it)."""
    if _pending.is_set():
        _pending.clear()
        raise KeyboardInterrupt
