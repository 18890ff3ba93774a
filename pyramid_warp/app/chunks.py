"""``deform --chunk``: one part of a shot, written as a self-contained chunk layer that ``stitch``
assembles with USD value clips (app/stitch.py) and that any farm can run (pyramid_warp/farm.py).

A chunk holds only its own frames (never the input's samples outside them), every one exactly as
the whole shot solved in one run would write it:

* Every chunk of a shot takes its rest pose, painted maps and solve frame from the shot's first
  frame (``--shot-frames``, default the stage's range), not from its own.
* Velocities are central differences over the written times; a chunk also solves the shot frame
  just after its last one (unwritten), and takes the one just before its first from the solve
  (quasi-static) or from the previous chunk's saved state (dynamics), so that the velocities at its
  borders are the single run's.
* Quasi-static chunks without colliders are independent.  A chunk that carries state from frame to
  frame (dynamics, or the collisions' history) is *chained*: it starts from the state the previous
  chunk saved at its last frame (``<input>.<key>.state.f<frame>.npz`` beside the chunks), the
  resumable state of app/shot_state.py, and saves its own for the next chunk.
* ``overlap`` (the preroll-overlap mode) trades that exactness for parallelism: a stateful chunk
  starts ``overlap`` shot frames before its first, from nothing (the dynamics preroll included),
  and drops them; its chunks are independent and differ from the single run by the measured error
  of docs/farm.md.

A chunk is named by its input, a key (a stable hash of the input files, the resolved settings of
every mesh, the colliders, the rest frame, the shot's frames and the tool's version) and its range:
``<input stem>.<key>.f<first>-<last>.usdc``.  The state file is renamed into place before the chunk
layer, so a chunk layer on disk is a finished chunk (with its state); a rerun or a retry writes the
same names, atomically.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pxr import Sdf, UsdUtils

from ..errors import InputError
from ..version import __version__
from ..usd.stage import TIME_EPSILON, make_frame_grid, output_times
from . import shot_state
from .outputs import OutputPlan, input_files

#: The chunk layer's customLayerData key holding its description (a JSON string, see ``metadata``).
CHUNK_DATA_KEY = "pyramidWarpChunk"
CHUNK_VERSION = 1
KEY_LENGTH = 12
#: How a chunk's first frame was reached: from nothing (independent, no state to carry), from the
#: previous chunk's state (chained), or from ``overlap`` frames solved before it from nothing.
MODES = ("independent", "chained", "overlap")


@dataclass(frozen=True)
class ChunkRequest:
    """``deform --chunk``: write the frames of ``--frames`` (part of the shot ``shot_frames``) as a chunk
    layer in the folder ``-o`` names."""

    shot_frames: str | None = None  # the whole shot's FrameSpec; None: the stage's range
    skip_finished: bool = False  # a chunk layer of this name already on disk is kept, not solved again
    # Stop once the chunk is named, before binding: the report's "chunk" says the shot's solved times
    # and whether its chunks are chained (how a farm splits a shot).
    plan_only: bool = False
    # Stateful chunks: solve this many shot frames before the first from nothing instead of chaining
    # (0: chain).
    overlap: int = 0


def check_chunk_folder(plan: OutputPlan, folder) -> Path:
    """``-o`` of a chunk run: the folder the chunk layer goes in (made when missing, as an output
    file's folder is; the chunk's file name is derived, see module doc)."""
    if Path(folder).suffix in (".usd", ".usda", ".usdc"):
        raise InputError(f"-o {folder}: with --chunk, -o names the folder the chunk layer goes in (its file "
                         "name is made from the input, the settings and the frames), not a file")
    return plan.add_folder("-o", folder)


def frame_label(t: float) -> str:
    """A time code exactly, in the fewest digits (``1001``, ``4.25``, ``100000.5``; ``:g`` would round)."""
    return np.format_float_positional(float(t), trim="-")


def chunk_file_name(input_path, key: str, first: float, last: float) -> str:
    return f"{Path(input_path).stem}.{key}.f{frame_label(first)}-{frame_label(last)}.usdc"


def state_file_name(input_path, key: str, time: float) -> str:
    return f"{Path(input_path).stem}.{key}.state.f{frame_label(time)}.npz"


def input_identity(input_path) -> str:
    """A hash of every local file the input stage is made of (path, size, modification time): an
    input edited in place is a new input."""
    record = []
    for path in sorted(input_files(input_path)):
        try:
            stat = path.stat()
            record.append([str(path), stat.st_size, stat.st_mtime_ns])
        except OSError:
            record.append([str(path), None, None])
    return hashlib.sha256(json.dumps(record).encode()).hexdigest()


def read_chunk_metadata(path) -> dict | None:
    """The description a chunk layer carries, or None when ``path`` is not a chunk layer."""
    layer = Sdf.Layer.FindOrOpen(str(path))
    if layer is None:
        return None
    text = layer.customLayerData.get(CHUNK_DATA_KEY)
    try:
        return json.loads(text) if isinstance(text, str) else None
    except json.JSONDecodeError:
        return None


class ChunkRun:
    """The chunk side of one ``deform`` run: which times it solves and writes, its name, the state it
    starts from and the one it saves, and the carving of the written layer down to its frames."""

    def __init__(self, request: ChunkRequest, folder: Path, input_path, grid, start: float, end: float,
                 input_samples, solve_samples: bool | None):
        self.request = request
        self.folder = folder
        self.input_path = Path(os.path.abspath(input_path))
        shot_grid = make_frame_grid(request.shot_frames, start, end)
        # The shot solves its input's sub-frame samples by the same rule a whole run of it would.
        shot_samples = (request.shot_frames is None) if solve_samples is None else solve_samples
        times, solved = output_times(shot_grid, start, end, input_samples, shot_samples)
        self.shot_spec = shot_grid.spec
        self.stride = shot_grid.stride
        self.shot_times = times[solved]
        # The spec's own ends, not its grid's: 4:8 of a shot sampled every 0.25 frames ends at 8.
        spec_range = UsdUtils.TimeCodeRange.CreateFromFrameSpec(grid.spec)
        first, last = spec_range.startTimeCode.GetValue(), spec_range.endTimeCode.GetValue()
        index = [self._shot_index(t, grid.spec) for t in (first, last)]
        self.frames = self.shot_times[index[0]:index[1] + 1]
        self.previous = float(self.shot_times[index[0] - 1]) if index[0] > 0 else None
        self.next = float(self.shot_times[index[1] + 1]) if index[1] + 1 < len(self.shot_times) else None
        self.reference_time = float(self.shot_times[0])
        if request.overlap < 0:
            raise InputError(f"--overlap {request.overlap}: must be >= 0")
        self.chained = False
        self.mode = "independent"
        self.key = None
        self._settings = None
        self.path = None
        self.state_path = None
        self._saved_records = None
        self._restored_points = None

    def _shot_index(self, t: float, spec: str) -> int:
        nearest = int(np.argmin(np.abs(self.shot_times - t)))
        if abs(self.shot_times[nearest] - t) > TIME_EPSILON:
            raise InputError(f"--frames {spec!r}: frame {t:g} is not a frame of the shot {self.shot_spec!r} "
                             "(--shot-frames); a chunk's first and last frames are frames of its shot")
        return nearest

    # --- before binding -------------------------------------------------------------------------

    def identify(self, plan: OutputPlan, configs: dict, colliders: list[str], rest_frame: float | None) -> dict | None:
        """Name the chunk from the resolved settings of every mesh (``configs``: prim path ->
        SolverConfig) and register its files with ``plan``.  Returns the run's report when it ends
        here: a finished chunk of this name is on disk and the request keeps it, or the request only
        plans; else None."""
        stateful = bool(colliders) or any(config.dynamics for config in configs.values())
        self.chained = stateful and self.request.overlap == 0
        self.mode = "chained" if self.chained else "overlap" if stateful else "independent"
        record = {"version": CHUNK_VERSION, "tool": __version__, "input": input_identity(self.input_path),
                  "settings": {path: dataclasses.asdict(config) for path, config in sorted(configs.items())},
                  "colliders": sorted(colliders), "rest_frame": rest_frame,
                  "shot_times": [float(t) for t in self.shot_times]}
        self.key = hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()[:KEY_LENGTH]
        self._settings = record["settings"]
        name = chunk_file_name(self.input_path, self.key, self.frames[0], self.frames[-1])
        hint = " (a chunk is named by its input, settings and frames; choose another -o folder)"
        self.path = plan.add("the chunk", self.folder / name, hint=hint)
        if self.chained and self.next is not None:
            self.state_path = plan.add("the chunk's state", self.folder / state_file_name(
                self.input_path, self.key, float(self.frames[-1])), hint=hint)
        if self.request.plan_only:
            return {"tool": "pyramid-warp", "input": str(self.input_path), "output": None, "preview": None,
                    "chunk": {"status": "planned", "key": self.key, "mode": self.mode,
                              "shot": self.shot_spec, "shot_times": [float(t) for t in self.shot_times]}}
        finished = self.path.is_file() and (self.state_path is None or self.state_path.is_file())
        if self.request.skip_finished and finished and read_chunk_metadata(self.path) is not None:
            return self.skipped_report()
        return None

    def loop_times(self) -> tuple[np.ndarray, np.ndarray]:
        """The times the frame loop walks (all solved): the chunk's frames, the shot frame after them
        (for the last frame's velocity) and, unless chained, the one before them (the first frame's),
        or the ``overlap`` ones."""
        times = list(self.frames)
        if self.next is not None:
            times.append(self.next)
        if self.previous is not None and not self.chained:
            first = int(np.searchsorted(self.shot_times, self.frames[0] - TIME_EPSILON))
            lead = max(1, self.request.overlap) if self.mode == "overlap" else 1
            times[:0] = list(self.shot_times[max(0, first - lead):first])
        times = np.asarray(times, np.float64)
        return times, np.ones(len(times), bool)

    # --- dynamics state -------------------------------------------------------------------------

    def restore(self, jobs, device: str) -> None:
        """A chained chunk after the shot's first: every dynamic skin continues from the state the
        previous chunk saved at its last frame (refused when there is none, or it was made otherwise)."""
        if not self.chained or self.previous is None:
            return
        path = self.folder / state_file_name(self.input_path, self.key, self.previous)
        if not path.is_file():
            raise InputError(f"chunk {self.path.name}: a chained chunk (dynamics or colliders) starts from the state the previous chunk saved "
                             f"at frame {self.previous:g}, and {path} is not there; run the chunk that ends at frame "
                             f"{self.previous:g} first (same input, settings and --shot-frames, -o {self.folder})")
        saved_time, records = shot_state.read_state_file(path, what=f"chunk {self.path.name}")
        for job in jobs:
            if not _stateful(job):
                continue
            if str(job.skin.path) not in records or job.fingerprint(self.input_path, device) != str(
                    records[str(job.skin.path)].get("fingerprint")):
                # The key already covers input and settings: in practice another device saved it.
                raise InputError(f"chunk {self.path.name}: {path} was saved for prim {job.skin.path} by a run on another "
                                 f"device (or of another input or settings) than this one on {device}; solve the chunk "
                                 f"that ends at frame {self.previous:g} again here")
            job.restore(records[str(job.skin.path)], self.input_path, device)
        self._restored_points = {mesh: record["chunk_points"] for mesh, record in records.items()}
        self._restored_time = saved_time

    def restored_frames(self) -> list[tuple[float, dict]]:
        """The previous chunk's last frame, authored before this chunk's first (never kept: it gives
        the first frame its velocity)."""
        if self._restored_points is None:
            return []
        return [(self._restored_time, {Sdf.Path(mesh): np.asarray(points, np.float32)
                                       for mesh, points in self._restored_points.items()})]

    def frame_solved(self, t: float, jobs, device: str) -> None:
        """After frame ``t``: at the chunk's last frame, keep every skin's state for the next chunk."""
        if self.state_path is not None and abs(t - self.frames[-1]) < TIME_EPSILON:
            self._saved_records = {str(job.skin.path): job.state_record(self.input_path, device) if _stateful(job)
                                   else {} for job in jobs}

    # --- after the frame loop -------------------------------------------------------------------

    def finish(self, plan: OutputPlan, outputs, device: str) -> dict:
        """Carve the written layer down to the chunk's frames, describe the chunk in it, and write the
        state for the next chunk (renamed before the layer); returns the chunk's description."""
        written = Sdf.Layer.OpenAsAnonymous(str(plan.written(self.path)))
        layer = Sdf.Layer.CreateAnonymous(f"{self.path.stem}.usdc")
        layer.TransferContent(written)
        del written
        keep = [float(t) for t in self.frames]
        for spec_path in time_sampled_paths(layer):
            for t in layer.ListTimeSamplesForPath(spec_path):
                if min(abs(t - k) for k in keep) > TIME_EPSILON:
                    layer.EraseTimeSample(spec_path, t)
        layer.startTimeCode, layer.endTimeCode = keep[0], keep[-1]
        description = self.metadata(device)
        data = dict(layer.customLayerData)
        data[CHUNK_DATA_KEY] = json.dumps(description, sort_keys=True)
        layer.customLayerData = data
        if self.state_path is not None:
            skins = {}
            for mesh in outputs:
                attr = mesh.spec_path.AppendProperty("points")
                points = np.asarray(layer.QueryTimeSample(attr, keep[-1]), np.float32)
                skins[str(mesh.path)] = {**self._saved_records[str(mesh.path)], "chunk_points": points}
            plan.write_bytes(self.state_path, shot_state.state_file_bytes(keep[-1], skins))
        if not layer.Export(str(plan.temporary(self.path))):
            raise OSError(f"cannot write {self.path}")
        return description

    def metadata(self, device: str) -> dict:
        """What ``stitch`` checks: input, key, settings, the shot, this chunk's frames and neighbours."""
        return {"version": CHUNK_VERSION, "tool": f"pyramid-warp {__version__}", "input": str(self.input_path),
                "key": self.key, "settings": self._settings, "shot": self.shot_spec,
                "shot_range": [float(self.shot_times[0]), float(self.shot_times[-1])],
                "times": [float(t) for t in self.frames], "previous": self.previous, "next": self.next,
                "mode": self.mode, "overlap": self.request.overlap if self.mode == "overlap" else 0, "device": device}

    def skipped_report(self) -> dict:
        """The report of a finished chunk kept by ``skip_finished``."""
        description = read_chunk_metadata(self.path)
        return {"tool": "pyramid-warp", "input": str(self.input_path), "output": str(self.path), "preview": None,
                "chunk": {**description, "status": "skipped"}}


def _stateful(job) -> bool:
    """A skin whose frame depends on the one before: dynamics, or collisions' history."""
    return bool(job.config.dynamics) or job.collisions is not None


def chunk_summary_line(description: dict, state_path: str | None) -> str:
    """What the end of a ``deform --chunk`` run says about the chunk."""
    times = description["times"]
    how = {"independent": "independent", "chained": "chained to the chunks beside it",
           "overlap": f"started {description.get('overlap', 0)} frame(s) early from nothing (--overlap)"}[description["mode"]]
    line = f"chunk: frames {times[0]:g} to {times[-1]:g} of shot {description['shot']}, {how}"
    extra = [description["next"]] if description["next"] is not None else []
    if description["mode"] != "chained" and description["previous"] is not None:
        extra.insert(0, description["previous"])
    if extra:
        line += f"; frame(s) {', '.join(f'{t:g}' for t in extra)} solved for the border velocities, not written"
    return line + (f"; the next chunk continues from {state_path}" if state_path else "")


def time_sampled_paths(layer: Sdf.Layer) -> list[Sdf.Path]:
    """Every property of ``layer`` with time samples."""
    paths = []
    layer.Traverse(Sdf.Path.absoluteRootPath,
                   lambda path: paths.append(path) if path.IsPropertyPath() and layer.GetNumTimeSamplesForPath(path) else None)
    return paths
