"""The writer process itself: the child a :class:`~pyramid_warp.app.writer_process.WriterProcess`
starts, which owns the run's :class:`DeltaLayerWriter` and authors the frames the frame loop hands
over in the ring of shared memory, answering the messages writer_process's module doc lists.

It imports USD and the ring's layout (frame_layout.py), never Warp: Warp would lengthen its start
and its exit, which a writer's finish waits for.  Once everything is saved and answered it leaves
by ``os._exit``: the interpreter's teardown (freeing the authored layer and USD's modules) would
only make the frame loop wait for it at the end of a run.
"""

from __future__ import annotations

import mmap
import os
import sys
import time
import traceback
from multiprocessing.connection import Connection
from pathlib import Path

from pxr import Sdf

from ..usd.writer import DeltaLayerWriter, MeshOutput
from .frame_layout import frame_views


class _ReservedTemporaries:
    """The run's OutputPlan as the child's writer sees it: the temporary files reserved for it."""

    def __init__(self, paths: dict[str, str]):
        self._paths = {Path(output): Path(temporary) for output, temporary in paths.items()}

    def temporary(self, path) -> Path:
        return self._paths[Path(path)]


def serve(connection: Connection, memory_fd: int) -> None:
    """The child's side: author what the frame loop hands over until it says finish or abort, or
    goes away.  Any error is sent back, once, and ends the child."""
    busy_s, frames = 0.0, 0
    try:
        connection.send(("ready",))
        message = connection.recv()
        if message[0] != "init":  # aborted before the run began writing
            return
        init = message[1]
        memory = mmap.mmap(memory_fd, init["memory_bytes"])
        views = frame_views(memory, init["num_points"], init["slots"])
        input_metadata = Sdf.Layer.CreateAnonymous("input_metadata.usda")
        input_metadata.ImportFromString(init["input_metadata"])
        writer = DeltaLayerWriter(init["output"], init["input"], input_metadata, init["metrics"],
                                  [MeshOutput.from_plain(mesh) for mesh in init["meshes"]],
                                  _ReservedTemporaries(init["temporaries"]), preview_path=init["preview"],
                                  save_every=init["save_every"], provenance=init["provenance"],
                                  partial_path=init["partial"], keep_partial=init["keep_partial"],
                                  provenance_role=init["provenance_role"])
        while True:
            message = connection.recv()
            kind = message[0]
            began = time.perf_counter()
            if kind == "write":
                _, path, t, slot, has_extent, author = message
                frame = views[path][slot]
                writer.write(Sdf.Path(path), t, frame[:-2], extent=frame[-2:] if has_extent else None, author=author)
                busy_s += time.perf_counter() - began
            elif kind == "begin_run":
                writer.begin_run()
                busy_s += time.perf_counter() - began
            elif kind == "end_frame":
                writer.end_frame(message[1], author=message[2])
                frames += 1
                busy_s += time.perf_counter() - began
                connection.send(("authored", frames, busy_s))
            elif kind == "save":
                writer.save()
                busy_s += time.perf_counter() - began
                connection.send(("saved",))
            elif kind == "finish":
                writer.finish()
                busy_s += time.perf_counter() - began
                connection.send(("finished", busy_s))
                return
            else:  # abort
                writer.abort()
                return
    except EOFError:  # the frame loop is gone: nothing to save, nobody to tell
        return
    except BaseException as exc:  # noqa: BLE001 - sent to the frame loop, never lost
        category = "os" if isinstance(exc, OSError) else "other"
        # An OSError comes back as itself (errno and file kept: the run names the user's path).
        message = ((exc.errno, exc.strerror or str(exc), exc.filename) if category == "os"
                   else f"{type(exc).__name__}: {exc}")
        try:
            connection.send(("error", category, message, traceback.format_exc()))
        except OSError:
            pass


def main(argv: list[str]) -> int:
    connection = Connection(int(argv[0]))
    serve(connection, int(argv[1]))
    connection.close()
    return 0


if __name__ == "__main__":
    status = main(sys.argv[1:])
    # Everything is saved and answered by now: skip the interpreter's teardown (freeing the authored
    # layer and USD's modules), which the frame loop would otherwise wait for at the end of a run.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status)
