"""Signals that end a run: SIGTERM (a farm queue's kill), SIGHUP (a closed terminal), SIGINT (Ctrl-C).

Inside :func:`signals_end_run` each of them raises :class:`RunInterrupted` in the main thread, so
the run unwinds through its normal cleanup (temporary files removed, nothing partial left) and the
command exits with ``128 + signal number``, as shells and schedulers expect.  While cleanup runs,
further signals are ignored; :func:`signals_deferred` holds them back around the final renames.

Python runs a signal handler wherever the main thread is, and an exception raised inside a
``__del__`` (a Warp array freed mid-frame, say) is printed and dropped.  So the signal is also kept
as pending, and :func:`raise_if_interrupted`, called between frames and before the outputs are
committed, raises it again: a signal is never lost, at worst it stops the run a frame later.
"""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager

__all__ = ["RunInterrupted", "raise_if_interrupted", "signals_deferred", "signals_end_run", "RUN_SIGNALS"]

RUN_SIGNALS = tuple(getattr(signal, name) for name in ("SIGTERM", "SIGHUP", "SIGINT") if hasattr(signal, name))


class RunInterrupted(BaseException):
    """A signal ended the run.  A BaseException, like KeyboardInterrupt, so that handlers for
    ordinary errors do not swallow it."""

    def __init__(self, signum: int):
        self.signum = int(signum)
        self.outputs_complete = False  # set when it arrived during the final renames
        super().__init__(f"stopped by {self.name}")

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


#: The signal that ended the run, once one arrived inside :func:`signals_end_run` (else None).
_pending: int | None = None


def _raise_interrupted(signum, frame):
    global _pending
    for sig in RUN_SIGNALS:  # a second signal must not cut the cleanup short
        signal.signal(sig, signal.SIG_IGN)
    _pending = int(signum)
    raise RunInterrupted(signum)


def raise_if_interrupted() -> None:
    """Raise :class:`RunInterrupted` if a run signal arrived (its first raise may have been dropped:
    see the module docstring)."""
    if _pending is not None:
        raise RunInterrupted(_pending)


@contextmanager
def signals_end_run():
    """Turn SIGTERM, SIGHUP and SIGINT into :class:`RunInterrupted` for the duration (main thread
    only; elsewhere Python delivers no signals and this does nothing)."""
    global _pending
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _pending = None
    previous = {sig: signal.signal(sig, _raise_interrupted) for sig in RUN_SIGNALS}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        _pending = None


@contextmanager
def signals_deferred():
    """Hold the run's signals back for a short critical section; one that arrived meanwhile is
    delivered when it ends."""
    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "pthread_sigmask"):
        yield
        return
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, RUN_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)
