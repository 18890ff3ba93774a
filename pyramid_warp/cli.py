"""The ``pyramid-warp`` command: deform, inspect, demo.

Exit codes: 0 success, 1 runtime failure, 2 bad input or usage.  Expected errors print one line,
``pyramid-warp: error: ...``, naming the file, prim, frame or vertex, and never a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .settings import SOLVERS

EXIT_OK, EXIT_FAILURE, EXIT_BAD_INPUT = 0, 1, 2


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pyramid-warp",
        description="Pyramid-coordinate soft-tissue deformer for animated USD stages (NVIDIA Warp).",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="{deform,inspect,demo}")

    deform = commands.add_parser("deform", help="deform the skins of a stage and write a USD delta layer",
                                 description="Deform the skins of INPUT and write OUTPUT, a usdc layer of "
                                             "overs, plus OUTPUT's .preview.usda that sublayers it over INPUT.")
    deform.add_argument("input", type=Path, metavar="INPUT", help="the animated USD stage (usd, usda, usdc, usdz)")
    deform.add_argument("-o", "--output", type=Path, required=True, metavar="OUTPUT",
                        help="the delta layer to write (.usdc recommended)")
    _add_selection(deform)
    deform.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: cuda:0 if present, else cpu)")
    deform.add_argument("--iterations", type=int, help="solver iterations per frame (SolverConfig.iterations)")
    deform.add_argument("--solver", choices=SOLVERS, help="jacobi or chebyshev (SolverConfig.solver)")
    deform.add_argument("--dynamics", action="store_true", help="add inertia: successive frames are time steps")
    deform.add_argument("--config", type=Path, metavar="FILE.toml", help="a TOML table of SolverConfig fields, "
                        'optionally with [mesh."/prim/path"] tables')
    deform.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="any SolverConfig field, e.g. --set attract_weight=0.5 (repeatable)")
    deform.add_argument("--rest-frame", type=float, metavar="F", help="use the input at frame F as the rest pose")
    deform.add_argument("--report", type=Path, metavar="FILE.json", help="write a JSON report")
    deform.add_argument("--save-every", type=int, default=25, metavar="N",
                        help="save the layer every N frames to bound memory (default 25)")
    deform.add_argument("--substeps", "--collision-substeps", type=int, dest="collision_substeps", metavar="N",
                        help="collision substeps per frame in pass 1 (the collision_substeps setting; default 4)")
    deform.add_argument("--input-samples", action="store_true",
                        help="with --frames, also solve the input's own sample times inside the range (sub-frames); "
                        "without --frames they always are")
    deform.add_argument("--quiet", action="store_true", help="no progress output")
    deform.add_argument("--alf-progress", action="store_true", help="print ALF_PROGRESS NN%% lines on stdout")

    inspect = commands.add_parser("inspect", help="show what deform would do, without solving")
    inspect.add_argument("input", type=Path, metavar="INPUT")
    _add_selection(inspect)
    inspect.add_argument("--json", action="store_true", help="print JSON instead of text")

    demo = commands.add_parser("demo", help="write the example arm scene, deform it, and say where the result is")
    demo.add_argument("-o", "--output-dir", type=Path, default=Path("demo_out"), metavar="DIR",
                      help="folder for the scene and the result (default ./demo_out)")
    demo.add_argument("--device", default=None, help="cpu, cuda or cuda:N")
    demo.add_argument("--quiet", action="store_true", help="no progress output")
    return parser


def _add_selection(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--mesh", action="append", default=[], metavar="PRIM",
                        help='a mesh to deform (repeatable; default: prims with pyramid:role = "skin")')
    parser.add_argument("--collider", action="append", default=[], metavar="PRIM",
                        help='a collider (repeatable; default: prims with pyramid:role = "collider")')
    parser.add_argument("--frames", metavar="SPEC", help="USD FrameSpec, inclusive: 1001:1100, 1:48x0.5, 12 "
                        "(default: the stage's start to end)")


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
    if args.dynamics:
        settings["dynamics"] = True
    if args.collision_substeps is not None:
        settings["collision_substeps"] = args.collision_substeps
    return settings


def _run_deform(args) -> int:
    from .app.frame_loop import DeformOptions, deform
    from .app.progress import Progress
    from .app.report import report_summary_lines

    options = DeformOptions(
        input=args.input, output=args.output, meshes=tuple(args.mesh), colliders=tuple(args.collider),
        frames=args.frames, device=args.device, settings=_cli_settings(args), config_file=args.config,
        report=args.report, rest_frame=args.rest_frame, save_every=args.save_every,
        input_samples=True if args.input_samples else None,
    )
    if args.save_every < 1:
        raise ValueError(f"--save-every {args.save_every}: must be >= 1")
    report = deform(options, progress=Progress(quiet=args.quiet, alf=args.alf_progress))
    for line in report_summary_lines(report):
        print(line)
    return EXIT_OK


def _run_inspect(args) -> int:
    from .app.inspect import format_inspect, inspect

    info = inspect(args.input, meshes=tuple(args.mesh), colliders=tuple(args.collider), frames=args.frames)
    print(json.dumps(info, indent=2) if args.json else format_inspect(info))
    return EXIT_OK


def _run_demo(args) -> int:
    from . import scenes
    from .app.frame_loop import DeformOptions, deform
    from .app.progress import Progress
    from .app.report import report_summary_lines

    folder = args.output_dir
    folder.mkdir(parents=True, exist_ok=True)
    scene = scenes.write_arm_scene(folder / "arm.usda")
    options = DeformOptions(input=scene, output=folder / "arm_deformed.usdc", device=args.device,
                            report=folder / "arm_report.json")
    report = deform(options, progress=Progress(quiet=args.quiet))
    for line in report_summary_lines(report):
        print(line)
    print(f"scene: {scene}")
    print(f"report: {options.report}")
    print(f"view the result: usdview {report['preview']}")
    return EXIT_OK


def main(argv=None) -> int:
    """Entry point of the ``pyramid-warp`` console script; returns the exit code."""
    args = _build_parser().parse_args(argv)
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING  # Warp's start-up banner would mix into stdout (inspect --json)
    run = {"deform": _run_deform, "inspect": _run_inspect, "demo": _run_demo}[args.command]
    try:
        return run(args)
    except ValueError as exc:  # InputError and SolverConfig's validation: bad input
        return _fail(str(exc), EXIT_BAD_INPUT)
    except KeyboardInterrupt:
        return _fail("interrupted (nothing was written)", 130)
    except OSError as exc:
        return _fail(f"{exc.strerror or exc}: {exc.filename}" if exc.filename else str(exc), EXIT_FAILURE)
    except Exception as exc:  # noqa: BLE001 - a runtime failure still gets one line and exit code 1
        return _fail(f"{type(exc).__name__}: {exc}", EXIT_FAILURE)


def _fail(message: str, code: int) -> int:
    sys.stdout.flush()
    print(f"pyramid-warp: error: {message}", file=sys.stderr)
    return code


if __name__ == "__main__":
    sys.exit(main())
