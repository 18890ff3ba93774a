"""Collision cost per frame: a 100k-vertex skin against a 100k-triangle collider.

A 317 x 317 quad sheet (100,489 vertices) is pushed by a UV sphere of about 100k triangles that
descends into it; both collision passes run with the Deformer (pass 2 after each of its iterations).
The sphere is given as a rigid collider moved by its transform (``--collider transform``: its BVH
is built once in its own frame and every step is tested there), as one moved by its points
(``points``: uploaded and BVHs refitted per substep; they only translate, which is detected, so a
step's start is carried with them), or as one whose points also breathe by 1 % a frame
(``deforming``: vertex-triangle continuous collision, additive CCD).  The default, ``all``, runs the
three one after the other in one process.
Prints the device and, per frame (median over the measured frames): begin_frame (pose evaluation,
upload, BVH refits, convexity), pass 1, pass 2 (the solve with contacts minus the same solve without), the
solver alone, the collision share of the frame and the BVH queries of both passes, and pass 2 alone
(``iterations`` resolve_iterate calls on the frame's output, outside the solver).

    python benchmarks/bench_collision.py [--device cuda:0] [--frames 6] [--iterations 20] [--substeps 4]
                                         [--collider all|transform|points|deforming]

Host overhead: ``--grid 32`` (1,024 vertices) against the same collider makes the per-vertex work
small, so what remains of begin_frame and pass 1 is mostly per-collider and per-launch cost.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import trimesh
import warp as wp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import pyramid_warp as pw  # noqa: E402
from pyramid_warp import scenes  # noqa: E402
from pyramid_warp.collision import CollisionPipeline, MeshCollider  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default=None, help="Warp device (default: cuda:0 if present, else cpu)")
    parser.add_argument("--frames", type=int, default=6, help="measured frames (after 2 warm-up frames)")
    parser.add_argument("--iterations", type=int, default=20)
    parser.add_argument("--substeps", type=int, default=4)
    parser.add_argument("--grid", type=int, default=317, help="sheet resolution (317 -> 100,489 vertices)")
    parser.add_argument("--sphere", type=int, default=158, help="UV sphere count (158 -> 98,592 triangles)")
    parser.add_argument("--collider", choices=["all", "transform", "points", "deforming"], default="all",
                        help="how the sphere moves: by its transform (rigid), by its points (translating), by "
                             "breathing points, or all three runs")
    args = parser.parse_args()

    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    device = args.device or ("cuda:0" if wp.is_cuda_available() else "cpu")
    points, counts, indices = scenes.grid_sheet(args.grid - 1, 2.0, plane="xy")
    ball = trimesh.creation.uv_sphere(radius=0.5, count=[args.sphere, args.sphere])
    vertices, faces = np.asarray(ball.vertices), np.asarray(ball.faces)
    frames = args.frames + 2
    # descends 0.06 per frame, from touching the sheet to 0.06 * frames deep
    center = lambda t: np.array([0.013, -0.021, 0.5 - 0.06 * t])  # noqa: E731
    print(f"device: {wp.get_device(device)} ({wp.get_device(device).name})")
    print(f"skin: {len(points)} vertices; collider: {len(faces)} triangles; "
          f"{args.iterations} iterations, {args.substeps} substeps")
    kinds = ["transform", "points", "deforming"] if args.collider == "all" else [args.collider]
    medians = {}
    for kind in kinds:
        if kind == "transform":
            def transform(t):
                m = np.eye(4)
                m[3, :3] = center(t)
                return m
            collider = MeshCollider(faces, vertices, transform=transform, thickness=0.005, name="/Bench/Ball")
        elif kind == "points":
            collider = MeshCollider(faces, lambda t: vertices + center(t), thickness=0.005, name="/Bench/Ball")
        else:
            collider = MeshCollider(faces, lambda t: vertices * (1.0 + 0.01 * (t % 2)) + center(t), thickness=0.005,
                                    name="/Bench/Ball")
        print(f"collider moved by its {kind}:")
        medians[kind] = run(args, device, points, counts, indices, collider, frames)
    for kind, m in medians.items():
        print(f"{kind:>10}: begin_frame {m[0]:.2f} ms, pass 1 {m[1]:.2f} ms, pass 2 {m[2]:.2f} ms, "
              f"pass 1 + pass 2 {m[1] + m[2]:.2f} ms")


def run(args, device, points, counts, indices, collider, frames) -> list:
    """Runs the frames against one collider; prints per frame and the medians, returns the medians."""
    config = pw.SolverConfig(iterations=args.iterations)
    with_contacts = pw.Deformer(points, counts, indices, config=config, device=device)
    without = pw.Deformer(points, counts, indices, config=config, device=device)
    pipeline = CollisionPipeline([collider], len(points), device=device, substeps=args.substeps)

    def clock(fn):
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        result = fn()
        wp.synchronize_device(device)
        return result, (time.perf_counter() - t0) * 1e3

    rows = []
    previous = None
    for f in range(frames):
        _, begin_ms = clock(lambda: pipeline.begin_frame(None if f == 0 else f - 1, f))
        resolved, pass1_ms = clock(lambda: pipeline.resolve_input(previous, points))
        frozen_input = wp.clone(resolved)
        out, solve_ms = clock(lambda: with_contacts.solve(resolved, contacts=pipeline))
        _, plain_ms = clock(lambda: without.solve(frozen_input))
        report = pipeline.frame_report()
        out_wp = wp.array(out, dtype=wp.vec3, device=device)
        scratch = wp.clone(out_wp)
        _, pass2_alone_ms = clock(lambda: [pipeline.resolve_iterate(out_wp, scratch) for _ in range(args.iterations)])
        previous = out
        if f >= 2:
            pass2_ms = max(solve_ms - plain_ms, 0.0)
            collision_ms = begin_ms + pass1_ms + pass2_ms
            rows.append((begin_ms, pass1_ms, pass2_ms, plain_ms, collision_ms, collision_ms / (collision_ms + plain_ms),
                         report["candidates"], report["pass1_resolved"], report["pass2_resolved"], report["queries"],
                         pass2_alone_ms))
            print(f"frame {f}: begin {begin_ms:8.2f} ms  pass1 {pass1_ms:8.2f} ms  pass2 {pass2_ms:8.2f} ms  "
                  f"solver {plain_ms:8.2f} ms  pass2 alone {pass2_alone_ms:8.2f} ms  share {100 * rows[-1][5]:5.1f} %  "
                  f"candidates {report['candidates']}  resolved {report['pass1_resolved']}/{report['pass2_resolved']}  "
                  f"BVH queries {report['queries']}")
    median = [statistics.median(col) for col in zip(*rows)]
    print(f"median per frame: begin_frame {median[0]:.2f} ms, pass 1 {median[1]:.2f} ms, pass 2 {median[2]:.2f} ms, "
          f"solver alone {median[3]:.2f} ms, pass 2 alone {median[10]:.2f} ms; collisions {median[4]:.2f} ms = {100 * median[5]:.1f} % of the frame; "
          f"both passes / solver iterations = {(median[1] + median[2]) / median[3]:.2f}")
    return median


if __name__ == "__main__":
    main()
