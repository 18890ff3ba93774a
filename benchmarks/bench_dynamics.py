"""Per-frame cost of dynamics against the quasi-static solve on the same scene and device.

    python benchmarks/bench_dynamics.py --device cpu --sizes 2000 20000
    python benchmarks/bench_dynamics.py --device cuda:0 --sizes 10000 100000 1000000 --json $OUT/dyn.json

The scene is a torus (valence 6) whose input sways and breathes; each row is the median wall time of
one frame on the device path of the frame loop (the pose already on the device, ``Deformer.solve(...,
out=...)`` enqueues the frame and reading ``stats`` waits for it: the frame's kernels and its one
wait) over ``--frames`` frames after a warm-up (the three deformers' frames interleaved), for the
quasi-static solve and for dynamics with 1 and ``--substeps`` substeps (every substep is a full solve
of ``--iterations`` iterations, enqueued back to back, so dynamics costs about substeps x the
quasi-static solve plus its per-step prediction, state and report kernels).  All use the same
iteration count and solver (the production defaults otherwise).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import pyramid_warp as pw  # noqa: E402
from bench_solver import torus_grid  # noqa: E402


def poses(points: np.ndarray, frames: int):
    for f in range(frames):
        s = 0.1 * np.sin(0.4 * f)
        yield points * [1.0 + s, 1.0, 1.0 - 0.5 * s] + [0.3 * np.sin(0.25 * f), 0.0, 0.0]


def time_frames(deformers: dict, points: np.ndarray, frames: int, warmup: int, device: str) -> dict[str, float]:
    """Median seconds per frame of each deformer (the pose on the device, the result left there, one
    wait), their frames interleaved so that a busy machine slows them alike."""
    inputs = [wp.array(pose.astype(np.float32), dtype=wp.vec3f, device=device) for pose in poses(points, warmup + frames)]
    outputs = {name: wp.zeros(len(points), dtype=d.model.vec3, device=device) for name, d in deformers.items()}
    samples = {name: [] for name in deformers}
    for k, pose in enumerate(inputs):
        for name, deformer in deformers.items():
            began = time.perf_counter()
            deformer.solve(pose, out=outputs[name])
            deformer.stats  # noqa: B018 - waits for the frame
            if k >= warmup:
                samples[name].append(time.perf_counter() - began)
    return {name: float(np.median(values)) for name, values in samples.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--sizes", type=int, nargs="+", default=[2000, 20000])
    parser.add_argument("--iterations", type=int, default=20)
    parser.add_argument("--substeps", type=int, default=4)
    parser.add_argument("--frames", type=int, default=12)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    wp.config.log_level = wp.LOG_WARNING
    device = wp.get_device(args.device)
    where = device.name if device.is_cuda else f"{platform.processor() or platform.machine()} CPU"
    rows = []
    print(f"device {args.device} ({where}), {args.iterations} iterations, median ms per frame")
    print(f"{'vertices':>9} {'quasi-static':>12} {'dynamics':>9} {f'x{args.substeps} substeps':>12} {'ratio':>6}")
    for size in args.sizes:
        points, counts, indices = torus_grid(size)
        row = {"vertices": len(points), "device": args.device, "card": where, "iterations": args.iterations}
        variants = {"quasi_static": {}, "dynamics": {"dynamics": True, "time_step": 1.0 / 24.0},
                    "dynamics_substeps": {"dynamics": True, "time_step": 1.0 / 24.0, "dynamics_substeps": args.substeps}}
        deformers = {name: pw.Deformer(points, counts, indices, device=args.device,
                                       config=pw.SolverConfig(iterations=args.iterations, **settings))
                     for name, settings in variants.items()}
        for name, seconds in time_frames(deformers, points, args.frames, args.warmup, args.device).items():
            row[f"{name}_ms"] = 1e3 * seconds
        row["substeps"] = args.substeps
        rows.append(row)
        print(f"{row['vertices']:9d} {row['quasi_static_ms']:12.2f} {row['dynamics_ms']:9.2f} "
              f"{row['dynamics_substeps_ms']:12.2f} {row['dynamics_ms'] / row['quasi_static_ms']:6.2f}", flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
