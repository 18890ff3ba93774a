"""The ``deform`` job: its outputs checked before the input is read, its set-up (app/run_setup.py),
then the frame loop, read -> [collisions, pass 1] -> Deformer.solve -> write, walking every output
time once, in increasing order, and the run's report."""

from __future__ import annotations

import contextlib
import json
import os
import time
from pathlib import Path

import numpy as np
import warp as wp

from ..device import device_or_default
from ..errors import InputError
from ..settings import OUTPUT_SUFFIXES
from ..usd.writer import preview_path_for
from . import shot_state
from .background_writer import authoring_mode, frame_writer
from .chunks import check_chunk_folder
from .input_watch import InputWatch
from .interrupt import raise_if_interrupted
from .options import DeformOptions
from .outputs import OutputPlan, input_files
from .partial_files import remove_dead_partials
from .progress import Progress
from .report import run_report
from .run_setup import set_up_run
from .writer_pool import remove_stale_clips
from .writer_process import WriterProcess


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
    progress = progress or Progress(quiet=True)
    run = set_up_run(options, progress, plan, output_path, preview_path, report_path, device, mode, process, kept,
                     read, pools)
    if isinstance(run, dict):  # a chunk run's report: a finished chunk kept, or only planning
        return run
    metrics, output_path, outputs, jobs, chunk, writer = (run.metrics, run.output_path, run.outputs, run.jobs,
                                                          run.chunk, run.writer)
    times, solved, solved_times, resume_time = run.times, run.solved, run.solved_times, run.resume_time
    dynamic, state_files, overlap = run.dynamic, run.state_files, run.overlap
    progress.start(len(solved_times) if resume_time is None else int(np.sum(solved_times > resume_time + 1e-9)))
    read_s = solve_s = write_s = 0.0
    frame_rows = []
    worst = {"displacement": 0.0, "time": None, "mesh": None}
    warning_frames = []
    solved_since_state = 0
    # USD authoring overlaps the next frame's device work: on a thread, here once the next frame is
    # enqueued, or in a process of its own.
    authoring = frame_writer(writer, run.num_points, device, run.mode)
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
        for t, points in chunk.restored_frames() if chunk is not None else run.restored:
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

    report = run_report(options, run, device, preview_path, report_path, plan, time.perf_counter() - t_begin,
                        t_begin, read_s=read_s, solve_s=solve_s, write_s=write_s, write_finish_s=write_finish_s,
                        frame_rows=frame_rows, worst=worst, warning_frames=warning_frames, authoring=authoring,
                        chunk_description=chunk_description)
    if report_path is not None:  # the last file: a failure here still leaves no output behind
        plan.write_bytes(report_path, (json.dumps(report, indent=2) + "\n").encode())
    plan.commit()
    if chunk is None:  # clip layers an earlier run of this output wrote and this one replaced
        remove_stale_clips(output_path, len(run.pool_paths[:-1]))
    if run.keeps_state:  # the output holds the state's frames now
        state_files.frames.unlink(missing_ok=True)
    kept.paths = None
    return report


@contextlib.contextmanager
def _input_read_failures(watch: InputWatch):
    """A failure while the frames are read says so when an input file changed under the run (a
    truncated usdc fails to read)."""
    try:
        yield
    except Exception:
        watch.check()
        raise
