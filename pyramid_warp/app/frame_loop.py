"""The ``deform`` job: read -> [collisions, pass 1] -> Deformer.solve -> write, walking every output
time once, in increasing order."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np
import warp as wp

from ..version import __version__
from ..errors import InputError
from ..device import device_or_default
from ..settings import OUTPUT_SUFFIXES, canonical_setting_names, load_config_file, skin_settings
from ..usd.reader import SkinSource, load_skins
from ..usd.schema import read_painted_weights, read_prim_settings
from ..usd.stage import (
    TIME_EPSILON,
    StageMetrics,
    make_frame_grid,
    open_stage,
    output_times,
    read_stage_metrics,
    select_collider_prims,
    select_skins,
)
from ..usd.provenance import find_deltas, provenance_record, stacked_message
from ..usd.writer import DeltaLayerWriter, MeshOutput, check_overrides_win, estimated_delta_bytes, preview_path_for
from . import shot_state
from .background_writer import authoring_mode, frame_writer
from .chunks import ChunkRun, check_chunk_folder
from .interrupt import raise_if_interrupted
from .job import SkinJob
from .options import DeformOptions
from .input_watch import InputWatch
from .kernel_load import load_kernels
from .outputs import OutputPlan, input_files, remove_dead_partials
from .progress import Progress
from .report import REPORT_UNITS, dynamics_summary, mesh_row, stage_row
from .writer_pool import BLOCK_FRAMES, WriterPool, register_pool_outputs, remove_stale_clips, writer_count
from .writer_process import WriterProcess, WriterProcessError


def resolve_device(name: str | None) -> str:
    """``None``/``"auto"`` -> ``device.default_device``; otherwise validated."""
    if name is None or name == "auto":
        return device_or_default(None)
    if name.startswith("cuda") and wp.get_cuda_device_count() == 0:  # asking Warp would print driver errors
        raise InputError(f"--device {name!r}: this machine has no CUDA device (or no CUDA driver); use --device cpu")
    try:
        return str(wp.get_device(name))
    except (RuntimeError, ValueError):
        available = ", ".join(str(d) for d in wp.get_devices())
        raise InputError(f"--device {name!r}: no such device (available: {available})") from None


def plan_outputs(options: DeformOptions) -> tuple[OutputPlan, Path, Path | None, Path | None]:
    """Every file the run will write, registered and checked before anything is read: returns the
    plan and the output, preview and report paths.  A feature that writes more files (saved solver
    states, say) registers them here with ``plan.add(flag, path)``."""
    plan = OutputPlan()
    try:
        if options.chunk is not None:  # the chunk layer is named once the settings are known (ChunkRun.identify)
            report = None if options.report is None else plan.add("--report", options.report)
            return plan, check_chunk_folder(plan, options.output), None, report
        output = plan.add("-o", options.output, suffixes=OUTPUT_SUFFIXES)
        preview = None
        if options.write_preview and options.preview is not None:
            preview = plan.add("--preview", options.preview, suffixes=OUTPUT_SUFFIXES)
        elif options.write_preview:
            preview = plan.add("the preview", preview_path_for(Path(options.output)), suffixes=OUTPUT_SUFFIXES,
                               hint=" (named after -o; choose it with --preview PATH or skip it with --no-preview)")
        report = None if options.report is None else plan.add("--report", options.report)
    except BaseException:
        plan.discard()  # the folders made for the outputs registered before
        raise
    return plan, output, preview, report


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


#: Meshes from this many points on announce every bind step and the bind's time (each step takes
#: seconds there; a smaller mesh binds in well under one).
BIND_STEP_LINES_POINTS = 100_000


def deform(options: DeformOptions, progress: Progress | None = None) -> dict:
    """Deform the selected skins of ``options.input`` and write the delta layer, its preview stage and
    (``options.report``) a JSON report.  Returns the report.  Raises InputError for bad input, with
    nothing written; every output path is checked before the input is read, and all outputs appear
    together at the end or not at all."""
    t_begin = time.perf_counter()
    if options.frames_in_flight not in (1, 2):
        raise ValueError(f"frames_in_flight must be 1 or 2, got {options.frames_in_flight!r}")
    plan, output_path, preview_path, report_path = plan_outputs(options)
    kept = shot_state.KeptState(output_path)
    try:
        with plan:
            return _plan_and_run(options, progress, plan, output_path, preview_path, report_path, t_begin, kept)
    except BaseException as exc:
        kept.settle(exc)
        raise


def _plan_and_run(options: DeformOptions, progress: Progress | None, plan: OutputPlan, output_path: Path,
                  preview_path: Path | None, report_path: Path | None, t_begin: float,
                  kept: shot_state.KeptState) -> dict:
    """deform's checks before the input is read, then the run (inside the plan)."""
    for folder in plan.created_folders:
        (progress or Progress(quiet=True)).note(f"made folder {folder}")
    read = input_files(options.input)
    if options.config_file is not None:
        read[Path(os.path.abspath(options.config_file))] = f"the --config file {options.config_file}"
    plan.check_inputs(read)
    watch = InputWatch(read)
    removed = remove_dead_partials([planned.path for planned in plan.outputs]
                                   + list(shot_state.state_paths(options.output).all()))
    if removed:
        (progress or Progress(quiet=True)).note(
            f"removed {len(removed)} partial file(s) left by a run that ended without cleaning up: "
            + ", ".join(str(path) for path in removed))
    device = resolve_device(options.device)
    mode = authoring_mode(options.authoring, device, options.writers)
    # A writer process starts now, so that its imports overlap reading and binding; a pool's others
    # start once the meshes' sizes are known (the stack stops them with the run).
    first = WriterProcess() if mode == "process" else contextlib.nullcontext()
    with first as process, contextlib.ExitStack() as pools:
        return _deform(options, progress, plan, output_path, preview_path, report_path, t_begin, device,
                       mode, process, watch, kept, read, pools)


def _deform(options: DeformOptions, progress: Progress | None, plan: OutputPlan, output_path: Path,
            preview_path: Path | None, report_path: Path | None, t_begin: float, device: str, mode: str,
            process: WriterProcess | None, watch: InputWatch, kept: shot_state.KeptState, read: dict,
            pools: contextlib.ExitStack) -> dict:
    stage = open_stage(options.input)
    metrics = read_stage_metrics(stage)
    progress = progress or Progress(quiet=True)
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
    progress = progress or Progress(quiet=True)
    progress.start(len(solved_times) if resume_time is None else int(np.sum(solved_times > resume_time + 1e-9)))
    read_s = solve_s = write_s = 0.0
    frame_rows = []
    worst = {"displacement": 0.0, "time": None, "mesh": None}
    warning_frames = []
    # USD authoring overlaps the next frame's device work: on a thread, here once the next frame is
    # enqueued, or in a process of its own.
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
    solved_since_state = 0
    authoring = frame_writer(writer, num_points, device, mode)
    in_flight = None  # (time, host buffers) of the solved frame launched and not finished (overlap)

    def launch_frame(t: float) -> tuple[float, list]:
        """Read frame ``t`` and enqueue every mesh's frame on the device (one wait a frame, at
        finish_frame); with ``overlap``, before the frame launched before it is finished."""
        nonlocal read_s, solve_s
        buffers = []
        for job in jobs:
            t0 = time.perf_counter()
            frame = job.frame_at(t)
            target = job.skin.world_points(t, frame)
            t1 = time.perf_counter()
            buffers.append(authoring.buffer(job.skin.path))
            job.launch(t, frame, target, buffers[-1], in_flight=overlap)
            read_s += t1 - t0
            solve_s += time.perf_counter() - t1
        return t, buffers

    def finish_alone(t: float, buffers: list) -> None:
        """finish_frame of the frame in flight when no solved frame is launched after it: the frames
        before it are authored while the device solves it."""
        nonlocal write_s
        t2 = time.perf_counter()
        authoring.author_pending()
        write_s += time.perf_counter() - t2
        finish_frame(t, buffers)

    def finish_frame(t: float, buffers: list) -> None:
        """Wait for frame ``t``, hand its points over and record its row (and, for a chunk or a
        dynamic shot, what is kept after it)."""
        nonlocal write_s, solve_s, worst, solved_since_state
        row = {"time": t, "seconds": t / metrics.time_codes_per_second, "meshes": {}}
        frame_warnings = []
        for job, points in zip(jobs, buffers):
            t2 = time.perf_counter()
            stats = job.finish()
            t3 = time.perf_counter()
            authoring.write(job.skin.path, t, points)
            solve_s += t3 - t2
            write_s += time.perf_counter() - t3
            row["meshes"][str(job.skin.path)] = stats
            if stats["max_displacement"] > worst["displacement"]:
                worst = {"displacement": stats["max_displacement"], "time": t, "mesh": str(job.skin.path)}
            frame_warnings.extend(job.frame_warnings(stats))
        t4 = time.perf_counter()
        authoring.end_frame(t)
        write_s += time.perf_counter() - t4
        mesh_rows = list(row["meshes"].values())
        row["iterations"] = max(r["iterations"] for r in mesh_rows)
        measured = [r["residual"] for r in mesh_rows if r["residual"] is not None]
        row["residual"] = max(measured) if measured else None
        row["solve_ms"] = sum(r["solve_ms"] for r in mesh_rows)
        if frame_warnings:
            row["warnings"] = frame_warnings
            warning_frames.append(t)
        frame_rows.append(row)
        progress.frame(t, row["iterations"], row["residual"], row["solve_ms"])
        solved_since_state += 1
        if chunk is not None:
            chunk.frame_solved(t, jobs, device)
        elif dynamic and options.state_every > 0 and (solved_since_state >= options.state_every or t == solved_times[-1]):
            authoring.flush()  # the state's frames are the ones authored so far
            shot_state.save_state(state_files, t, {str(job.skin.path): job.state_record(options.input, device)
                                                   for job in jobs if job.config.dynamics}, writer)
            kept.time = t
            solved_since_state = 0

    with writer, authoring, _input_read_failures(watch):
        for t, points in chunk.restored_frames() if chunk is not None else restored:
            for path, local in points.items():
                authoring.write(path, t, local)
            authoring.end_frame(t)
        for t, is_solved in zip(times, solved):
            raise_if_interrupted()
            watch.check()
            t = float(t)
            if resume_time is not None and t <= resume_time + 1e-9:
                continue  # restored from the saved frames
            if not is_solved:
                if in_flight is not None:  # written in time order
                    finish_alone(*in_flight)
                    in_flight = None
                t0 = time.perf_counter()
                locals_ = [job.skin.input_local_points(t) for job in jobs]
                t1 = time.perf_counter()
                for job, local in zip(jobs, locals_):
                    authoring.write(job.skin.path, t, local)
                authoring.end_frame(t)
                read_s += t1 - t0
                write_s += time.perf_counter() - t1
                continue
            try:
                launched = launch_frame(t)
            except Exception:
                if in_flight is not None:  # the frames before the failing one are written, as when serial
                    finish_frame(*in_flight)
                raise
            t2 = time.perf_counter()
            authoring.author_pending()  # the frames before this one, while the device solves it
            write_s += time.perf_counter() - t2
            if in_flight is not None:
                finish_frame(*in_flight)
            in_flight = launched if overlap else None
            if not overlap:
                finish_frame(*launched)
        if in_flight is not None:
            finish_alone(*in_flight)
        t5 = time.perf_counter()
        authoring.close()
        writer.finish()
        chunk_description = None if chunk is None else chunk.finish(plan, outputs, device)
        write_finish_s = time.perf_counter() - t5
        write_s += write_finish_s

    total_s = time.perf_counter() - t_begin
    setup_s = t_bind - t_begin - compile_s
    report = {
        "tool": "pyramid-warp",
        "input": str(Path(options.input).resolve()),
        "output": str(output_path),
        "preview": None if preview_path is None else str(preview_path),
        "report": None if report_path is None else str(report_path),
        "device": device,
        # What each figure is measured in (docs/troubleshooting.md, "The report").
        "units": REPORT_UNITS,
        "selection": {"how": selection.how, "kinds": selection.kinds, "summary": selection.describe()},
        "stage": stage_row(metrics),
        "frames": {
            "spec": grid.spec,
            "stride": grid.stride,
            "solved": [float(times[solved][0]), float(times[solved][-1])],
            "solved_count": int(solved.sum()),
            "written": [float(times[0]), float(times[-1])],
            "written_count": len(times),
        },
        "meshes": [mesh_row(job, [str(p.GetPath()) for p in collider_prims]) for job in jobs],
        "per_frame": frame_rows,
        "summary": {
            "frames": int(solved.sum()),
            "device": device,
            "total_s": total_s,
            # Where the time went; the parts add up to total_s.
            "setup_s": setup_s,  # checking the outputs, opening the stage, reading the skins and settings
            "compile_s": compile_s,  # compiling (first run) or loading the kernels
            "bind_s": bind_s,  # building each skin's solver (rest pose, coordinates, probes)
            "read_s": read_s,
            "solve_s": solve_s,
            "write_s": write_s,  # the frame loop's share: handing frames over, and the last ones at the end
            "write_finish_s": write_finish_s,  # the part of write_s after the last frame: the last frames, the saves
            "other_s": max(0.0, total_s - setup_s - compile_s - bind_s - read_s - solve_s - write_s),
            "authoring_s": authoring.busy_s,  # USD authoring, overlapped with the loop or its device work
            "authoring": authoring.mode,  # where it ran: "inline", "thread" or "process"
            "writers": writers,  # USD writer processes (several: the samples are in value-clip layers)
            "output_bytes": sum(plan.size(path) for path in [output_path, *pool_paths]),
            "preview_bytes": 0 if preview_path is None else plan.size(preview_path),
            "max_displacement": worst["displacement"],
            "max_displacement_frame": worst["time"],
            "max_displacement_mesh": worst["mesh"],
            "frames_with_warnings": warning_frames,
            "warnings": warnings,
            "unsettled": [r for r in (job.settle_report() for job in jobs) if r is not None],
            "strained": [r for job in jobs for r in job.strain_report()],
            "quality": {str(job.skin.path): job.quality_summary() for job in jobs if job.quality_rows},
        },
    }
    if chunk is not None:
        report["chunk"] = {**chunk_description, "status": "solved"}
        report["frames"]["written"] = [chunk_description["times"][0], chunk_description["times"][-1]]
        report["frames"]["written_count"] = len(chunk_description["times"])
    if dynamic:
        report["summary"]["dynamics"] = dynamics_summary(jobs, frame_rows)
        report["frames"]["resumed_after"] = resume_time
        if chunk is not None:
            report["state"] = None if chunk.state_path is None else str(chunk.state_path)
        else:
            report["state"] = str(state_files.state) if options.state_every > 0 else None
    if pool_paths:
        report["clip_layers"] = [str(path) for path in pool_paths[:-1]]
        report["clip_manifest"] = str(pool_paths[-1])
    if report_path is not None:  # the last file: a failure here still leaves no output behind
        plan.write_bytes(report_path, (json.dumps(report, indent=2) + "\n").encode())
    plan.commit()
    if chunk is None:  # clip layers an earlier run of this output wrote and this one replaced
        remove_stale_clips(output_path, len(pool_paths[:-1]))
    if keeps_state:  # the output holds the state's frames now
        state_files.frames.unlink(missing_ok=True)
    kept.paths = None
    return report


def _overlaps_frames(options: DeformOptions, jobs: list[SkinJob], chunk: ChunkRun | None) -> bool:
    """Whether the loop launches each solved frame before finishing the one before it
    (``options.frames_in_flight`` 2).  Not for dynamics, whose state is carried on the device from
    substep to substep and whose fallback restarts the frame from it (SkinJob.can_overlap), nor for
    a chunk, whose last frame leaves the state the next chunk starts from (read once the frame is
    finished, before a frame after it may change it)."""
    return options.frames_in_flight == 2 and chunk is None and all(job.can_overlap for job in jobs)


@contextlib.contextmanager
def _input_read_failures(watch: InputWatch):
    """A failure while the frames are read says so when an input file changed under the run (a
    truncated usdc fails to read)."""
    try:
        yield
    except Exception:
        watch.check()
        raise


#: About the least the report takes per solved frame and mesh, and the preview.
REPORT_FRAME_BYTES = 400
PREVIEW_BYTES = 512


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
