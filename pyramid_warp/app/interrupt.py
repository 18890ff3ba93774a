"""Signals that end a run: SIGTERM (a farm queue's kill), SIGHUP (a closed terminal), SIGINT (Ctrl-C).

Inside :func:`signals_end_run` each of them raises :class:`RunInterrupted` in the main thread, so
the run unwinds through its normal cleanup (temporary files removed, nothing partial left) and the
command exits with ``128 + signal number``, as shells and schedulers expect.  While cleanup runs,
further signals are ignored; :func:`signals_deferred` holds them back around the final renames.
"""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager

__all__ = ["RunInterrupted", "signals_deferred", "signals_end_run", "RUN_SIGNALS"]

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


def _raise_interrupted(signum, frame):
    for sig in RUN_SIGNALS:  # a second signal must not cut the cleanup short
        signal.signal(sig, signal.SIG_IGN)
    raise RunInterrupted(signum)


@contextmanager
def signals_end_run():
    """Turn SIGTERM, SIGHUP and SIGINT into :class:`RunInterrupted` for the duration (main thread
    only; elsewhere Python delivers no signals and this does nothing)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, _raise_interrupted) for sig in RUN_SIGNALS}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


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
