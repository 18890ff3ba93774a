"""USD authoring on a thread of its own, overlapped with the next frame's device work.

The frame loop hands each frame's points over and goes on launching the next frame; a worker thread
authors them (``write`` / ``end_frame`` of the wrapped writer, in the order given).  The queue is
bounded, so a slow writer holds the frame loop back instead of letting memory grow on a long shot,
and the points are handed over in a small ring of reused host buffers (pinned on CUDA devices, so
the one device-to-host copy per frame runs at full speed): a buffer comes back into use only after
the worker has authored it.

An error on the worker stops it; the frame loop sees it at its next call (or at :meth:`close`),
raised from there with the worker's traceback chained, so a failed write never passes silently.
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass

import numpy as np
import warp as wp

_STOP = object()


@dataclass(frozen=True)
class HostFrame:
    """One mesh's solved frame as the device hands it over, in one copy: ``packed`` holds the
    mesh-local float32 points followed by the extent's min and max corners (``num_points + 2``
    vec3f on the host, pinned on CUDA)."""

    packed: wp.array
    num_points: int

    def points(self) -> np.ndarray:
        return self.packed.numpy()[: self.num_points]

    def extent(self) -> np.ndarray:
        return self.packed.numpy()[self.num_points:]


class BackgroundWriter:
    """Runs ``writer.write(path, t, points[, extent=])`` and ``writer.end_frame(t)`` on a worker thread.

    ``depth`` frames may wait in the queue.  :meth:`buffer` gives the host array to fill for a mesh
    (one of ``depth + 2`` per mesh, reused round-robin: at most ``depth`` queued, one being authored,
    one being filled).  Call :meth:`close` before finishing the wrapped writer.
    """

    def __init__(self, writer, meshes: dict, device: str, depth: int = 2):
        self.writer = writer
        self.depth = max(1, int(depth))
        pinned = wp.get_device(device).is_cuda
        self._rings = {
            path: [HostFrame(wp.empty(count + 2, dtype=wp.vec3f, device="cpu", pinned=pinned), count)
                   for _ in range(self.depth + 2)]
            for path, count in meshes.items()
        }
        self._next = {path: 0 for path in meshes}
        self._queue: queue.Queue = queue.Queue(maxsize=self.depth)
        self._error: BaseException | None = None
        self.busy_s = 0.0  # seconds the worker spent authoring (overlapped with the frame loop)
        self._thread = threading.Thread(target=self._run, name="pyramid-warp-writer", daemon=True)
        self._thread.start()

    def buffer(self, path) -> HostFrame:
        """The next host buffer to fill for mesh ``path`` (its points, then their extent)."""
        ring = self._rings[path]
        array = ring[self._next[path]]
        self._next[path] = (self._next[path] + 1) % len(ring)
        return array

    def write(self, path, t: float, points) -> None:
        """Queue ``points`` (a :class:`HostFrame` from :meth:`buffer`, or any (N, 3) array the
        caller will not change again) for mesh ``path`` at time ``t``."""
        self._put(("write", path, t, points))

    def end_frame(self, t: float) -> None:
        """Queue the end of frame ``t`` (after every mesh of it)."""
        self._put(("end_frame", t))

    def flush(self) -> None:
        """Wait until everything queued so far is authored (re-raises the worker's error)."""
        done = threading.Event()
        self._put(("flush", done))
        while not done.wait(0.1):
            if not self._thread.is_alive():
                break
        self._raise_if_failed()

    def close(self) -> None:
        """Wait until everything queued is authored and stop the worker; re-raises its error."""
        if self._thread.is_alive():
            self._put(_STOP, check=False)
            self._thread.join()
        self._raise_if_failed()

    def abort(self) -> None:
        """Stop the worker without authoring what is still queued (the run is failing anyway)."""
        while True:
            try:
                self._queue.get_nowait()
            except queue.Empty:
                break
        if self._thread.is_alive():
            self._queue.put(_STOP)
            self._thread.join()

    def __enter__(self) -> "BackgroundWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def _put(self, item, check: bool = True) -> None:
        if check:
            self._raise_if_failed()
        # A worker that died leaves the queue full: wait in slices so its error surfaces.
        while True:
            try:
                self._queue.put(item, timeout=0.1)
                return
            except queue.Full:
                if not self._thread.is_alive():
                    self._raise_if_failed()
                    return

    def _raise_if_failed(self) -> None:
        if self._error is not None:
            error, self._error = self._error, None
            raise error

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            began = time.perf_counter()
            try:
                if item[0] == "write":
                    _, path, t, points = item
                    if isinstance(points, HostFrame):
                        self.writer.write(path, t, points.points(), extent=points.extent())
                    else:
                        self.writer.write(path, t, np.asarray(points))
                elif item[0] == "end_frame":
                    self.writer.end_frame(item[1])
                else:
                    item[1].set()
            except BaseException as exc:  # noqa: BLE001 - handed to the frame loop, never lost
                self._error = exc
                return
            finally:
                self.busy_s += time.perf_counter() - began
