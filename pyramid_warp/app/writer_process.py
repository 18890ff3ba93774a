"""USD authoring in a process of its own, sharing neither the frame loop's thread nor its GIL.

Once the solve is one captured CUDA graph, what is left of a frame on the frame loop's thread is
USD authoring (new Vt arrays, the velocities and the layer's periodic saves: milliseconds a frame
for 100k points; benchmarks/RESULTS.md).  A writer thread cannot take it
off that thread's budget, because its USD calls hold the GIL a millisecond at a time
(background_writer's module doc).  Here a child process (app/writer_child.py) owns the
:class:`~pyramid_warp.usd.writer.DeltaLayerWriter`; each
mesh's frames are handed over in a :class:`~pyramid_warp.app.frame_ring.FrameRing` of slots in
memory both processes map, which
the device's one copy of a solved frame fills in place, and the frame loop sends a few bytes saying
where it lies.

Messages are pickled tuples over a socket pair, answered in order::

    frame loop -> child: ("init", {...}) once, then ("write", path, t, slot, has_extent, author),
                         ("end_frame", t, author), ("begin_run",), ("save",), ("finish",), ("abort",)
    child -> frame loop: ("ready",) once its imports are done, ("authored", frames, busy_s) after
                         each end_frame, ("saved",), ("finished", busy_s),
                         ("error", category, message, traceback)

The child runs in a session of its own, so a terminal's Ctrl-C or hang-up reaches only the frame
loop, which decides what happens to the run.  It never opens the input (``init`` carries the root
layer's metadata as text), writes only to the temporary files the run's OutputPlan reserved for
it, and exits when the frame loop's end of the socket closes, so a run
that dies never leaves it behind.  POSIX only (it passes file descriptors to the child).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
from multiprocessing.connection import Connection
from pathlib import Path

from typing import TYPE_CHECKING

import numpy as np
from pxr import Sdf, UsdUtils

from ..usd.writer import MeshOutput
from .frame_ring import FrameRing, ring_frames
from .input_watch import read_usdc_without_mmap

if TYPE_CHECKING:
    from .background_writer import HostFrame

#: The most memory the ring of handed-over frames takes by default: only a mesh too big for the
#: frames the loop holds at once exceeds it (``frame_ring.ring_frames``).
RING_BYTES = 256 << 20
#: How many frames the loop may run ahead of the child's authoring when the layer saves by bytes.
DEFAULT_DEPTH = 25
#: How long a child may take to import USD and say it is ready (it takes about 0.5 s; a program
#: that is not a Python interpreter may never answer).
STARTUP_TIMEOUT_S = 60.0
#: The module the child runs (``python -m``).
CHILD_MODULE = "pyramid_warp.app.writer_child"


class WriterProcessError(RuntimeError):
    """The writer process failed or exited; the child's traceback, when it sent one, is the cause."""


class _ChildTraceback(Exception):
    def __init__(self, text: str):
        super().__init__(text)

    def __str__(self) -> str:
        return "\n\n" + self.args[0]


class WriterProcess:
    """A :class:`~pyramid_warp.usd.writer.DeltaLayerWriter` running in a child process, with its
    interface: ``write``, ``end_frame``, ``save``, ``finish`` and ``abort``.

    Constructing it starts the child, which imports USD while the run reads and binds; :meth:`open`
    then gives it the layer to write and the :class:`~pyramid_warp.app.frame_ring.FrameRing` its
    frames come in (its own, or a
    pool's that its ``memory_file`` maps).  :meth:`frame_buffer` gives the ring's next frame to
    fill in place, and ``write`` hands such a frame over without copying it; any other array it
    copies into the ring, and the caller may reuse that array at once.  Up to ``depth`` frames may
    be handed over ahead of the child's authoring before the ring waits for it, so a slow child
    holds the frame loop back instead of letting memory grow.  An error in the child surfaces at
    the next call (an OSError as itself, anything else as WriterProcessError, with the child's
    traceback as its cause); ``busy_s`` is the child's time in USD authoring so far.  Leaving its
    ``with`` block without :meth:`finish` aborts it.
    """

    def __init__(self, memory_file=None):
        self._ready = False
        self._frames_sent = 0
        self._frames_authored = 0
        self.busy_s = 0.0
        self._ring = None
        self._owns_ring = False
        self._finished = False
        # Sized in open(); the descriptor is the child's from the start, a resize reaches it too.
        # Writers of one pool share the first one's (their frames come in one ring).
        self._memory_file = anonymous_memory_file() if memory_file is None else memory_file
        self._owns_memory_file = memory_file is None
        ours, theirs = socket.socketpair()
        try:
            self._executable = python_executable()
            self._process = subprocess.Popen(
                [self._executable, "-m", CHILD_MODULE, str(theirs.fileno()),
                 str(self._memory_file.fileno())],
                pass_fds=(theirs.fileno(), self._memory_file.fileno()), start_new_session=True,
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, env=_child_environment())
        finally:
            theirs.close()
        self._connection = Connection(ours.detach())

    def wait_ready(self, timeout_s: float = STARTUP_TIMEOUT_S) -> None:
        """Wait until the child has imported what it needs (at once when it has).  Raises
        WriterProcessError, saying what was run, when it exits first or is not ready within
        ``timeout_s`` (it is then killed)."""
        if self._ready:
            return
        if not self._connection.poll(timeout_s):
            self._process.kill()
            self._process.wait()
            raise WriterProcessError(f"the USD writer process did not start within {timeout_s:g} s; "
                                     f"{self._what_ran()}")
        self._receive(until="ready")
        self._ready = True

    def open(self, output_path, input_path, input_layer, metrics, meshes: list[MeshOutput], num_points: dict,
             plan, preview_path=None, save_every: int | None = None, provenance: dict | None = None,
             partial_path=None, keep_partial: bool = False, depth: int | None = None,
             provenance_role: str = "delta", *, device: str, frames_in_flight: int,
             ring: FrameRing | None = None) -> "WriterProcess":
        """Have the child start the layer, as ``DeltaLayerWriter(output_path, input_path,
        input_layer, metrics, meshes, plan, preview_path, save_every, provenance, partial_path,
        keep_partial, provenance_role)`` would; ``num_points`` gives each mesh's point count.  ``depth``: how many
        frames the loop may run ahead; by default ``save_every`` or :data:`DEFAULT_DEPTH` (the
        child's saves come in bursts, and the loop keeps going meanwhile), within
        :data:`RING_BYTES`.  ``device`` and ``frames_in_flight``: the frame loop's; its device's
        copies fill the frames, and it holds ``frames_in_flight + 1`` of them at once.  The frames
        come in a ring of ``depth + 1`` slots, at least the frames the loop holds
        (``frame_ring.ring_frames``), page-locked for a CUDA device; or in ``ring``, a pool's over
        this writer's ``memory_file``, set up for ``device``.  Returns this writer."""
        self.wait_ready()
        output_path = Path(os.path.abspath(output_path))
        preview_path = None if preview_path is None else Path(os.path.abspath(preview_path))
        # The child writes to the files the run's plan reserved here: the plan removes them on failure.
        temporaries = {str(output_path): str(plan.temporary(output_path))}
        if preview_path is not None:
            temporaries[str(preview_path)] = str(plan.temporary(preview_path))
        partial = plan.scratch(output_path) if partial_path is None else Path(partial_path)
        num_points = {str(path): int(count) for path, count in num_points.items()}
        if ring is None:
            bound = RING_BYTES if depth is None else None  # a depth asked for is kept
            wanted = int((save_every or DEFAULT_DEPTH) if depth is None else depth) + 1
            slots = ring_frames(num_points, wanted, bound, frames_in_flight)
            ring, self._owns_ring = FrameRing(self._memory_file, num_points, slots, device=device), True
        elif not ring.made_for(device):
            raise ValueError(f"the ring was set up for {ring.device}'s copies, not {device}'s")
        elif ring.slots <= frames_in_flight:
            raise ValueError(f"a ring of {ring.slots} frames cannot serve a loop of {frames_in_flight} "
                             "frames in flight")
        self._ring = ring
        self._send(("init", {
            "output": str(output_path), "input": str(Path(os.path.abspath(input_path))),
            "input_metadata": _metadata_text(input_layer), "metrics": metrics,
            "meshes": [mesh.to_plain() for mesh in meshes], "num_points": num_points,
            "slots": ring.slots, "memory_bytes": ring.memory_bytes, "temporaries": temporaries,
            "preview": None if preview_path is None else str(preview_path), "save_every": save_every,
            "provenance": provenance, "provenance_role": provenance_role, "partial": str(partial),
            "keep_partial": bool(keep_partial),
        }))
        return self

    def frame_buffer(self, path) -> HostFrame:
        """The ring's next frame of mesh ``path`` to fill (waits while the child has not authored
        the frame it held), for :meth:`write`."""
        return self._ring.acquire(path)

    def write(self, path, t: float, local_points, extent: np.ndarray | None = None,
              author: bool = True) -> None:
        """Hand mesh ``path``'s frame at time ``t`` over: a :class:`HostFrame` of this writer's
        ring (:meth:`frame_buffer`), as it is, or ``local_points`` (N, 3) copied into the ring, with
        their ``extent`` ((2, 3); the child computes it when not given); ``author`` as
        DeltaLayerWriter.write's.  The frame's slot is reused once the child has authored it."""
        self._receive(until=None)
        frame = self._ring.frame_of(path, local_points, extent)
        self._send(("write", str(path), float(t), frame.slot, frame.has_extent, bool(author)))
        self._ring.claim(path, frame.slot, self, self._frames_sent + 1)

    def end_frame(self, t: float, author: bool = True) -> None:
        """Call after every mesh of frame ``t`` is handed over (``author``: as they were)."""
        self._send(("end_frame", float(t), bool(author)))
        self._frames_sent += 1

    def begin_run(self) -> None:
        """The frames handed over next do not continue the ones before (DeltaLayerWriter.begin_run)."""
        self._send(("begin_run",))

    def flush(self) -> None:
        """Wait until every frame handed over is authored."""
        self.wait_authored(self._frames_sent)

    def wait_authored(self, frames: int) -> None:
        """Wait until the child has authored the first ``frames`` frames handed over."""
        while self._frames_authored < frames:
            self._receive(until="authored")

    def read_answers(self) -> None:
        """Read the answers the child has sent so far, without waiting (raises its error)."""
        self._receive(until=None)

    def has_authored(self, frames: int) -> bool:
        """Whether, by the answers read so far, the child has authored the first ``frames`` frames
        handed over."""
        return self._frames_authored >= frames

    def fileno(self) -> int:
        """The descriptor the child's answers arrive on (``multiprocessing.connection.wait`` on
        several writers waits for the first answer)."""
        return self._connection.fileno()

    def save(self) -> None:
        """Have the child save the frames authored so far to the layer's partial file."""
        self._send(("save",))
        self._receive(until="saved")

    def finish(self) -> None:
        """Have the child finish and save the layer and the preview to their temporaries, and wait
        for it to exit."""
        self.request_finish()
        self.wait_finished()

    def request_finish(self) -> None:
        """The first half of :meth:`finish`: have the child finish, without waiting (so that
        several writers finish their layers at once)."""
        self._send(("finish",))

    def wait_finished(self) -> None:
        """The second half of :meth:`finish`: wait for the child to have finished, and to exit."""
        self._receive(until="finished")
        self._process.wait()
        self._finished = True
        self._close()

    def abort(self) -> None:
        """Stop the child without saving (the run's OutputPlan removes the temporary files once
        this returns: the child has exited by then)."""
        if self._process.poll() is None:
            try:
                self._connection.send(("abort",))
            except OSError:
                pass
            try:
                self._process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self._process.kill()
                self._process.wait()
        self._close()

    def _close(self) -> None:
        self._connection.close()
        if self._owns_ring:
            self._ring.close()
        if self._owns_memory_file:
            self._memory_file.close()

    @property
    def memory_file(self):
        """The file the child maps its frames from (a pool's other writers are given it)."""
        return self._memory_file

    @property
    def warnings(self) -> list[str]:
        """What the run's report should warn about this writer after :meth:`open`: its own ring
        not page-locked for the device (:attr:`FrameRing.warning`); a pool warns for its ring."""
        return [self._ring.warning] if self._owns_ring and self._ring.warning else []

    def _send(self, message) -> None:
        try:
            self._connection.send(message)
        except OSError:  # the child is gone; say why if it said
            self._receive(until="error")

    def _receive(self, until: str | None) -> None:
        """Read the child's answers: all that are waiting (``until`` None), or up to one of kind
        ``until``.  Raises the child's error, or WriterProcessError when it exited without one."""
        while until is not None or self._connection.poll():
            try:
                message = self._connection.recv()
            except (EOFError, OSError):
                code = self._process.wait()
                when = "the run ended" if self._ready else "it was ready"
                raise WriterProcessError(f"the USD writer process exited (code {code}) before {when}; "
                                         f"its output above, if any, says why; {self._what_ran()}") from None
            kind = message[0]
            if kind == "authored":
                self._frames_authored, self.busy_s = message[1], message[2]
            elif kind == "finished":
                self.busy_s = message[1]
            elif kind == "error":
                raise _rebuild_error(*message[1:])
            if kind == until:
                return

    def _what_ran(self) -> str:
        return (f"it ran {self._executable} -m {CHILD_MODULE} (where this Python is embedded "
                f"in another program, set {PYTHON_ENV} to a Python interpreter)")

    def __enter__(self) -> "WriterProcess":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if not self._finished:
            self.abort()


#: The Python interpreter that runs the writer process, when it is not this one's ``sys.executable``
#: (which, where Python is embedded in another program, is that program).
PYTHON_ENV = "PYRAMID_WARP_PYTHON"


def python_executable() -> str:
    """The interpreter the writer process runs on: ``$PYRAMID_WARP_PYTHON``, else this one's."""
    return os.environ.get(PYTHON_ENV) or sys.executable


def anonymous_memory_file():
    """A file with no name, in memory where the system allows (shared with the child by descriptor).
    Memory, not a file on disk: the CUDA driver page-locks shared memory (memfd, tmpfs) for the
    device's copies, and refuses a mapping of a file on disk (``frame_ring.pin_host_memory``)."""
    if hasattr(os, "memfd_create"):
        return os.fdopen(os.memfd_create("pyramid-warp-frames", 0), "r+b", buffering=0)
    return tempfile.TemporaryFile()


def _child_environment() -> dict:
    """This environment, with the folder this package was imported from first on the child's path
    (a checkout run without installing, as the tests and the GPU machine run it), and usdc files
    read without mmap."""
    environment = dict(os.environ)
    read_usdc_without_mmap(environment)  # the child reads back the partial layer it saves
    root = str(Path(__file__).resolve().parents[2])
    environment["PYTHONPATH"] = os.pathsep.join([root] + [p for p in [environment.get("PYTHONPATH")] if p])
    return environment


def _metadata_text(layer) -> str:
    """``layer``'s metadata (not its sublayers) as usda text: all the child's writer reads of the
    input, so the child never opens it."""
    copy = Sdf.Layer.CreateAnonymous("input_metadata.usda")
    UsdUtils.CopyLayerMetadata(layer, copy, skipSublayers=True)
    return copy.ExportToString()


def _rebuild_error(category: str, message, child_traceback: str) -> BaseException:
    if category == "os":
        number, text, filename = message
        error = OSError(text) if number is None else OSError(number, text, filename)
    else:
        error = WriterProcessError(message)
    error.__cause__ = _ChildTraceback(child_traceback)
    return error
