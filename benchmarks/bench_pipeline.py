"""End-to-end throughput of ``pyramid-warp deform``: frames per second, split into read, solve, write.

    python benchmarks/bench_pipeline.py [--points 100000] [--frames 100] [--device cuda:0]
                                        [--input skel|points] [--cap fan|graded] [--iterations N] [--pyramid-only]
                                        [--authoring inline,process] [--writers 1,2,4,8] [--frames-in-flight 1,2]
                                        [--repeats 2] [--folder DIR]

Before/after on one card in one call (the issue-7 comparison): ``git archive 4ba828b pyramid_warp
kernels benchmarks | tar -x -C base`` beside the checkout, then run this script from ``base`` and from
the checkout with ``--pyramid-only`` (the constraint set the older commit solved), same arguments.

Builds a tube of about ``--points`` points bending over ``--frames`` frames, either skinned with
UsdSkel (read = skinning on the device) or as time-sampled points in a usdc file (read = USD reads),
runs a short warm-up (kernel compilation), then the timed deform, and prints the device, frames per
second and the read/solve/write split (write: the frame loop's own share; USD authoring runs on the
writer thread, overlapped, and is printed beside it).  ``--writers`` measures each writer-process
count in turn (DeformOptions.writers, app/writer_pool.py; "auto" for the automatic count); USD
authoring is then summed over the writers.  ``--frames-in-flight 1,2`` measures the frame loop one
frame at a time and with two frames in flight (DeformOptions.frames_in_flight), in one call.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a source checkout

import numpy as np  # noqa: E402
import warp as wp  # noqa: E402
from pxr import Sdf, Usd, UsdGeom, Vt  # noqa: E402

from pyramid_warp import scenes  # noqa: E402
from pyramid_warp.app.frame_loop import deform  # noqa: E402
from pyramid_warp.app.options import DeformOptions  # noqa: E402
from pyramid_warp.settings import AUTHORING_MODES  # noqa: E402
from pyramid_warp.usd.schema import ROLE_ATTR, SKIN_ROLE

SEGMENTS = 200


def tube_size(points: int, cap: str = "fan") -> tuple[int, int]:
    """(rings, segments) of a tube of about ``points`` vertices: ``points`` // SEGMENTS rings with fan
    caps (two more points), fewer where graded caps hold more of them."""
    beyond_fan = 2 * (scenes.cap_points(SEGMENTS, cap) - scenes.cap_points(SEGMENTS, "fan"))
    return max((points - beyond_fan) // SEGMENTS, 2), SEGMENTS


def write_points_input(path: Path, points: int, frames: int, cap: str = "fan") -> Path:
    """A tube closed by ``cap`` ends bending about Z, as time-sampled points in a usdc layer (Sdf writes)."""
    rings, segments = tube_size(points, cap)
    rest, counts, indices = scenes.tube_mesh(rings, segments, 30.0, 4.0, cap=cap)
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    stage.SetTimeCodesPerSecond(24)
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(frames)
    root = UsdGeom.Xform.Define(stage, "/Bench")
    stage.SetDefaultPrim(root.GetPrim())
    mesh = UsdGeom.Mesh.Define(stage, "/Bench/Tube")
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(counts))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(indices))
    mesh.GetPrim().CreateAttribute(ROLE_ATTR, Sdf.ValueTypeNames.String, custom=True).Set(SKIN_ROLE)
    attr = mesh.CreatePointsAttr()
    layer = stage.GetRootLayer()
    share = np.clip((rest[:, 0] - 10.0) / 10.0, 0.0, 1.0)[:, None]  # 0 before the elbow, 1 after
    for f in range(1, frames + 1):
        rotation = scenes.rotation_z(90.0 * (f - 1) / max(frames - 1, 1))
        bent = (1.0 - share) * rest + share * ((rest - [15.0, 0, 0]) @ rotation + [15.0, 0, 0])
        layer.SetTimeSample(attr.GetPath(), f, Vt.Vec3fArray.FromNumpy(bent.astype(np.float32)))
        if f % 25 == 0:
            layer.Save()
    layer.Save()
    return path


def build_input(kind: str, folder: Path, points: int, frames: int, cap: str = "fan") -> Path:
    if kind == "skel":
        rings, segments = tube_size(points, cap)
        return scenes.write_arm_scene(folder / "bench_arm.usdc", frames=frames, rings=rings, segments=segments, cap=cap)
    return write_points_input(folder / "bench_points.usdc", points, frames, cap)


def run(args) -> list[dict]:
    """Build the input once, warm up, then one timed deform per mode of ``args.authoring`` (a comma
    list), all of them ``args.repeats`` times, alternated in this one process."""
    folder = Path(args.folder) if args.folder else Path(tempfile.mkdtemp(prefix="pyramid_warp_bench_"))
    folder.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    source = build_input(args.input, folder, args.points, args.frames, args.cap)
    build_s = time.perf_counter() - t0
    settings = {} if args.iterations is None else {"iterations": args.iterations}
    if args.pyramid_only:  # the constraint set of the benchmarks before edge strain, volume and bending were defaults
        settings.update(edge_strain_weight=0.0, volume_weight=0.0, bending_weight=0.0, height_mode="absolute")
    # Warm-up: compile and load every kernel on this device, outside the timing.
    deform(DeformOptions(input=source, output=folder / "warmup.usdc", frames="1:2", device=args.device,
                         settings=settings))
    results = []
    for _ in range(args.repeats):
        for authoring in args.authoring.split(","):
            for writers in args.writers:
                for in_flight in args.frames_in_flight:
                    result = measure(source, folder, args, settings, authoring, writers, in_flight)
                    result["input_build_s"] = build_s
                    results.append(result)
    if not args.keep:
        for path in folder.iterdir():
            path.unlink()
        if not args.folder:
            folder.rmdir()
    return results


def measure(source: Path, folder: Path, args, settings: dict, authoring: str, writers: int | None,
            frames_in_flight: int) -> dict:
    report = deform(DeformOptions(input=source, output=folder / "bench_out.usdc", device=args.device,
                                  settings=settings, authoring=authoring, writers=writers,
                                  frames_in_flight=frames_in_flight))
    s = report["summary"]
    frames = s["frames"]
    points = report["meshes"][0]["points"]
    setup_s = s["total_s"] - s["read_s"] - s["solve_s"] - s["write_s"]
    result = {
        "device": s["device"],
        "device_name": wp.get_device(s["device"]).name,
        "input": args.input,
        "cap": args.cap,
        "points": points,
        "frames": frames,
        "iterations": report["meshes"][0]["settings"]["iterations"],
        "fps": frames / s["total_s"],
        "fps_frame_loop": frames / (s["read_s"] + s["solve_s"] + s["write_s"]),
        "total_s": s["total_s"],
        "setup_s": setup_s,
        # The report's split of it: before the bind (stage, skins, writers started), kernel loads, bind, the rest.
        "setup_split_s": {k: s[k] for k in ("setup_s", "compile_s", "bind_s", "other_s")},
        "read_ms_per_frame": 1e3 * s["read_s"] / frames,
        "solve_ms_per_frame": 1e3 * s["solve_s"] / frames,
        "write_ms_per_frame": 1e3 * s["write_s"] / frames,
        # The frame loop's hand-over itself, without what follows the last frame (write_finish_s).
        "handoff_ms_per_frame": 1e3 * (s["write_s"] - s["write_finish_s"]) / frames,
        "write_finish_s": s["write_finish_s"],
        "authoring_ms_per_frame": 1e3 * s.get("authoring_s", s["write_s"]) / frames,
        "authoring": s.get("authoring", "none"),
        "writers": s.get("writers", 1),
        "frames_in_flight": frames_in_flight,
        "io_over_solve": (s["read_s"] + s["write_s"]) / max(s["solve_s"], 1e-12),
        "output_mb": s["output_bytes"] / 1e6,
        # Frames the safeguard rolled back (each re-solved with plain sweeps at three times the cost).
        "frames_rolled_back": sum(1 for row in report["per_frame"] if any(m["rollbacks"] for m in row["meshes"].values())),
    }
    if wp.get_device(s["device"]).is_cuda and not args.no_device_timing:
        try:
            result.update(device_timing(source, folder, args.device, settings, authoring, writers,
                                        frames_in_flight, result["solve_ms_per_frame"]))
        except Exception as exc:  # noqa: BLE001 - the figures above stand without it
            result["device_timing_error"] = f"{type(exc).__name__}: {exc}"
    return result


def device_timing(source: Path, folder: Path, device, settings: dict, authoring: str, writers: int | None,
                  frames_in_flight: int, solve_ms_per_frame: float) -> dict:
    """CUDA only: the same deform again under Warp's activity timing (events around every kernel,
    graph launch and copy, so its own frame rate is not reported): the device's busy time a frame,
    and the solve's host overhead beyond it (the untimed run's solve time minus the device time)."""
    wp.timing_begin(cuda_filter=wp.TIMING_KERNEL | wp.TIMING_GRAPH | wp.TIMING_MEMCPY | wp.TIMING_MEMSET)
    report = deform(DeformOptions(input=source, output=folder / "timed_out.usdc", device=device, settings=settings,
                                  authoring=authoring, writers=writers, frames_in_flight=frames_in_flight))
    activities = wp.timing_end()
    frames = report["summary"]["frames"]
    device_ms = sum(a.elapsed for a in activities) / frames  # TimingResult.elapsed is in milliseconds
    return {"device_ms_per_frame": device_ms, "solve_host_overhead_ms_per_frame": solve_ms_per_frame - device_ms,
            "device_activities_per_frame": len(activities) / frames}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=100_000)
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--device", default=None, help="default: cuda:0 if present, else cpu")
    parser.add_argument("--input", choices=("skel", "points"), default="skel")
    parser.add_argument("--cap", choices=scenes.TUBE_CAPS, default="fan",
                        help="the tube's ends: fan (a centre vertex with a neighbour per segment, 200) or graded "
                             "(rings shrinking to the centre, at most 7 neighbours a vertex)")
    parser.add_argument("--iterations", type=int, default=None, help="default: SolverConfig's")
    parser.add_argument("--pyramid-only", action="store_true",
                        help="pyramid and attraction terms only, absolute heights (comparable with older runs)")
    parser.add_argument("--authoring", type=_modes, default="auto", metavar="MODE[,MODE...]",
                        help="where USD authoring runs (DeformOptions.authoring; auto: a process on CUDA); "
                        "several modes are measured in turn")
    parser.add_argument("--writers", type=_writer_counts, default=[None], metavar="N[,N...]",
                        help="USD writer processes (DeformOptions.writers; default auto); several counts are "
                        "measured in turn, e.g. 1,2,4,8")
    parser.add_argument("--frames-in-flight", type=_in_flight_counts, default=[2], metavar="N[,N...]",
                        help="solved frames on the device at once (DeformOptions.frames_in_flight: 1 or 2; "
                             "default 2); several are measured in turn")
    parser.add_argument("--repeats", type=int, default=1, help="run the modes this many times, alternated")
    parser.add_argument("--no-device-timing", action="store_true",
                        help="CUDA: skip the second, activity-timed deform of each run")
    parser.add_argument("--folder", help="where to write the input and output (default: a temporary folder)")
    parser.add_argument("--keep", action="store_true", help="keep the files")
    args = parser.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    results = run(args)
    for r in results:
        print(f"device {r['device']} ({r['device_name']}), {r['input']} input, {r['points']} points, "
              f"{r['frames']} frames, {r['iterations']} iterations, authoring {r['authoring']}, "
              f"{r['writers']} writer(s), {r['frames_in_flight']} frame(s) in flight")
        print(f"  {r['fps']:.1f} frames/s end to end ({r['total_s']:.2f} s, setup {r['setup_s']:.2f} s); "
              f"frame loop {r['fps_frame_loop']:.1f} frames/s")
        print(f"  per frame: read {r['read_ms_per_frame']:.2f} ms, solve {r['solve_ms_per_frame']:.2f} ms, "
              f"write {r['write_ms_per_frame']:.2f} ms (USD authoring {r['authoring_ms_per_frame']:.2f} ms, "
              f"{r['authoring']}); (read + write) / solve = {r['io_over_solve']:.2f}")
        print(f"  write: hand-over {r['handoff_ms_per_frame']:.2f} ms a frame, then {r['write_finish_s']:.2f} s "
              f"after the last frame (its authoring and the saves)")
        print(f"  output {r['output_mb']:.1f} MB; {r['frames_rolled_back']} frame(s) rolled back by the safeguard")
        if "device_ms_per_frame" in r:
            print(f"  device busy {r['device_ms_per_frame']:.3f} ms a frame ({r['device_activities_per_frame']:.0f} "
                  f"activities); solve host overhead beyond it {r['solve_host_overhead_ms_per_frame']:.3f} ms")
    print(json.dumps(results))
    return 0


def _writer_counts(text: str) -> list[int | None]:
    counts = []
    for word in text.split(","):
        if word != "auto" and not (word.isdigit() and int(word) >= 1):
            raise argparse.ArgumentTypeError(f"{word!r} is not a writer count (1 or more, or auto)")
        counts.append(None if word == "auto" else int(word))
    return counts


def _in_flight_counts(text: str) -> list[int]:
    if any(word not in ("1", "2") for word in text.split(",")):
        raise argparse.ArgumentTypeError(f"{text!r}: frames in flight are 1 or 2")
    return [int(word) for word in text.split(",")]


def _modes(text: str) -> str:
    unknown = [mode for mode in text.split(",") if mode not in AUTHORING_MODES]
    if unknown:
        raise argparse.ArgumentTypeError(f"{unknown[0]!r} is not one of {', '.join(AUTHORING_MODES)}")
    return text


if __name__ == "__main__":
    sys.exit(main())
