"""Frames per second of ``pyramid-warp farm`` on a local Ray of 1 and 2 workers, and the overhead of
chunking (the chunks and the stitch, run one after another in this process, against one ``deform``
of each shot).

    python benchmarks/bench_farm.py --shots 4 --frames 48 --chunk-frames 12
    python benchmarks/bench_farm.py --dynamics --workers 1 2 --json $OUT/farm.json

Every shot is the demo arm (``scenes.write_arm_scene``) of ``--rings`` x ``--segments`` points with its
own bend; all runs use the CPU and the same settings.  Rows:

* ``single``: one ``deform`` per shot, in this process (Warp's kernels already loaded);
* ``chunked``: the same shots as ``deform --chunk`` per chunk plus ``stitch``, in this process:
  what chunking itself costs (reading and binding once per chunk, the border frames solved twice,
  the carve and the clips);
* ``farm N``: ``run_farm`` on a local Ray of N worker CPUs started beforehand (``ray_start_s``, not in
  the frames per second), each worker importing pyramid-warp and Warp once.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

from pxr import Usd, UsdGeom

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pyramid_warp import scenes  # noqa: E402
from pyramid_warp.app.chunks import ChunkRequest  # noqa: E402
from pyramid_warp.app.frame_loop import deform  # noqa: E402
from pyramid_warp.app.options import DeformOptions  # noqa: E402
from pyramid_warp.app.stitch import stitch  # noqa: E402
from pyramid_warp.farm import FarmSpec, run_farm  # noqa: E402


def write_shots(folder: Path, count: int, frames: int, rings: int, segments: int) -> list[Path]:
    return [scenes.write_arm_scene(folder / f"shot{k}.usda", frames=frames, rings=rings, segments=segments,
                                   bend_degrees=60.0 + 50.0 * k / max(count - 1, 1)) for k in range(count)]


def run_single(shots, folder: Path, settings: dict) -> float:
    began = time.perf_counter()
    for shot in shots:
        deform(DeformOptions(input=shot, output=folder / f"{shot.stem}.usdc", device="cpu", settings=settings,
                             state_every=0))
    return time.perf_counter() - began


def run_chunked(shots, folder: Path, settings: dict, frames: int, chunk_frames: int) -> float:
    began = time.perf_counter()
    for shot in shots:
        paths = []
        for first in range(1, frames + 1, chunk_frames):
            last = min(first + chunk_frames - 1, frames)
            report = deform(DeformOptions(input=shot, output=folder, frames=f"{first}:{last}", device="cpu",
                                          settings=settings, chunk=ChunkRequest()))
            paths.append(report["output"])
        stitch(paths, folder / f"{shot.stem}.usdc")
    return time.perf_counter() - began


def run_on_ray(shots, folder: Path, settings: dict, chunk_frames: int, workers: int) -> dict:
    import ray

    began = time.perf_counter()
    ray.init(num_cpus=workers, include_dashboard=False, _node_ip_address="127.0.0.1", log_to_driver=False,
             logging_level=logging.WARNING)
    started = time.perf_counter() - began
    try:
        report = run_farm(FarmSpec(inputs=list(shots), output_dir=folder, chunk_frames=chunk_frames,
                                   deform={"device": "cpu", "settings": settings}))
    finally:
        ray.shutdown()
    return {"ray_start_s": started, "seconds": report["total_s"], "frames_solved": report["frames_solved"],
            "worker_processes": len(report["workers"]), "mode": report["shots"][0]["mode"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shots", type=int, default=4)
    parser.add_argument("--frames", type=int, default=48)
    parser.add_argument("--chunk-frames", type=int, default=12)
    parser.add_argument("--rings", type=int, default=40)
    parser.add_argument("--segments", type=int, default=32)
    parser.add_argument("--iterations", type=int, default=None, help="default: the production setting")
    parser.add_argument("--dynamics", action="store_true")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()

    settings = {"dynamics": True} if args.dynamics else {}
    if args.iterations is not None:
        settings["iterations"] = args.iterations
    root = Path(tempfile.mkdtemp(prefix="bench_farm."))
    try:
        shots = write_shots(root, args.shots, args.frames, args.rings, args.segments)
        stage = Usd.Stage.Open(str(shots[0]))
        points = len(UsdGeom.Mesh(stage.GetPrimAtPath("/Arm/Body")).GetPointsAttr().Get())
        frames = args.shots * args.frames
        for name in ("warm", "single", "chunked"):
            (root / name).mkdir()
        run_single(shots[:1], root / "warm", settings)  # Warp's kernels loaded before timing
        rows = {"single": {"seconds": run_single(shots, root / "single", settings)},
                "chunked": {"seconds": run_chunked(shots, root / "chunked", settings, args.frames, args.chunk_frames)}}
        for workers in args.workers:
            rows[f"farm {workers}"] = run_on_ray(shots, root / f"farm{workers}", settings, args.chunk_frames, workers)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    for row in rows.values():
        row["frames_per_s"] = frames / row["seconds"]
    # A shared machine's load changes every figure here: recorded beside them.
    result = {"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
              "load_average": os.getloadavg(), "python": platform.python_version(),
              "shots": args.shots, "frames_per_shot": args.frames, "chunk_frames": args.chunk_frames,
              "points": points, "settings": settings, "rows": rows,
              "chunking_overhead": rows["chunked"]["seconds"] / rows["single"]["seconds"] - 1.0}
    print(f"{args.shots} shots x {args.frames} frames, chunks of {args.chunk_frames}, {points} points, "
          f"{'dynamics' if args.dynamics else 'quasi-static'}; load average {result['load_average'][0]:.1f} on "
          f"{result['cpus']} CPUs")
    for name, row in rows.items():
        extra = f"  (Ray start {row['ray_start_s']:.1f} s, {row['worker_processes']} worker process(es))" if "ray_start_s" in row else ""
        print(f"{name:>10}: {row['seconds']:7.2f} s  {row['frames_per_s']:7.1f} frames/s{extra}")
    print(f"chunking overhead (chunked against single): {100 * result['chunking_overhead']:+.1f}%")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
