"""The whole-stage entry points for Python (a DCC's script editor, a pipeline tool): what the
``pyramid-warp deform`` and ``inspect`` commands do, through the same code (``app.frame_loop.deform``
and ``app.inspect.inspect``), with keyword arguments for the flags.  docs/python_api.md has examples."""

from __future__ import annotations

import os
from pathlib import Path

#: How errors and hints name the settings passed to :func:`deform_stage` as keywords.
KEYWORD_SOURCE = "deform_stage"


def deform_stage(input_path: str | os.PathLike, output_path: str | os.PathLike, *,
                 meshes=(), colliders=(), frames: str | None = None, device: str | None = None,
                 preset: str | None = None, config_file: str | os.PathLike | None = None,
                 report_path: str | os.PathLike | None = None, preview: str | os.PathLike | bool | None = None,
                 rest_frame: float | None = None, save_every: int | None = None, input_samples: bool | None = None,
                 state_every: int = 25, resume: bool = False, authoring: str = "auto", allow_stacked: bool = False,
                 writers: int | None = None, frames_in_flight: int = 2, progress=None,
                 **settings) -> dict:
    """Deform the skins of the stage at ``input_path`` and write ``output_path``, a USD layer of
    overs (and, unless ``preview=False``, a preview stage sublayering it over the input), as
    ``pyramid-warp deform INPUT -o OUTPUT`` does.

    Args:
        meshes, colliders: prim paths (``--mesh``, ``--collider``); default: the prims whose
            ``pyramid:role`` is ``"skin"`` / ``"collider"``, else the meshes that deform.
        frames: a USD FrameSpec (``"1001:1100"``, ``"1:48x0.5"``); default the stage's range.
        device: ``"cpu"``, ``"cuda"``, ``"cuda:N"``; default the first CUDA device, else the CPU.
        preset, config_file: ``--preset`` (None: the prim's ``pyramid:preset`` or the TOML file's, else
            ``production``) and ``--config`` (a TOML file of settings).
        report_path: also write the JSON report there (``--report``).
        preview: the preview stage's path; None: beside the output (``OUTPUT.preview.usda``);
            False: none.
        rest_frame, save_every, input_samples, state_every, resume, authoring, allow_stacked, writers,
            frames_in_flight: as the flags of the same names (``writers`` None: automatic;
            ``frames_in_flight`` 1 solves one frame at a time, with the same results as 2).
        progress: a :class:`pyramid_warp.app.progress.Progress` to report each frame to; None: silent.
        **settings: any setting of :class:`pyramid_warp.SolverConfig` by its Python name
            (``iterations=40``, ``attract_weight=0.5``, ``dynamics=True``); they override the
            prim's ``pyramid:*`` attributes and the config file, as ``--set`` does.

    Returns the run's report, the dict the JSON report holds (``report["summary"]`` has the
    timings, warnings and the frames that did not settle; ``report["units"]`` names every figure's
    unit).  Raises :class:`pyramid_warp.InputError` for bad input (naming the file, prim, frame,
    vertex or setting), with nothing written and the input untouched.  No signal handlers are
    installed (the host application owns them); a ``KeyboardInterrupt`` still leaves no partial
    output behind.
    """
    from .app.frame_loop import deform
    from .app.options import DeformOptions

    options = DeformOptions(
        input=Path(input_path), output=Path(output_path), meshes=tuple(meshes), colliders=tuple(colliders),
        frames=frames, device=device, settings=dict(settings), settings_source=KEYWORD_SOURCE, preset=preset,
        config_file=None if config_file is None else Path(config_file),
        report=None if report_path is None else Path(report_path),
        preview=None if preview in (None, True, False) else Path(preview), write_preview=preview is not False,
        rest_frame=rest_frame, save_every=save_every, input_samples=input_samples, state_every=state_every,
        resume=resume, authoring=authoring, allow_stacked=allow_stacked, writers=writers,
        frames_in_flight=frames_in_flight,
    )
    return deform(options, progress=progress)


def inspect_stage(input_path: str | os.PathLike, *, meshes=(), colliders=(), frames: str | None = None) -> dict:
    """What :func:`deform_stage` would do with the stage, without solving (``pyramid-warp inspect
    --json``): every mesh with what deform would do and why, the skins' rest pose, painted maps and
    settings, the colliders and the frames.  ``result["deform_would"]`` is ``"run"`` or
    ``"refuse"``."""
    from .app.inspect import inspect

    return inspect(Path(input_path), meshes=tuple(meshes), colliders=tuple(colliders), frames=frames)
