"""What a ``deform`` run is asked to do: :class:`DeformOptions`, which the command fills from its
flags and ``pyramid_warp.api`` from its arguments."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from .chunks import ChunkRequest


@dataclass
class DeformOptions:
    """Everything ``deform`` needs; the CLI fills it from its flags."""

    input: Path
    output: Path
    meshes: tuple[str, ...] = ()
    colliders: tuple[str, ...] = ()
    frames: str | None = None
    device: str | None = None  # None: the first CUDA device if there is one, else the CPU
    settings: dict = field(default_factory=dict)  # SolverConfig overrides: --set and the flags, or a caller's
    settings_source: str = "settings"  # how errors and hints name them: "--set" from the command line
    preset: str | None = None  # --preset: over any pyramid:preset or TOML preset (settings.skin_settings)
    config_file: Path | None = None
    report: Path | None = None
    preview: Path | None = None  # None: OUTPUT's .preview.usda beside it
    write_preview: bool = True
    rest_frame: float | None = None
    save_every: int | None = None  # save the layer every N frames; None: every usd.writer.SAVE_BYTES of samples
    # Also solve the input's own sample times inside the solved range (sub-frame samples); None: only
    # when ``frames`` is not given (an explicit grid, such as 1:48x2, is solved as given).
    input_samples: bool | None = None
    state_every: int = 25  # dynamics: save the shot's state every N solved frames (and at the last); 0 = never
    resume: bool = False  # dynamics: continue from the state saved beside the output
    # Where USD authoring runs: "auto" (a writer process on CUDA, a thread on the CPU), "inline",
    # "thread" or "process" (background_writer's module doc says why; never changes what is written).
    authoring: str = "auto"
    # Deform an input that already holds a pyramid-warp delta (a previous run's preview, say): the
    # deformation compounds, so it is refused unless asked for.
    allow_stacked: bool = False
    # ``--chunk``: write only ``frames``, part of a shot, as a chunk layer in the folder ``output``
    # names (app/chunks.py).
    chunk: ChunkRequest | None = None
    # ``--writers``: USD writer processes; several write the frames as value-clip layers beside the
    # output (app/writer_pool.py).  None: automatic (writer_pool.writer_count).
    writers: int | None = None
    # Solved frames on the device at once: 2 enqueues a frame before the one before it is waited
    # for, so that the device does not idle while the host reads, launches and hands frames over;
    # 1 solves one frame at a time.  Never changes what is written (run_setup._overlaps_frames: where
    # the loop solves one at a time regardless).
    frames_in_flight: int = 2
