"""A dynamic shot's saved state: what ``deform --resume`` needs to continue exactly where a run
stopped.

Every ``state_every`` solved frames the run saves, beside the output, the files named by
:func:`state_paths`: the frames written so far, in the delta layer's own partial file (the run's
periodic saves go there; it is no copy of the shot), then, atomically, the dynamics state of every
skin (positions, velocities, previous input, collision history, in the solver's own precision) and
the run's fingerprint.  A run that stops (a signal, an error, a killed job) keeps both and says so;
one that finishes puts the partial file in place as the output and keeps only the state, whose
frames the output then holds.  Resuming restores the state, re-authors the saved frames through
the writer (same points, same velocities) and solves the frames after the saved one: the result
is the uninterrupted run's, bit for bit on the same device.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pxr import Sdf, Tf

from ..errors import InputError
from .outputs import OutputPlan
from .partial_files import write_file_atomically

STATE_VERSION = 1


@dataclass(frozen=True)
class StatePaths:
    """The files of a shot's saved state (all beside the output)."""

    state: Path  # .npz: per skin the dynamics state, plus the run's fingerprint
    frames: Path  # .usdc: the delta layer's partial file while the shot runs, kept when it stops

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
    They are written during the run (the writer's saves and :func:`save_state`), not by the plan's
    commit, so that a stopped run leaves them for ``--resume``."""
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
    """Save the frames so far (the writer's partial file is ``paths.frames``), then the state,
    atomically: a crash leaves the last state whole, never pointing past the frames saved.

    ``skins``: prim path -> {"fingerprint": str, arrays...}."""
    writer.save()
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


def discard_state(paths: StatePaths) -> None:
    """Remove a saved state (a new run of the shot, without --resume, supersedes it)."""
    for path in paths.all():
        path.unlink(missing_ok=True)


def frames_file(paths: StatePaths, output: Path) -> Path:
    """Where the saved state's frames are: the kept partial file of a run that stopped, else the
    output of the run that finished."""
    return paths.frames if paths.frames.is_file() else Path(output)


def kept_message(paths: StatePaths, time: float, output: Path) -> str:
    """What a stopped run of the shot writing ``output`` kept, and how to go on from it."""
    return (f"kept the dynamics state at frame {time:g} in {paths.state} and the frames up to it in "
            f"{frames_file(paths, output)}: rerun the same command with --resume to continue from frame {time:g}")


def load_state(paths: StatePaths) -> tuple[float, dict[str, dict]]:
    """(time of the saved frame, prim path -> saved arrays); InputError naming the file when there
    is none or it is not a state of this version."""
    if not paths.state.is_file():
        raise InputError(f"--resume: no saved state at {paths.state}; "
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


def saved_frames(frames: Path, mesh_paths: list, until: float) -> list[tuple[float, dict]]:
    """The output frames saved in ``frames`` (see :func:`frames_file`) up to ``until``: [(time,
    {mesh path: local points})], increasing.  Read into memory and closed, so that the resumed run
    can save its own layer to the same file."""
    if not Path(frames).is_file():
        raise InputError(f"--resume: the saved state's frames are gone (neither the stopped run's {frames.name} "
                         "nor a finished output); rerun without --resume")
    try:
        layer = Sdf.Layer.OpenAsAnonymous(str(frames))
    except Tf.ErrorException:
        layer = None
    if layer is None:
        raise InputError(f"--resume: cannot open {frames}")
    per_time: dict[float, dict] = {}
    for mesh in mesh_paths:
        attr = Sdf.Path(str(mesh)).AppendProperty("points")
        for t in layer.ListTimeSamplesForPath(attr):
            if t <= until + 1e-9:
                per_time.setdefault(float(t), {})[mesh] = np.asarray(layer.QueryTimeSample(attr, t), dtype=np.float32)
    saved = sorted(per_time.items())
    if not saved or saved[-1][0] < until - 1e-9:
        raise InputError(f"--resume: {frames} holds no frames up to the saved state's frame {until:g}; rerun "
                         "without --resume")
    incomplete = [t for t, meshes in saved if len(meshes) != len(mesh_paths)]
    if incomplete:
        raise InputError(f"--resume: {frames} lacks some meshes at time {incomplete[0]:g}")
    return saved


class KeptState:
    """The dynamics state a run leaves when it stops: its files and frame, filled in as the run
    goes (``paths`` None: the run saves none)."""

    def __init__(self, output: Path):
        self.output = output
        self.paths: StatePaths | None = None
        self.time: float | None = None  # the frame of the last state saved (or resumed from)

    def settle(self, exc: BaseException) -> None:
        """After a failure: keep a saved state and say so on ``exc`` (``exc.kept_state``, the words
        the command prints), or remove the partial frames of a run that saved none."""
        if self.paths is None:
            return
        if self.time is None:
            discard_state(self.paths)
        else:
            exc.kept_state = kept_message(self.paths, self.time, self.output)
