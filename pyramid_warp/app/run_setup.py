"""A ``deform`` run's set-up, everything before its first frame: the stage, the skins and colliders
selected, the settings resolved, the frames to write and solve (a chunk's among them), the writers
and the disk space checked, every skin bound, a dynamic shot's state registered or resumed, and the
delta layer's writer opened.  The frame loop (app/frame_loop.py) runs from the :class:`RunSetup`."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pxr import Usd

from ..errors import InputError
from ..settings import canonical_setting_names, load_config_file, skin_settings
from ..usd.provenance import find_deltas, provenance_record, stacked_message
from ..usd.reader import SkinSource, load_skins
from ..usd.schema import read_painted_weights, read_prim_settings
from ..usd.stage import (
    TIME_EPSILON,
    FrameGrid,
    SkinSelection,
    StageMetrics,
    make_frame_grid,
    open_stage,
    output_times,
    read_stage_metrics,
    select_collider_prims,
    select_skins,
)
from ..usd.writer import DeltaLayerWriter, MeshOutput, check_overrides_win, estimated_delta_bytes
from ..version import __version__
from . import shot_state
from .chunks import ChunkRun
from .job import SkinJob
from .kernel_load import load_kernels
from .options import DeformOptions
from .outputs import OutputPlan, input_files
from .partial_files import remove_dead_partials
from .progress import Progress
from .writer_pool import BLOCK_FRAMES, WriterPool, register_pool_outputs, writer_count
from .writer_process import WriterProcess, WriterProcessError

#: Meshes from this many points on announce every bind step and the bind's time (each step takes
#: seconds there; a smaller mesh binds in well under one).
BIND_STEP_LINES_POINTS = 100_000
#: About the least the report takes per solved frame and mesh, and the preview.
REPORT_FRAME_BYTES = 400
PREVIEW_BYTES = 512


@dataclass
class RunSetup:
    """What the set-up leaves the frame loop and the report."""

    stage: Usd.Stage  # kept open: the skins read their frames from it
    metrics: StageMetrics
    selection: SkinSelection
    collider_prims: list
    grid: FrameGrid
    times: np.ndarray  # the written times, and which of them are solved
    solved: np.ndarray
    solved_times: np.ndarray
    chunk: ChunkRun | None
    output_path: Path  # -o, or the chunk layer a --chunk run writes
    outputs: list[MeshOutput]
    warnings: list[str]
    mode: str  # where USD authoring runs (background_writer.authoring_mode), after any fallback
    writers: int
    pool_paths: list[Path]  # the writers' clip layers and their manifest (several writers)
    compile_s: float
    t_bind: float  # when binding began
    bind_s: float
    jobs: list[SkinJob]
    dynamic: bool
    state_files: shot_state.StatePaths
    resume_time: float | None  # the frame of the state resumed from (None: none)
    keeps_state: bool  # the partial layer is the saved state's frames, kept when the run stops
    restored: list  # the frames resumed from the saved state, rewritten before the first solved one
    num_points: dict
    writer: object  # DeltaLayerWriter, WriterProcess or WriterPool, open
    overlap: bool  # two frames in flight (_overlaps_frames)


def set_up_run(options: DeformOptions, progress: Progress, plan: OutputPlan, output_path: Path,
               preview_path: Path | None, report_path: Path | None, device: str, mode: str,
               process: WriterProcess | None, kept: shot_state.KeptState, read: dict,
               pools: contextlib.ExitStack) -> RunSetup | dict:
    """Set the run up (module doc) in ``plan``, authoring in ``mode`` (by ``process``, the writer
    process started before reading, where there is one; ``pools`` stops a pool's others with the
    run) and filling ``kept`` in for a dynamic shot; ``read`` is every input file.  Returns the
    :class:`RunSetup`, or the report of a chunk run that stops here (a finished chunk kept, or
    only planning)."""
    stage = open_stage(options.input)
    metrics = read_stage_metrics(stage)
    stacked_on = find_deltas(stage)
    if stacked_on and not options.allow_stacked:
        raise InputError(stacked_message(options.input, stacked_on))
    selection = select_skins(stage, options.meshes)
    skin_prims = list(selection.prims)
    if selection.how == "automatic":  # say which meshes were taken before the first frame
        progress.note(selection.describe())
    collider_prims = select_collider_prims(stage, options.colliders)
    overlap = {p.GetPath() for p in skin_prims} & {p.GetPath() for p in collider_prims}
    if overlap:
        raise InputError(f"prim {sorted(overlap)[0]} is selected both as a skin and as a collider")
    # Every kernel the run uses (skinning the input included), compiled on a first run, before any launch.
    compile_s = load_kernels(device, bool(collider_prims), note=progress.note)
    skins = load_skins(stage, skin_prims, device, reference_time=metrics.start)
    start, end, range_warnings = frame_range(metrics, skins)
    grid = make_frame_grid(options.frames, start, end)
    if options.rest_frame is not None and not start - TIME_EPSILON <= options.rest_frame <= end + TIME_EPSILON:
        raise InputError(f"--rest-frame {options.rest_frame:g} is outside the stage's frame range {start:g} to {end:g}")
    file_settings, mesh_tables = load_config_file(options.config_file)
    # USD spellings (attractWeight) are read as the setting they spell, each with a hint.
    cli_settings, spelling_hints = canonical_setting_names(options.settings, options.settings_source)
    file_settings, hints = canonical_setting_names(file_settings, f"--config {options.config_file}:")
    spelling_hints += hints
    for prim_path, table in list(mesh_tables.items()):
        mesh_tables[prim_path], hints = canonical_setting_names(table, f'--config {options.config_file} [mesh."{prim_path}"]:')
        spelling_hints += hints
    unknown = set(mesh_tables) - {str(s.path) for s in skins}
    if unknown:
        raise InputError(f'--config {options.config_file}: [mesh."{sorted(unknown)[0]}"] is not a deformed mesh')

    warnings = list(metrics.warnings) + range_warnings + spelling_hints
    if selection.instances_note():
        warnings.append(selection.instances_note())
    if stacked_on:
        warnings.append(f"deformed on top of the pyramid-warp delta {stacked_on[0].layer} (--allow-stacked): "
                        "the deformations compound")
    if process is not None and options.authoring == "auto":
        try:  # an automatic choice must not fail the run (a DCC's embedded Python, say): fall back
            process.wait_ready()
        except WriterProcessError as error:
            warnings.append(f"USD authoring runs inline: {error}")
            process, mode = None, "inline"
    input_samples = sorted({float(t) for skin in skins for t in skin.input_sample_times()})
    solve_samples = options.frames is None if options.input_samples is None else options.input_samples
    times, solved = output_times(grid, start, end, input_samples, solve_samples)
    first_time = float(times[solved][0])
    chunk = None
    if options.chunk is not None:  # every chunk of a shot starts from the shot's first frame
        if options.resume:
            raise InputError("--resume continues a whole shot; a dynamics chunk continues from the previous chunk's "
                             "state by itself (rerun the chunk without --resume)")
        chunk = ChunkRun(options.chunk, output_path, options.input, grid, start, end, input_samples, options.input_samples)
        first_time = chunk.reference_time
    # Before binding: a delta whose overs would not show is refused without solving anything.
    outputs = [MeshOutput.for_skin(skin) for skin in skins]
    check_overrides_win(stage.GetRootLayer().identifier, outputs, float(times[0]))
    resolved = {str(skin.path): skin_settings(read_prim_settings(skin.prim), file_settings,
                                              mesh_tables.get(str(skin.path), {}), cli_settings, str(skin.path),
                                              options.config_file, options.preset, cli_source=options.settings_source)
                for skin in skins}
    configs = {path: config for path, (config, _) in resolved.items()}
    outputs = [output if configs[str(skin.path)].write_velocities else output.without_velocities(skin)
               for output, skin in zip(outputs, skins)]
    if chunk is not None:
        colliders = [str(p.GetPath()) for p in collider_prims]
        early = chunk.identify(plan, configs, colliders, options.rest_frame)
        if early is not None:  # a finished chunk kept, or only planning
            return early
        output_path = chunk.path
        times, solved = chunk.loop_times()
    dynamic_state = (any(config.dynamics for config in configs.values()) and options.state_every > 0) or options.resume
    one_layer = ("a --chunk run writes one chunk layer" if chunk is not None else
                 "a dynamic shot saving its state (--state-every) writes one layer" if dynamic_state else None)
    writers = writer_count(options.writers, mode,
                           sum(skin.num_points for skin in skins), len(times), one_layer)
    if options.writers is not None and writers < options.writers:
        progress.note(f"--writers {options.writers}: the {len(times)} written frame(s) make "
                      f"{-(-len(times) // BLOCK_FRAMES)} block(s) of {BLOCK_FRAMES}, so {writers} writer(s) author them")
    pool_paths = []
    if writers > 1:
        pool_paths = register_pool_outputs(plan, output_path, writers)
        plan.check_inputs(read)
        remove_dead_partials(pool_paths)
        pool = pools.enter_context(WriterPool(process, writers))  # started now: their imports overlap binding
        progress.note(f"USD authoring by {writers} writer processes, into the value-clip layers "
                      f"{pool_paths[0].name} to {pool_paths[-2].name} beside {output_path.name} (--writers)")
    plan.check_space(_output_estimates(skins, outputs, len(times), int(solved.sum()), output_path, preview_path,
                                       report_path, pool_paths[:-1]))
    t_bind = time.perf_counter()
    jobs = []
    for skin in skins:
        config, preset = resolved[str(skin.path)]
        weights = read_painted_weights(skin.prim, skin.num_points, first_time)
        # Collisions and dynamics carry state between frames: they stay in the first frame's frame.
        first_frame = skin.solve_frame(first_time)
        fixed_frame = first_frame if (collider_prims or config.dynamics) else None
        rest, rest_source = skin.rest_points(options.rest_frame, first_time, first_frame)
        stride = grid.stride if chunk is None else chunk.stride  # a chunk steps as its shot does
        time_step = config.time_step if config.time_step > 0.0 else stride / metrics.time_codes_per_second
        announce = skin.num_points >= BIND_STEP_LINES_POINTS
        job = SkinJob(skin, config, rest, rest_source, weights, device, time_step, metrics.up_axis,
                      fixed_frame=fixed_frame, time_codes_per_second=metrics.time_codes_per_second, preset=preset,
                      on_bind_step=(lambda step, path=skin.path: progress.note(f"binding {path}: {step}"))
                      if announce else None)
        if announce:
            seconds = job.deformer.bind_seconds
            longest = max(seconds, key=seconds.get)
            progress.note(f"bound {skin.path} ({skin.num_points} points) in {sum(seconds.values()):.2f} s; "
                          f"longest step: {longest} ({seconds[longest]:.2f} s)")
        if options.report is not None:
            job.measure_quality()
        if collider_prims:
            job.attach_colliders(stage, [str(p.GetPath()) for p in collider_prims], device)
        jobs.append(job)
        warnings.extend(skin.warnings)
    bind_s = time.perf_counter() - t_bind

    solved_times = times[solved]
    dynamic = any(job.config.dynamics for job in jobs)
    state_files = shot_state.state_paths(options.output)
    if options.resume and not dynamic:
        raise InputError("--resume continues a dynamic shot; no deformed mesh has dynamics on (--dynamics)")
    if chunk is not None:
        if dynamic:
            _refuse_gaps(solved_times, grid.spec)
        chunk.restore(jobs, device)
        resume_time = None
    else:
        resume_time = _prepare_dynamics(plan, options, jobs, solved_times, grid.spec, state_files, device) if dynamic else None
    num_points = {job.skin.path: job.skin.num_points for job in jobs}
    delta = (output_path, options.input, stage.GetRootLayer(), metrics, outputs)
    provenance = provenance_record(
        version=__version__, input_path=str(Path(options.input).resolve()), frames=grid.spec, preset=", ".join(sorted({job.preset for job in jobs})),
        device=device, settings={str(job.skin.path): dataclasses.asdict(job.config) for job in jobs},
        colliders=[str(p.GetPath()) for p in collider_prims], stacked_on=[d.layer for d in stacked_on])
    # A dynamic shot's partial layer is its saved state's frames (shot_state), kept when it stops.
    keeps_state = chunk is None and dynamic and options.state_every > 0
    restored = []
    if resume_time is not None:
        restored = shot_state.saved_frames(shot_state.frames_file(state_files, output_path),
                                           [job.skin.path for job in jobs], resume_time)
    elif keeps_state:
        shot_state.discard_state(state_files)  # this run of the shot supersedes an earlier one's state
    if keeps_state or resume_time is not None:
        kept.paths, kept.time = state_files, resume_time
    partial = {"partial_path": state_files.frames, "keep_partial": True} if keeps_state else {}
    overlap = _overlaps_frames(options, jobs, chunk)
    frames_in_flight = 2 if overlap else 1  # the writers' ring holds them and the one before
    if writers > 1:
        writer = pool.open(*delta, num_points, plan, len(times), preview_path=preview_path,
                           save_every=options.save_every, provenance=provenance, device=device,
                           frames_in_flight=frames_in_flight)
    elif process is not None:
        writer = process.open(*delta, num_points, plan, preview_path=preview_path, save_every=options.save_every,
                              provenance=provenance, device=device, frames_in_flight=frames_in_flight, **partial)
    else:
        writer = DeltaLayerWriter(*delta, plan, preview_path=preview_path, save_every=options.save_every,
                                  provenance=provenance, **partial)
    if writers > 1 or process is not None:
        warnings.extend(writer.warnings)  # a ring the driver would not page-lock
    return RunSetup(stage=stage, metrics=metrics, selection=selection, collider_prims=collider_prims, grid=grid,
                    times=times, solved=solved, solved_times=solved_times, chunk=chunk, output_path=output_path,
                    outputs=outputs, warnings=warnings, mode=mode, writers=writers, pool_paths=pool_paths,
                    compile_s=compile_s, t_bind=t_bind, bind_s=bind_s, jobs=jobs, dynamic=dynamic,
                    state_files=state_files, resume_time=resume_time, keeps_state=keeps_state, restored=restored,
                    num_points=num_points, writer=writer, overlap=overlap)


def frame_range(metrics: StageMetrics, skins: list[SkinSource]) -> tuple[float, float, list[str]]:
    """The stage's range, or (when none is authored) the span of the authored samples of what moves
    the skins (points, skeleton animation, transforms of the mesh and its ancestors)."""
    if metrics.has_authored_range:
        return metrics.start, metrics.end, []
    spans = [s for s in (skin.time_sample_range() for skin in skins) if s is not None]
    if not spans:
        return metrics.start, metrics.end, []
    start, end = min(s[0] for s in spans), max(s[1] for s in spans)
    return start, end, [f"the input authors no start/end time codes; using the skins' samples, {start:g} to {end:g}"]


def _overlaps_frames(options: DeformOptions, jobs: list[SkinJob], chunk: ChunkRun | None) -> bool:
    """Whether the loop launches each solved frame before finishing the one before it
    (``options.frames_in_flight`` 2).  Not for dynamics, whose state is carried on the device from
    substep to substep and whose fallback restarts the frame from it (SkinJob.can_overlap), nor for
    a chunk, whose last frame leaves the state the next chunk starts from (read once the frame is
    finished, before a frame after it may change it)."""
    return options.frames_in_flight == 2 and chunk is None and all(job.can_overlap for job in jobs)


def _output_estimates(skins: list[SkinSource], outputs: list[MeshOutput], written: int, solved: int,
                      output_path: Path, preview_path: Path | None, report_path: Path | None,
                      clip_paths: list[Path]) -> dict[Path, int]:
    """What each output is expected to take, for the disk-space check before solving (with
    ``clip_paths``, the samples are shared among those layers)."""
    delta = estimated_delta_bytes([skin.num_points for skin in skins], written,
                                  [output.velocities for output in outputs])
    estimates = {output_path: delta}
    if clip_paths:
        estimates = {output_path: PREVIEW_BYTES}
        estimates.update({path: -(-delta // len(clip_paths)) for path in clip_paths})
    if preview_path is not None:
        estimates[preview_path] = PREVIEW_BYTES
    if report_path is not None:
        estimates[report_path] = REPORT_FRAME_BYTES * solved * len(skins)
    return estimates


def _refuse_gaps(solved_times: np.ndarray, spec: str) -> None:
    """A dynamic shot steps through every frame: refuse solved frames that skip."""
    gaps = np.flatnonzero(np.diff(solved_times) > 1.0 + 1e-6)
    if gaps.size:
        a, b = solved_times[gaps[0]], solved_times[gaps[0] + 1]
        raise InputError(f"--frames {spec!r}: dynamics steps through every frame, but the solved frames skip from "
                         f"{a:g} to {b:g} (use the substeps setting for finer steps, or a stride <= 1)")


def _prepare_dynamics(plan: OutputPlan, options: DeformOptions, jobs: list[SkinJob], solved_times: np.ndarray,
                      spec: str, state_files, device: str) -> float | None:
    """Refuse frame ranges a dynamic shot cannot step through, register the state files with the
    run's plan and, with ``--resume``, restore every dynamic skin; returns the time of the restored
    state (None: none)."""
    _refuse_gaps(solved_times, spec)
    read = input_files(options.input)
    if options.config_file is not None:
        read[Path(os.path.abspath(options.config_file))] = f"the --config file {options.config_file}"
    shot_state.register_state_paths(plan, state_files, read)
    if not options.resume:
        return None
    saved_time, records = shot_state.load_state(state_files)
    if not np.any(np.abs(solved_times - saved_time) < 1e-6):
        raise InputError(f"--resume: the saved state is at frame {saved_time:g}, which --frames {spec!r} "
                         f"({solved_times[0]:g} to {solved_times[-1]:g}) does not step through")
    for job in jobs:
        if job.config.dynamics:
            record = records.get(str(job.skin.path))
            if record is None:
                raise InputError(f"--resume: {state_files.state} holds no state for prim {job.skin.path}")
            job.restore(record, options.input, device)
    return saved_time
