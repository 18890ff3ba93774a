"""A dynamic shot's saved state: what ``deform --resume`` needs to continue exactly where a run
stopped.

Every ``state_every`` solved frames the run writes, atomically and beside the output, the files
named by :func:`state_paths`: the dynamics state of every skin (positions, velocities, previous
input, collision history, in the solver's own precision) and the output frames written so far (a
usdc layer).  Resuming restores the state, re-authors the saved frames through the writer (same
points, same velocities) and solves the frames after the saved one: the result is the
uninterrupted run's, bit for bit on the same device.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pxr import Sdf

from ..errors import InputError
from .outputs import OutputPlan, write_file_atomically

STATE_VERSION = 1


@dataclass(frozen=True)
class StatePaths:
    """The files of a shot's saved state (all beside the output)."""

    state: Path  # .npz: per skin the dynamics state, plus the run's fingerprint
    frames: Path  # .usdc: the output frames written up to the saved state

    def all(self) -> tuple[Path, Path]:
        return (self.state, self.frames)


def state_paths(output: Path) -> StatePaths:
    """The one place that names the state files of the shot writing ``output``."""
    output = Path(output).resolve()
    base = f"{output.stem}.pyramid-state"
    return StatePaths(state=output.parent / f"{base}.npz", frames=output.parent / f"{base}.usdc")


def register_state_paths(plan: OutputPlan, paths: StatePaths, read_files: dict) -> None:
    """Register the state files with the run's OutputPlan (a writable folder, no other output's
    path) and refuse any that is a file the run reads (``read_files``, see ``outputs.input_files``).
    They are written during the run by :func:`save_state`, not by the plan's commit, so that a
    killed run leaves them for ``--resume``."""
    hint = " (the dynamics state is named after -o; choose another -o)"
    for path in paths.all():
        plan.add("the dynamics state", path, hint=hint)
    plan.check_inputs(read_files)


def run_fingerprint(config, *, num_points: int, time_step: float, input_path: Path, device: str) -> str:
    """What must not change between a run and its resume (settings, mesh size, step, input, device)."""
    record = {"settings": dataclasses.asdict(config), "points": int(num_points), "time_step": float(time_step),
              "input": str(Path(input_path).resolve()), "device": str(device)}
    return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()


def save_state(paths: StatePaths, time: float, skins: dict[str, dict], writer) -> None:
    """Write the frames so far, then the state (each atomically: a crash leaves the last pair
    whole; the frames file is renamed first, so a state never points past the frames saved).

    ``skins``: prim path -> {"fingerprint": str, arrays...}."""
    _export_atomically(writer, paths.frames)
    write_file_atomically(paths.state, state_file_bytes(time, skins))


def state_file_bytes(time: float, skins: dict[str, dict]) -> bytes:
    """The .npz of a saved state at ``time``: per skin (prim path -> {name: array}) its arrays."""
    arrays = {"version": np.array(STATE_VERSION), "time": np.array(float(time)),
              "skins": np.array(json.dumps(sorted(skins)))}
    for k, (path, record) in enumerate(sorted(skins.items())):
        for name, value in record.items():
            arrays[f"{k}/{name}"] = np.asarray(value)
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def _export_atomically(writer, path: Path) -> None:
    handle, name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".partial{path.suffix}", dir=path.parent)
    os.close(handle)
    try:
        writer.export_frames(Path(name))
        os.replace(name, path)
    except BaseException:
        Path(name).unlink(missing_ok=True)
        raise


def load_state(paths: StatePaths) -> tuple[float, dict[str, dict]]:
    """(time of the saved frame, prim path -> saved arrays); InputError naming the file when there
    is none or it is not a state of this version."""
    if not paths.state.is_file() or not paths.frames.is_file():
        raise InputError(f"--resume: no saved state at {paths.state} (and {paths.frames.name}); "
                         "run without --resume first (state is saved every --state-every frames)")
    return read_state_file(paths.state, what="--resume")


def read_state_file(path: Path, what: str) -> tuple[float, dict[str, dict]]:
    """The inverse of :func:`state_file_bytes`; InputError starting with ``what`` when ``path`` is not
    a readable state of this version."""
    try:
        with np.load(path) as data:
            if int(data["version"]) != STATE_VERSION:
                raise InputError(f"{what}: {path} is state version {int(data['version'])}, "
                                 f"this pyramid-warp reads {STATE_VERSION}")
            names = json.loads(str(data["skins"]))
            skins = {name: {} for name in names}
            for key in data.files:
                index, sep, field = key.partition("/")
                if sep:
                    skins[names[int(index)]][field] = data[key]
            return float(data["time"]), skins
    except (OSError, ValueError, KeyError) as exc:
        raise InputError(f"{what}: {path} is not a readable state file: {exc}") from None


def saved_frames(paths: StatePaths, mesh_paths: list, until: float) -> list[tuple[float, dict]]:
    """The output frames saved up to ``until``: [(time, {mesh path: local points})], increasing."""
    layer = Sdf.Layer.FindOrOpen(str(paths.frames))
    if layer is None:
        raise InputError(f"--resume: cannot open {paths.frames}")
    layer.Reload(force=True)
    per_time: dict[float, dict] = {}
    for mesh in mesh_paths:
        attr = Sdf.Path(str(mesh)).AppendProperty("points")
        for t in layer.ListTimeSamplesForPath(attr):
            if t <= until + 1e-9:
                per_time.setdefault(float(t), {})[mesh] = np.asarray(layer.QueryTimeSample(attr, t), dtype=np.float32)
    frames = sorted(per_time.items())
    incomplete = [t for t, meshes in frames if len(meshes) != len(mesh_paths)]
    if incomplete:
        raise InputError(f"--resume: {paths.frames} lacks some meshes at time {incomplete[0]:g}")
    return frames

