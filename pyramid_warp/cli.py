"""The ``pyramid-warp`` command: deform, inspect, demo, stitch, farm.

Exit codes: 0 success, 1 runtime failure, 2 bad input or usage.  Expected errors print one line,
``pyramid-warp: error: ...``, naming the file, prim, frame or vertex, and never a traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

from .app.input_watch import read_usdc_without_mmap
from .app.interrupt import RunInterrupted, signals_end_run
from .settings import AUTHORING_MODES, CLI_SOURCE, MAX_ITERATIONS, PRESETS, SOLVERS

# Before pxr is imported: an input rewritten under the run must be a read error, not a SIGBUS.
read_usdc_without_mmap()

EXIT_OK, EXIT_FAILURE, EXIT_BAD_INPUT = 0, 1, 2
# Flags whose value may start with "-" (a negative frame); argparse would take it for a flag.
NEGATIVE_VALUE_FLAGS = ("--frames", "--rest-frame", "--shot-frames")


def _count(flag: str, low: int, high: int):
    """An argparse type: an integer in [low, high], or a message naming the flag's range."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"{value} is out of range: {flag} takes {low} to {high}")
        return value
    parse.__name__ = "integer"
    return parse


def _writers(text: str) -> int | None:
    """``--writers``: "auto" (None) or a count of 1 or more."""
    return None if text == "auto" else _count("--writers", 1, 256)(text)


class _Renamed(argparse.Action):
    """``--substeps``, which meant collision steps here and dynamics steps in --set: a usage error
    naming both settings, so that neither meaning is guessed."""

    def __call__(self, parser, namespace, values, option_string=None):
        parser.error("--substeps was ambiguous and is gone: collision pass-1 steps are --collision-substeps N, "
                     "dynamics solves per frame are --set dynamics_substeps=N")


def _share(flag: str):
    """An argparse type: a share of the bounding-box diagonal in (0, 1), or a message naming the flag."""
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not 0.0 < value < 1.0:
            raise argparse.ArgumentTypeError(f"{value:g} is out of range: {flag} takes a share of the diagonal "
                                             "between 0 and 1, e.g. 1e-4")
        return value
    parse.__name__ = "share"
    return parse


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    from pxr import Usd

    from .version import __version__

    try:
        warp_version = version("warp-lang")
    except PackageNotFoundError:
        warp_version = "not installed"
    return f"pyramid-warp {__version__} (Warp {warp_version}, USD {'.'.join(map(str, Usd.GetVersion()))})"


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pyramid-warp",
        description="Pyramid-coordinate soft-tissue deformer for animated USD stages (NVIDIA Warp).",
    )
    parser.add_argument("--version", action="version", version=_version())
    commands = parser.add_subparsers(dest="command", required=True, metavar="{deform,inspect,demo,stitch,farm}")

    deform = commands.add_parser("deform", help="deform the skins of a stage and write a USD delta layer",
                                 description="Deform the skins of INPUT and write OUTPUT, a usdc layer of "
                                             "overs, plus OUTPUT's .preview.usda that sublayers it over INPUT.")
    deform.add_argument("input", type=Path, metavar="INPUT", help="the animated USD stage (usd, usda, usdc, usdz)")
    deform.add_argument("-o", "--output", type=Path, required=True, metavar="OUTPUT",
                        help="the delta layer to write (.usdc recommended)")
    _add_selection(deform)
    deform.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: cuda:0 if present, else cpu)")
    deform.add_argument("--iterations", type=_count("--iterations", 0, MAX_ITERATIONS), metavar="N",
                        help="solver iterations per frame (SolverConfig.iterations)")
    deform.add_argument("--solver", choices=SOLVERS, help="jacobi or chebyshev (SolverConfig.solver)")
    deform.add_argument("--dynamics", action="store_true", help="jiggle about the animation: successive frames are time steps")
    deform.add_argument("--state-every", type=int, default=25, metavar="N",
                        help="dynamics: save the shot's state beside the output every N solved frames (0 = never; default 25)")
    deform.add_argument("--resume", action="store_true",
                        help="dynamics: continue from the state saved beside the output (identical to an uninterrupted run)")
    deform.add_argument("--config", type=Path, metavar="FILE.toml", help="a TOML table of SolverConfig fields, "
                        'optionally with [mesh."/prim/path"] tables')
    deform.add_argument("--preset", choices=tuple(PRESETS),
                        help="settings to start from, over any pyramid:preset or TOML preset (default production, "
                        "the defaults; preview: fast looks; reference: converged float64; docs/presets.md)")
    deform.add_argument("--accuracy", type=_share("--accuracy"), metavar="SHARE",
                        help="stop each frame once the solver's estimate of its remaining error is below SHARE of "
                        "the bounding-box diagonal, e.g. 1e-4 (the accuracy setting; --iterations caps it)")
    deform.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="any setting by its Python/TOML name, e.g. --set attract_weight=0.5 (repeatable; the USD "
                             "spelling attractWeight is read too, with a hint)")
    deform.add_argument("--rest-frame", type=float, metavar="F",
                        help="use the input at frame F (inside the stage's range) as the rest pose")
    deform.add_argument("--report", type=Path, metavar="FILE.json", help="write a JSON report")
    preview = deform.add_mutually_exclusive_group()
    preview.add_argument("--preview", type=Path, metavar="FILE.usda",
                         help="the preview stage to write (default: OUTPUT's .preview.usda beside it)")
    preview.add_argument("--no-preview", action="store_true", help="write no preview stage")
    deform.add_argument("--save-every", type=_count("--save-every", 1, 1_000_000), default=None, metavar="N",
                        help="save the layer to its partial file every N frames to bound memory (default: every "
                        "64 MB of frames; saving far more often makes a long shot's partial file grow)")
    deform.add_argument("--collision-substeps", type=_count("--collision-substeps", 1, 1024), metavar="N",
                        help="collision pass-1 steps per frame (the collision_substeps setting; default 4); "
                             "dynamics steps are --set dynamics_substeps=N")
    deform.add_argument("--substeps", action=_Renamed, nargs="?", help=argparse.SUPPRESS)
    deform.add_argument("--input-samples", action="store_true",
                        help="with --frames, also solve the input's own sample times inside the range (sub-frames); "
                        "without --frames they always are")
    deform.add_argument("--authoring", choices=AUTHORING_MODES, default="auto",
                        help="where USD authoring runs, overlapped with the solve (default auto: a writer process "
                        "of its own on CUDA, a thread on the CPU)")
    deform.add_argument("--writers", type=_writers, default=None, metavar="N",
                        help="USD writer processes (default auto: 1 below 50k points a frame, more for big meshes "
                        "on CUDA, within the cores); N > 1 writes the frames as value-clip layers beside OUTPUT "
                        "(docs/outputs.md)")
    deform.add_argument("--frames-in-flight", type=_count("--frames-in-flight", 1, 2), default=2, metavar="N",
                        help="frames enqueued on the device at once: 2 (default) launches the next frame before "
                        "the last one is written, where the run allows it (not dynamics or chunks); 1 solves "
                        "one frame at a time (the same results)")
    _add_allow_stacked(deform)
    deform.add_argument("--quiet", action="store_true",
                        help="print errors only (no progress, results or warnings; --report keeps the figures and "
                             "warnings; --alf-progress lines are still printed)")
    deform.add_argument("--alf-progress", action="store_true", help="print ALF_PROGRESS NN%% lines on stdout")
    _add_chunk_options(deform)

    inspect = commands.add_parser("inspect", help="show what deform would do, without solving",
                                  description="List every mesh of INPUT with what deform would do with it and "
                                              "why. Exits 2 when deform would refuse the stage.")
    inspect.add_argument("input", type=Path, metavar="INPUT", help="the USD stage to look at (usd, usda, usdc, usdz)")
    _add_selection(inspect)
    _add_allow_stacked(inspect)
    inspect.add_argument("--json", action="store_true", help="print JSON instead of text")

    _add_stitch_and_farm(commands, deform)

    demo = commands.add_parser("demo", help="write the example arm scene, deform it, and say where the result is")
    demo.add_argument("-o", "--output-dir", type=Path, default=Path("demo_out"), metavar="DIR",
                      help="folder for the scene and the result (default ./demo_out)")
    demo.add_argument("--device", default=None, help="cpu, cuda or cuda:N")
    demo.add_argument("--quiet", action="store_true", help="print errors only")
    return parser


def _add_chunk_options(deform: argparse.ArgumentParser) -> None:
    chunk = deform.add_argument_group("chunks (docs/farm.md)")
    chunk.add_argument("--chunk", action="store_true",
                       help="write only the --frames of the shot as a chunk layer in the folder -o names, named by "
                       "input, settings and frames (join the chunks with pyramid-warp stitch)")
    chunk.add_argument("--shot-frames", metavar="SPEC",
                       help="with --chunk: the whole shot's frames, the same for all its chunks (default: the "
                       "stage's start to end)")
    chunk.add_argument("--skip-finished", action="store_true",
                       help="with --chunk: keep a finished chunk of the same name instead of solving it again")
    chunk.add_argument("--overlap", type=_count("--overlap", 0, 1_000_000), default=0, metavar="N",
                       help="with --chunk, dynamics or colliders: start N frames early from nothing instead of from "
                       "the previous chunk's state (chunks run in parallel, no longer equal to one run; default 0)")


def _add_stitch_and_farm(commands, deform: argparse.ArgumentParser) -> None:
    stitch = commands.add_parser("stitch", help="join the chunks of a shot into one result with USD value clips",
                                 description="Join the chunk layers of one shot (deform --chunk) into OUTPUT, a layer "
                                             "of value clips, with its manifest and its .preview.usda beside it.")
    stitch.add_argument("chunks", nargs="+", type=Path, metavar="CHUNK", help="the chunk layers, in any order")
    stitch.add_argument("-o", "--output", type=Path, required=True, metavar="OUTPUT", help="the result layer to write")
    preview = stitch.add_mutually_exclusive_group()
    preview.add_argument("--preview", type=Path, metavar="FILE.usda",
                         help="the preview stage to write (default: OUTPUT's .preview.usda beside it)")
    preview.add_argument("--no-preview", action="store_true", help="write no preview stage")
    stitch.add_argument("--report", type=Path, metavar="FILE.json", help="write a JSON report")

    from .farm import add_farm_parser

    add_farm_parser(commands, deform)


def _add_selection(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--mesh", action="append", default=[], metavar="PRIM",
                        help='a mesh to deform (repeatable; default: prims with pyramid:role = "skin")')
    parser.add_argument("--collider", action="append", default=[], metavar="PRIM",
                        help='a Mesh, Cube, Sphere or Capsule prim to keep the skins out of (repeatable; default: '
                        'prims with pyramid:role = "collider")')
    parser.add_argument("--frames", metavar="SPEC", help="USD FrameSpec, inclusive: 1001:1100, 1:48x0.5, 12, "
                        "-5:2 (default: the stage's start to end)")


def _add_allow_stacked(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--allow-stacked", action="store_true",
                        help="deform an input that already holds a pyramid-warp delta layer (a previous run's "
                        "preview, or a stage that sublayers a delta): the deformations compound; refused without it")


def _cli_settings(args) -> dict:
    settings = {}
    for item in args.set:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise ValueError(f"--set {item!r}: expected NAME=VALUE")
        settings[name.strip()] = value.strip()
    if args.iterations is not None:
        settings["iterations"] = args.iterations
    if args.solver is not None:
        settings["solver"] = args.solver
    if args.accuracy is not None:
        settings["accuracy"] = args.accuracy
    if args.dynamics:
        settings["dynamics"] = True
    if args.collision_substeps is not None:
        settings["collision_substeps"] = args.collision_substeps
    return settings


def _shared_deform_fields(args) -> dict:
    """The DeformOptions fields of the flags ``deform`` and ``farm`` share (farm applies them to
    every shot)."""
    return {"meshes": tuple(args.mesh), "colliders": tuple(args.collider), "frames": args.frames,
            "device": args.device, "settings": _cli_settings(args), "settings_source": CLI_SOURCE,
            "config_file": args.config, "preset": args.preset, "rest_frame": args.rest_frame,
            "save_every": args.save_every, "input_samples": True if args.input_samples else None,
            "authoring": args.authoring}


def _run_deform(args) -> int:
    from .app.frame_loop import deform
    from .app.options import DeformOptions
    from .app.progress import Progress

    options = DeformOptions(
        input=args.input, output=args.output, **_shared_deform_fields(args), report=args.report,
        preview=args.preview, write_preview=not args.no_preview, state_every=args.state_every,
        resume=args.resume, allow_stacked=args.allow_stacked, writers=args.writers,
        frames_in_flight=args.frames_in_flight,
    )
    if args.state_every < 0:
        raise ValueError(f"--state-every {args.state_every}: must be >= 0")
    if args.chunk:
        from .app.chunks import ChunkRequest

        if args.preview is not None:
            raise ValueError("--chunk writes a chunk layer only: no --preview (stitch writes the shot's)")
        options.chunk = ChunkRequest(shot_frames=args.shot_frames, skip_finished=args.skip_finished,
                                     overlap=args.overlap)
    elif args.shot_frames is not None or args.skip_finished or args.overlap:
        raise ValueError("--shot-frames, --skip-finished and --overlap describe a chunk; add --chunk")
    progress = Progress(quiet=args.quiet, alf=args.alf_progress)
    startup_s = time.perf_counter() - args.started
    try:
        report = deform(options, progress=progress)
    finally:
        progress.end_line()
    if report.get("chunk", {}).get("status") == "skipped":
        if not args.quiet:
            print(f"kept the finished chunk {report['output']} (--skip-finished)")
        return EXIT_OK
    _print_outcome(report, args.quiet, startup_s)
    if "chunk" in report and not args.quiet:
        from .app.chunks import chunk_summary_line

        print(chunk_summary_line(report["chunk"], report.get("state")))
    return EXIT_OK


def _run_farm(args) -> int:
    """``pyramid-warp farm``: run, print the summary, exit 0, or 2 / 1 when a shot failed."""
    from .farm import FarmSpec, progress_line, run_farm, summary_lines

    spec = FarmSpec(inputs=list(args.inputs), output_dir=args.output_dir, chunk_frames=args.chunk_frames,
                    workers=args.workers, address=args.address, gpus_per_task=args.gpus_per_task,
                    retries=args.retries, overlap=args.overlap, report=args.report,
                    deform=_shared_deform_fields(args))
    report = run_farm(spec, echo=None if args.quiet else progress_line)
    for line in summary_lines(report):
        print(line)
    failed = [shot for shot in report["shots"] if shot["status"] == "failed"]
    if not failed:
        return EXIT_OK
    return EXIT_BAD_INPUT if all(shot["error_kind"] == "input" for shot in failed) else EXIT_FAILURE


def _run_stitch(args) -> int:
    from .app.stitch import stitch

    report = stitch(args.chunks, args.output, preview=args.preview, write_preview=not args.no_preview,
                    report=args.report)
    print(f"stitched {len(report['chunks'])} chunk(s), frames {report['frames'][0]:g} to {report['frames'][1]:g} "
          f"({report['mode']}), into {report['output']}")
    if report["preview"]:
        print(f"preview: {report['preview']}")
    return EXIT_OK


def _print_outcome(report: dict, quiet: bool, startup_s: float | None = None) -> None:
    """The stream policy: results and paths on stdout, progress, warnings and notes on stderr;
    ``--quiet`` prints neither (errors only)."""
    from .app.report import report_summary_lines, report_warning_lines

    if quiet:
        return
    for line in report_summary_lines(report, startup_s):
        print(line)
    sys.stdout.flush()
    for line in report_warning_lines(report):
        print(line, file=sys.stderr)


def _run_inspect(args) -> int:
    from .app.inspect import format_inspect, inspect

    info = inspect(args.input, meshes=tuple(args.mesh), colliders=tuple(args.collider), frames=args.frames,
                   allow_stacked=args.allow_stacked)
    print(json.dumps(info, indent=2) if args.json else format_inspect(info))
    return EXIT_OK if info["deform_would"] == "run" else EXIT_BAD_INPUT  # a pre-flight check for scripts


def _run_demo(args) -> int:
    from . import scenes
    from .app.frame_loop import deform
    from .app.options import DeformOptions
    from .app.progress import Progress

    folder = args.output_dir
    folder.mkdir(parents=True, exist_ok=True)
    scene = scenes.write_arm_scene(folder / "arm.usda")
    options = DeformOptions(input=scene, output=folder / "arm_deformed.usdc", device=args.device,
                            report=folder / "arm_report.json")
    progress = Progress(quiet=args.quiet)
    startup_s = time.perf_counter() - args.started
    try:
        report = deform(options, progress=progress)
    finally:
        progress.end_line()
    _print_outcome(report, args.quiet, startup_s)
    print(f"scene: {scene}")
    print(f"view the result: usdview {report['preview']}")
    return EXIT_OK


def _join_negative_values(argv: list[str]) -> list[str]:
    """``--frames -5:2`` -> ``--frames=-5:2``: a value that starts like a negative number is a value."""
    joined, i = [], 0
    while i < len(argv):
        value = argv[i + 1] if i + 1 < len(argv) else ""
        if argv[i] in NEGATIVE_VALUE_FLAGS and value[:1] == "-" and (value[1:2].isdigit() or value[1:2] == "."):
            joined.append(f"{argv[i]}={value}")
            i += 2
        else:
            joined.append(argv[i])
            i += 1
    return joined


def _init_warp() -> None:
    """Start Warp without its noise: the start-up banner would mix into stdout (inspect --json), and
    on a machine without a CUDA driver the native library prints a driver warning on every command.
    Native messages are captured; any that is not about the missing driver is passed on."""
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as captured:
        os.dup2(captured.fileno(), 2)
        try:
            wp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        captured.seek(0)
        text = captured.read().decode(errors="replace")
    for line in text.splitlines():
        if line.strip() and "CUDA driver" not in line:
            print(line, file=sys.stderr)


def main(argv=None) -> int:
    """Entry point of the ``pyramid-warp`` console script; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    started = time.perf_counter()
    args = _build_parser().parse_args(_join_negative_values(argv))
    args.started = started
    _init_warp()
    run = {"deform": _run_deform, "inspect": _run_inspect, "demo": _run_demo, "stitch": _run_stitch,
           "farm": _run_farm}[args.command]
    try:
        with signals_end_run():
            return run(args)
    except RunInterrupted as exc:
        kept = getattr(exc, "kept_state", None)
        if exc.outputs_complete:
            done = "the outputs were already complete"
        else:
            done = f"no output was written; {kept}" if kept else "nothing was written"
        return _fail(f"{exc} ({done})", exc.exit_code)
    except ValueError as exc:  # InputError and SolverConfig's validation: bad input
        return _fail(str(exc), EXIT_BAD_INPUT, exc)
    except KeyboardInterrupt:  # Ctrl-C outside the run's signal handling
        return _fail("interrupted (nothing was written)", 130)
    except OSError as exc:
        return _fail(f"{exc.strerror or exc}: {exc.filename}" if exc.filename else str(exc), EXIT_FAILURE, exc)
    except Exception as exc:  # noqa: BLE001 - a runtime failure still gets one line and exit code 1
        return _fail(f"{type(exc).__name__}: {exc}", EXIT_FAILURE, exc)


def _fail(message: str, code: int, exc: BaseException | None = None) -> int:
    """Print the error line, and what a stopped dynamic shot kept (``exc.kept_state``)."""
    sys.stdout.flush()
    print(f"pyramid-warp: error: {message}", file=sys.stderr)
    kept = getattr(exc, "kept_state", None)
    if kept:
        print(f"pyramid-warp: {kept}", file=sys.stderr)
    return code


if __name__ == "__main__":
    sys.exit(main())
