"""Progress on the terminal: a bar on a TTY, one line per frame otherwise, and ALF_PROGRESS for farm
queues."""

from __future__ import annotations

import sys
import time


#: The ETA is shown once this many frames after the first are timed: the first frame carries the
#: one-off work (probes, first launches) and would make the estimate of a short run read minutes.
ETA_AFTER_FRAMES = 2


class Progress:
    """A bar on a terminal, else one flushed line per solved frame; optional ``ALF_PROGRESS NN%``
    lines on stdout for render-farm queues (Tractor, Deadline).  The ETA extrapolates the frames
    after the first (``ETA -`` until ETA_AFTER_FRAMES of them are timed)."""

    def __init__(self, stream=None, quiet: bool = False, alf: bool = False, bar: bool | None = None,
                 alf_stream=None):
        self.total = 1
        self.stream = stream if stream is not None else sys.stderr
        self.alf_stream = alf_stream if alf_stream is not None else sys.stdout
        self.quiet = quiet
        self.alf = alf
        self.bar = self.stream.isatty() if bar is None else bar
        self._last_percent = -1
        self._line_open = False
        self._first_done = None  # when the first frame ended
        self.done = 0

    def end_line(self) -> None:
        """End a bar left mid-line, so that a message printed next starts on its own line."""
        if self._line_open:
            self.stream.write("\n")
            self.stream.flush()
            self._line_open = False

    def note(self, text: str) -> None:
        """A line of information before the frames start (unless quiet)."""
        if not self.quiet:
            self.end_line()
            self.stream.write(text + "\n")
            self.stream.flush()

    def start(self, total: int) -> None:
        """Begin counting ``total`` solved frames."""
        self.total = max(int(total), 1)
        self.done = 0
        self._first_done = None

    def frame(self, t: float, iterations: int, residual: float | None, ms: float) -> None:
        self.done += 1
        now = time.perf_counter()
        if self._first_done is None:
            self._first_done = now
        eta = "-"
        if self.done - 1 >= ETA_AFTER_FRAMES:
            eta = _clock((now - self._first_done) / (self.done - 1) * (self.total - self.done))
        text = (f"frame {t:g} ({self.done}/{self.total})  iterations {iterations}  residual {'-' if residual is None else format(residual, '.3g')}  "
                f"{ms:.1f} ms  ETA {eta}")
        if not self.quiet:
            if self.bar:
                width = 24
                filled = int(width * self.done / self.total)
                end = "\n" if self.done == self.total else ""
                self.stream.write(f"\r[{'#' * filled}{'-' * (width - filled)}] {text}\x1b[K{end}")
                self._line_open = not end
            else:
                self.stream.write(text + "\n")
            self.stream.flush()
        percent = int(100 * self.done / self.total)
        if self.alf and percent != self._last_percent:
            self.alf_stream.write(f"ALF_PROGRESS {percent}%\n")
            self.alf_stream.flush()
            self._last_percent = percent


def _clock(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"
