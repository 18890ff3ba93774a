"""``pyramid-warp farm``: many shots, each split into chunks of ``--chunk-frames`` frames, solved as
Ray tasks and stitched (docs/farm.md).

Per shot, one task plans it (its solved frames, whether its chunks are chained), one task per chunk
runs ``deform --chunk`` into ``OUTDIR/chunks/`` and one task stitches them into
``OUTDIR/<input name>.usdc`` with its preview.  Independent chunks (quasi-static, or ``--overlap``)
run in parallel; the chunks of a shot with dynamics or colliders are chained, each task taking the
previous one's result as an argument, so Ray starts it once the state it continues from is saved.  A task whose worker dies is run again (``--retries``);
chunk files are written atomically under names fixed by input, settings and frames, so a retry or a
rerun never doubles or loses a frame, and finished chunks are kept (``skip_finished``).  Application
errors (bad input) are not retried: they end the shot and are reported.

Ray is imported only here, and only when ``farm`` runs: the single-machine commands never load it.
Without ``--address`` a local Ray of ``--workers`` CPUs starts in this process, on the loopback
interface and without a dashboard; with one, the tasks run on that cluster, whose nodes must have
pyramid-warp installed and see the same paths.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import signal
import socket
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

from .errors import InputError

#: deform's options that the farm applies to every shot (the others name one run's files).
BORROWED_OPTIONS = ("mesh", "collider", "frames", "device", "iterations", "solver", "dynamics", "config", "preset",
                    "accuracy", "set", "rest_frame", "collision_substeps", "input_samples", "save_every", "authoring", "quiet")
REPORT_NAME = "farm_report.json"
CHUNKS_FOLDER = "chunks"


@dataclass
class FarmSpec:
    """Everything ``farm`` needs; the CLI fills it from its flags."""

    inputs: list[Path]
    output_dir: Path
    chunk_frames: int
    workers: int | None = None  # local Ray CPUs (None: this machine's cores)
    address: str | None = None  # a Ray cluster to run on instead
    gpus_per_task: float = 0.0
    retries: int = 3  # runs of a task again after its worker died
    overlap: int = 0  # stateful shots: chunks start this many frames early instead of chaining (chunks.py)
    report: Path | None = None  # None: OUTDIR/farm_report.json
    deform: dict = field(default_factory=dict)  # DeformOptions fields applied to every shot


def add_farm_parser(commands, deform: argparse.ArgumentParser) -> None:
    """The ``farm`` sub-command; its deform options are deform's own (one definition)."""
    farm = commands.add_parser("farm", help="deform many shots in chunks on Ray and stitch each",
                               description="Deform every INPUT in chunks of --chunk-frames frames as Ray tasks, "
                                           "on a local Ray (--workers) or a cluster (--address), and stitch each "
                                           "shot into OUTDIR/<input name>.usdc with its preview; chunks go to "
                                           "OUTDIR/chunks/ and a summary to OUTDIR/farm_report.json.")
    farm.add_argument("inputs", nargs="+", type=Path, metavar="INPUT", help="the animated USD stages")
    farm.add_argument("-o", "--output-dir", type=Path, required=True, metavar="OUTDIR", help="folder for the results")
    farm.add_argument("--chunk-frames", type=int, required=True, metavar="K", help="solved frames per chunk")
    where = farm.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, metavar="N", help="start a local Ray of N CPUs (default: this machine's cores)")
    where.add_argument("--address", metavar="ADDR", help="run on the Ray cluster at ADDR (host:port or ray://host:port)")
    farm.add_argument("--gpus-per-task", type=float, default=0.0, metavar="G",
                      help="GPUs Ray gives each chunk task; the task runs on the one it is given (default 0: CPU)")
    farm.add_argument("--retries", type=int, default=3, metavar="N",
                      help="run a task again up to N times when its worker dies (default 3)")
    farm.add_argument("--overlap", type=int, default=0, metavar="N",
                      help="dynamics or colliders: chunks start N frames early from nothing and run in parallel, "
                      "instead of chained (no longer equal to one run: docs/farm.md; default 0)")
    farm.add_argument("--report", type=Path, metavar="FILE.json", help=f"the summary (default OUTDIR/{REPORT_NAME})")
    shared = farm.add_argument_group("deform options, applied to every shot")
    for action in deform._actions:  # noqa: SLF001 - argparse has no public way to share an option
        if action.dest in BORROWED_OPTIONS:
            shared._add_action(action)  # noqa: SLF001


def progress_line(line: str) -> None:
    """Progress goes where deform's goes (stderr); stdout keeps the summary."""
    print(line, file=sys.stderr, flush=True)


def run_farm(spec: FarmSpec, echo=None, chunk_runner=None) -> dict:
    """Run every shot of ``spec`` on Ray; returns the summary report (also written, atomically, to
    ``spec.report`` or OUTDIR/farm_report.json).  ``echo`` prints progress lines (None: silent).
    ``chunk_runner(job, progress)`` solves one chunk in a task (default :func:`solve_chunk`).

    Uses the Ray this process already initialised, else starts one (and stops it at the end)."""
    from .app.partial_files import write_file_atomically

    t_begin = time.perf_counter()
    shots = _check_spec(spec)
    ray = _import_ray()
    started = False
    if not ray.is_initialized():
        _start_ray(ray, spec)
        started = True
    try:
        _check_resources(ray, spec)
        board = ProgressBoard.remote_class(ray).options(num_cpus=0).remote()
        results = _run_shots(ray, spec, shots, board, echo, chunk_runner or solve_chunk)
        resources = ray.cluster_resources()
    finally:
        if started:
            ray.shutdown()
    report = {"tool": "pyramid-warp farm", "output_dir": str(spec.output_dir.resolve()),
              "chunk_frames": spec.chunk_frames, "ray": {"address": spec.address or "local", "workers": spec.workers,
                                                        "cpus": resources.get("CPU"), "gpus": resources.get("GPU", 0.0),
                                                        "gpus_per_task": spec.gpus_per_task},
              "total_s": time.perf_counter() - t_begin, "shots": results, "workers": _workers(results)}
    report["frames_solved"] = sum(chunk["frame_count"] for shot in results for chunk in shot.get("chunks", [])
                                  if chunk["status"] == "solved")
    report["frames_per_s"] = report["frames_solved"] / report["total_s"]
    report_path = spec.report or spec.output_dir / REPORT_NAME
    write_file_atomically(report_path, (json.dumps(report, indent=2) + "\n").encode())
    report["report"] = str(report_path)
    return report


def _check_spec(spec: FarmSpec) -> list[Path]:
    if spec.chunk_frames < 1:
        raise InputError(f"--chunk-frames {spec.chunk_frames}: must be at least 1")
    if spec.workers is not None and spec.workers < 1:
        raise InputError(f"--workers {spec.workers}: must be at least 1")
    if spec.gpus_per_task < 0 or spec.retries < 0 or spec.overlap < 0:
        raise InputError("--gpus-per-task, --retries and --overlap must be >= 0")
    shots = [Path(os.path.abspath(path)) for path in spec.inputs]
    names = {}
    for given, shot in zip(spec.inputs, shots):
        if not shot.is_file():
            raise InputError(f"INPUT {given}: no such file")
        if shot.stem in names:
            raise InputError(f"INPUT {given} and {names[shot.stem]} would both be written as "
                             f"{shot.stem}.usdc; give the shots different names")
        names[shot.stem] = given
    if spec.output_dir.exists() and not spec.output_dir.is_dir():
        raise InputError(f"-o {spec.output_dir} is a file; name a folder")
    (spec.output_dir / CHUNKS_FOLDER).mkdir(parents=True, exist_ok=True)
    return shots


def _import_ray():
    try:
        import ray
    except ImportError:
        raise InputError("pyramid-warp farm runs its tasks on Ray, which is not installed here: "
                         "pip install 'pyramid-warp[farm]' (or pip install ray)") from None
    return ray


def _start_ray(ray, spec: FarmSpec) -> None:
    with keeping_signal_handlers():
        if spec.address:
            ray.init(address=spec.address, log_to_driver=False, logging_level=logging.WARNING)
            return
        # Embedded: this machine only, on loopback, no dashboard; workers log to Ray's session folder.
        ray.init(num_cpus=spec.workers or os.cpu_count(), include_dashboard=False, _node_ip_address="127.0.0.1",
                 log_to_driver=False, logging_level=logging.WARNING)


@contextlib.contextmanager
def keeping_signal_handlers():
    """Keep this process's SIGINT and SIGTERM handlers across ``ray.init``, which installs its own
    (and leaves them after ``ray.shutdown``): the run's handlers end it cleanly, removing partial
    outputs, and a host application's handlers are its own."""
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in saved.items():
            if handler is not None:
                signal.signal(sig, handler)


def _check_resources(ray, spec: FarmSpec) -> None:
    """Refuse tasks the cluster could never schedule (Ray would leave them pending for ever)."""
    gpus = ray.cluster_resources().get("GPU", 0.0)
    if spec.gpus_per_task > gpus:
        where = f"the Ray cluster at {spec.address}" if spec.address else "this machine"
        raise InputError(f"--gpus-per-task {spec.gpus_per_task:g}: {where} has {gpus:g} GPU(s) for Ray; "
                         "ask for fewer, or leave --gpus-per-task out to run on the CPU")


# --- the tasks ----------------------------------------------------------------------------------


class ProgressBoard:
    """Solved frames per shot and chunk, reported by the tasks (a Ray actor; see :meth:`remote_class`)."""

    def __init__(self):
        self.frames: dict[str, int] = {}

    def frame(self, shot: str, chunk: str) -> None:
        key = f"{shot}|{chunk}"
        self.frames[key] = self.frames.get(key, 0) + 1

    def restart(self, shot: str, chunk: str) -> None:
        """A chunk's task starts (again, after a retry: its frames count from zero)."""
        self.frames[f"{shot}|{chunk}"] = 0

    def snapshot(self) -> dict[str, int]:
        return dict(self.frames)

    @classmethod
    def remote_class(cls, ray):
        return ray.remote(cls)


def solve_chunk(job: dict, progress) -> dict:
    """Solve one chunk (``job["options"]``, DeformOptions with ``chunk`` set); returns its report."""
    from .app.frame_loop import deform

    return deform(job["options"], progress=progress)


def _task_context(options, gpus_per_task: float):
    """The device the task runs on: the GPU Ray gave it (CUDA_VISIBLE_DEVICES holds only that one,
    so Warp sees it as cuda:0), else what --device asked for."""
    import ray

    gpu_ids = [str(g) for g in ray.get_gpu_ids()]
    if gpus_per_task > 0:
        if not gpu_ids:
            raise RuntimeError("Ray gave this task no GPU although --gpus-per-task asked for one")
        options = replace(options, device="cuda:0")
    worker = {"host": socket.gethostname(), "pid": os.getpid(), "node": ray.get_runtime_context().get_node_id(),
              "gpus": gpu_ids, "cuda_visible_devices": os.environ.get("CUDA_VISIBLE_DEVICES")}
    return options, worker


def _quiet_warp() -> None:
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING


def _plan_task(options, overlap: int) -> dict:
    """The shot's solved times and whether its chunks chain (a chunk run that stops once named)."""
    from .app.chunks import ChunkRequest
    from .app.frame_loop import deform

    _quiet_warp()
    planning = replace(options, device="cpu", authoring="inline", report=None,
                       chunk=ChunkRequest(shot_frames=options.frames, plan_only=True, overlap=overlap))
    return deform(planning)["chunk"]


def _chunk_task(runner, job: dict, board, gpus_per_task: float, *after) -> dict:
    """One chunk in a Ray worker: ``after`` (the previous chunk's result, for a chained shot) only
    orders it."""
    from .app.progress import Progress

    _quiet_warp()
    options, worker = _task_context(job["options"], gpus_per_task)
    shot, label = job["shot"], job["label"]

    class BoardProgress(Progress):
        def frame(self, t, iterations, residual, ms):
            super().frame(t, iterations, residual, ms)
            board.frame.remote(shot, label)

    board.restart.remote(shot, label)
    t0 = time.perf_counter()
    report = runner({**job, "options": options}, BoardProgress(quiet=True))
    chunk = report["chunk"]
    warnings = list(report.get("summary", {}).get("warnings", []))
    for row in report.get("per_frame", []):
        warnings.extend(f"frame {row['time']:g}: {w}" for w in row.get("warnings", ()))
    return {"frames": [chunk["times"][0], chunk["times"][-1]], "frame_count": len(chunk["times"]),
            "path": report["output"], "status": chunk["status"], "mode": chunk["mode"], "worker": worker,
            "device": report.get("device", options.device), "seconds": time.perf_counter() - t0, "warnings": warnings}


def _stitch_task(chunk_paths: list[str], output: str, *chunks) -> dict:
    """Stitch a shot once its chunk tasks (``chunks``: their results, passed only to wait for them)
    are done."""
    from .app.stitch import stitch

    return stitch(chunk_paths, output)


# --- the driver ---------------------------------------------------------------------------------


def _run_shots(ray, spec: FarmSpec, shots: list[Path], board, echo, runner) -> list[dict]:
    from .app.chunks import ChunkRequest, chunk_file_name, frame_label
    from .app.options import DeformOptions

    chunks_dir = (spec.output_dir / CHUNKS_FOLDER).resolve()
    task_options = {"max_retries": spec.retries, "num_cpus": 1}
    plan_remote = ray.remote(_plan_task).options(**task_options)
    gpu_options = {"num_gpus": spec.gpus_per_task, "max_calls": 1} if spec.gpus_per_task > 0 else {}
    chunk_remote = ray.remote(_chunk_task).options(**task_options, **gpu_options)
    stitch_remote = ray.remote(_stitch_task).options(**task_options)

    shot_options = {shot: DeformOptions(input=shot, output=chunks_dir, **spec.deform) for shot in shots}
    plans = {shot: plan_remote.remote(options, spec.overlap) for shot, options in shot_options.items()}
    results = {shot: {"input": str(shot), "status": "running"} for shot in shots}
    chunk_refs, stitch_refs, labels = {}, {}, {}
    for shot in shots:
        try:
            plan = ray.get(plans[shot])
        except Exception as exc:  # noqa: BLE001 - a shot that cannot be planned fails alone
            _fail(results[shot], exc)
            continue
        times = plan["shot_times"]
        spans = [times[i:i + spec.chunk_frames] for i in range(0, len(times), spec.chunk_frames)]
        results[shot].update({"mode": plan["mode"], "key": plan["key"], "shot": plan["shot"], "frames": len(times),
                              "chunks": []})
        refs, paths, previous = [], [], ()
        for span in spans:
            frames = frame_label(span[0]) if len(span) == 1 else f"{frame_label(span[0])}:{frame_label(span[-1])}"
            options = replace(shot_options[shot], frames=frames,
                              chunk=ChunkRequest(shot_frames=shot_options[shot].frames, skip_finished=True,
                                                 overlap=spec.overlap))
            job = {"shot": shot.stem, "label": frames, "options": options}
            ref = chunk_remote.remote(runner, job, board, spec.gpus_per_task, *previous)
            labels[ref] = (shot, frames)
            refs.append(ref)
            paths.append(str(chunks_dir / chunk_file_name(shot, plan["key"], span[0], span[-1])))
            if plan["mode"] == "chained":  # the next chunk continues from this one's state
                previous = (ref,)
        chunk_refs[shot] = refs
        # Submitted now, it starts as soon as the shot's own chunks are done.
        stitch_refs[shot] = stitch_remote.remote(paths, str(spec.output_dir.resolve() / f"{shot.stem}.usdc"), *refs)
    _wait(ray, [ref for refs in chunk_refs.values() for ref in refs], list(stitch_refs.values()), board, results, echo)
    for shot, refs in chunk_refs.items():
        done = []
        for ref in refs:
            try:
                done.append(ray.get(ref))
            except Exception as exc:  # noqa: BLE001 - reported per shot
                _fail(results[shot], exc, chunk=labels[ref][1])
                break
        results[shot]["chunks"] = done
    for shot, ref in stitch_refs.items():
        if results[shot]["status"] == "failed":  # a chunk failed: its error, not the stitch's, is the shot's
            continue
        try:
            stitched = ray.get(ref)
        except Exception as exc:  # noqa: BLE001
            _fail(results[shot], exc)
            continue
        results[shot].update({"status": "done", "output": stitched["output"], "preview": stitched["preview"],
                              "manifest": stitched["manifest"]})
    for shot in shots:  # no task of the shot runs now: what killed attempts left behind can go
        key = results[shot].get("key")
        if key:
            results[shot]["removed_partial_files"] = _remove_partials(chunks_dir, f".{shot.stem}.{key}.")
    return [results[shot] for shot in shots]


def _wait(ray, chunk_refs: list, stitch_refs: list, board, results: dict, echo) -> None:
    """Wait for every task, printing the frames solved across the workers as they change."""
    total = sum(result.get("frames", 0) for result in results.values())
    pending, last = list(chunk_refs) + list(stitch_refs), None
    while pending:
        _, pending = ray.wait(pending, num_returns=len(pending), timeout=1.0)
        if echo is None:
            continue
        frames = sum(ray.get(board.snapshot.remote()).values())
        chunks_done = len(chunk_refs) - len(set(pending) & set(chunk_refs))
        line = (f"farm: {min(frames, total)}/{total} frames solved, {chunks_done}/{len(chunk_refs)} chunks done, "
                f"{len(stitch_refs) - len(set(pending) & set(stitch_refs))}/{len(stitch_refs)} shots stitched")
        if line != last:
            echo(line)
            last = line


def _fail(result: dict, exc: Exception, chunk: str | None = None) -> None:
    cause = getattr(exc, "cause", None) or exc
    result["status"] = "failed"
    result["error_kind"] = "input" if isinstance(cause, ValueError) else "runtime"
    where = f"chunk {chunk}: " if chunk else ""
    text = str(cause) if isinstance(cause, ValueError) else f"{type(cause).__name__}: {cause}"
    result["error"] = where + " ".join(text.split())


def _remove_partials(folder: Path, prefix: str) -> int:
    removed = 0
    for path in folder.glob(f"{prefix}*"):
        if ".partial" in path.name:
            path.unlink(missing_ok=True)
            removed += 1
    return removed


def _workers(results: list[dict]) -> list[dict]:
    """Per worker process: the chunks it ran and its busy time."""
    workers: dict[tuple, dict] = {}
    for shot in results:
        for chunk in shot.get("chunks", []):
            w = chunk["worker"]
            entry = workers.setdefault((w["host"], w["pid"]), {**w, "chunks": [], "busy_s": 0.0})
            entry["chunks"].append(f"{Path(shot['input']).stem} {chunk['frames'][0]:g}-{chunk['frames'][1]:g}")
            entry["busy_s"] += chunk["seconds"]
    return list(workers.values())


def summary_lines(report: dict) -> list[str]:
    """The end-of-run summary printed by the CLI."""
    lines = []
    for shot in report["shots"]:
        name = Path(shot["input"]).name
        if shot["status"] == "failed":
            lines.append(f"error: {name}: {shot['error']}")
            continue
        solved = sum(1 for c in shot["chunks"] if c["status"] == "solved")
        lines.append(f"{name}: {shot['frames']} frame(s) in {len(shot['chunks'])} {shot['mode']} chunk(s) "
                     f"({solved} solved, {len(shot['chunks']) - solved} finished before) -> {shot['output']}")
        warnings = sorted({w for c in shot["chunks"] for w in c["warnings"]})
        lines.extend(f"warning: {name}: {w}" for w in warnings[:12])
        if len(warnings) > 12:
            lines.append(f"warning: {name}: and {len(warnings) - 12} more (see the report)")
    lines.append(f"farm: {len(report['shots'])} shot(s) in {report['total_s']:.1f} s on {len(report['workers'])} "
                 f"worker process(es); report: {report['report']}")
    return lines
