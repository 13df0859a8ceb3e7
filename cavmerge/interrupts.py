"""Ctrl-C (and SIGTERM) that stops: the signal is recorded, and honoured between steps.

CasADi polls Python's signal handlers during a solve and, when the default handler
raises `KeyboardInterrupt`, ends that solve as failed and carries on (it prints
``KeyboardInterrupt`` and returns): a run then finishes with one spoiled step instead
of stopping. Inside `deferred_sigint` the SIGINT and SIGTERM handlers only record the
signal, so every solve finishes normally; the loops that own the work (a run's steps, a
training's env steps) call `raise_if_interrupted` between steps, which raises
`Interrupted` (a `KeyboardInterrupt`) there, at a point where nothing is half done.

SIGTERM (``kill PID``, a batch scheduler's time limit, ``systemctl stop``) is treated as
Ctrl-C: outside `deferred_sigint` the handler `sigterm_raises` puts in place raises
`Interrupted` at once, as Python's default SIGINT handler does, so the same clean-up
runs (temporary folders removed, a training's checkpoint saved). `Interrupted.exit_code`
is the shell's code of the signal: 130 for SIGINT, 143 for SIGTERM.

Only the main thread can install a signal handler; elsewhere (and where a signal is
ignored, as SIGINT in a sweep's workers) the handler is left as it is.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType

SIGNALS = (signal.SIGINT, signal.SIGTERM)
_pending: list[int] = []  # the signal recorded inside `deferred_sigint` (the first one)
_depth = 0


class Interrupted(KeyboardInterrupt):
    """A stop asked for by SIGINT or SIGTERM (``signum``); a `KeyboardInterrupt`, so every
    ``except KeyboardInterrupt`` clean-up handles both."""

    def __init__(self, signum: int = signal.SIGINT) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


def exit_code(exc: BaseException) -> int:
    """The exit code of a command stopped by ``exc``: 128 + the signal (a plain
    `KeyboardInterrupt` is Python's own SIGINT: 130)."""
    return 128 + int(getattr(exc, "signum", signal.SIGINT))


def signal_name(exc: BaseException) -> str:
    """``SIGINT`` or ``SIGTERM``: the signal that stopped the command."""
    return signal.Signals(int(getattr(exc, "signum", signal.SIGINT))).name


def _record(signum: int, frame: FrameType | None) -> None:
    if not _pending:
        _pending.append(int(signum))


def _raise_terminated(signum: int, frame: FrameType | None) -> None:
    raise Interrupted(signum)


@contextmanager
def sigterm_raises() -> Iterator[None]:
    """Inside the block SIGTERM raises `Interrupted` (exit 143) instead of ending the
    process on the spot (which leaves the temporary folders and no checkpoint); main
    thread only, and not where SIGTERM is ignored or has a handler of its own."""
    old = None
    if threading.current_thread() is threading.main_thread():
        if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
            old = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old)


def by_signal(exc: BaseException) -> str:
    """`` by SIGTERM`` for a stop by SIGTERM, else nothing (Ctrl-C needs no name)."""
    return "" if exit_code(exc) == 130 else f" by {signal_name(exc)}"


@contextmanager
def deferred_sigint(raise_pending: bool = True) -> Iterator[None]:
    """SIGINT and SIGTERM set a flag instead of raising; `raise_if_interrupted` raises it.

    A signal still pending when the block ends is raised there as `Interrupted` (unless
    the block already ends with an exception), or, with ``raise_pending=False`` (the
    block's own last check decided), dropped."""
    global _depth
    old: dict[int, object] = {}
    if _depth == 0 and threading.current_thread() is threading.main_thread():
        _pending.clear()
        for sig in SIGNALS:
            handler = signal.getsignal(sig)
            if handler is not signal.SIG_IGN and handler is not None:
                old[sig] = handler
                signal.signal(sig, _record)
    _depth += 1
    try:
        yield
    finally:
        _depth -= 1
        for sig, handler in old.items():
            signal.signal(sig, handler)  # type: ignore[arg-type]
    if raise_pending:
        raise_if_interrupted()
    else:
        _pending.clear()


def interrupted() -> bool:
    """Whether a signal arrived inside `deferred_sigint` and was not raised yet."""
    return bool(_pending)


def raise_if_interrupted() -> None:
    """Raise `Interrupted` if a SIGINT or SIGTERM is pending (and clear it)."""
    if _pending:
        signum = _pending[0]
        _pending.clear()
        raise Interrupted(signum)
