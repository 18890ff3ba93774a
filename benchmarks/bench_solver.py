"""Time per solver iteration beside a one-ring Laplacian smoothing sweep (one Delta Mush iteration),
measured side by side in one process on one device.

    python benchmarks/bench_solver.py --device cuda:0 --sizes 10000 100000 1000000

Each figure is the median over repeats of (N iterations) / N, on CUDA through a captured graph of
the N launches (what the solver does), so launch overhead is amortised the same way for both.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np
import warp as wp
from pyramid_warp.kernels import loop_control
from pyramid_warp.kernels import smoothing

import pyramid_warp as pw


def torus_grid(num_vertices: int):
    """A closed triangulated torus with about ``num_vertices`` vertices (valence 6 everywhere)."""
    n = int(np.sqrt(num_vertices))
    m = max(num_vertices // n, 3)
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, n, endpoint=False), np.linspace(0, 2 * np.pi, m, endpoint=False), indexing="ij")
    points = np.stack([(2 + np.cos(v)) * np.cos(u), (2 + np.cos(v)) * np.sin(u), np.sin(v)], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n), np.arange(m), indexing="ij")
    a = i * m + j
    b = ((i + 1) % n) * m + j
    c = ((i + 1) % n) * m + (j + 1) % m
    d = i * m + (j + 1) % m
    tris = np.stack([np.stack([a, b, c], -1), np.stack([a, c, d], -1)], 2).reshape(-1, 3)
    return points, np.full(len(tris), 3), tris.ravel()


def time_per_iteration(launch_loop, device, iterations: int, repeats: int) -> float:
    """Median seconds per iteration of ``launch_loop(iterations)`` (captured in a graph on CUDA)."""
    if device.is_cuda:
        with wp.ScopedCapture(device=device) as capture:
            launch_loop(iterations)
        run = lambda: wp.capture_launch(capture.graph)  # noqa: E731
    else:
        run = lambda: launch_loop(iterations)  # noqa: E731
    run()
    wp.synchronize_device(device)
    samples = []
    for _ in range(repeats):
        began = time.perf_counter()
        run()
        wp.synchronize_device(device)
        samples.append((time.perf_counter() - began) / iterations)
    return float(np.median(samples))


def bench_size(num_vertices: int, device, iterations: int, repeats: int) -> list[dict]:
    points, counts, indices = torus_grid(num_vertices)
    rows = []
    bind_began = time.perf_counter()
    deformers = {
        mode: pw.Deformer(points, counts, indices, device=str(device),
                          # the pyramid sweep alone (the per-vertex direct assignment), as before edge
                          # strain and volume became defaults; bench_defaults.py times those terms
                          config=pw.SolverConfig(iterations=iterations, solver="chebyshev", rho=0.99, height_mode=mode,
                                                 check_interval=0, edge_strain_weight=0.0, volume_weight=0.0))
        for mode in ("absolute", "scale_safe")
    }
    bind_s = (time.perf_counter() - bind_began) / 2
    pose = points * 1.01
    for d in deformers.values():
        d.solve(pose)  # uploads weights and input, compiles
    model = deformers["absolute"].model
    x = [wp.array(points.astype(np.float32), dtype=wp.vec3f, device=device) for _ in range(2)]

    def smooth(n):
        for k in range(n):
            wp.launch(smoothing.laplacian_sweep, dim=len(points), device=device,
                      inputs=[model.ring_offsets, model.ring_neighbors, x[k % 2], x[(k + 1) % 2]])

    smooth_s = time_per_iteration(smooth, device, iterations, repeats)
    for mode, d in deformers.items():
        solver = d.solver
        for checks in (0, 8):

            def pyramid(n, solver=solver, checks=checks):
                residuals, energies = solver._residuals, solver._energies
                for k in range(n):
                    solver._launch_iteration(k, checks > 0 and k % checks == 0, solver.config.divergence_ratio,
                                             loop_control.STALL_ITERATIONS, 0.0, solver._terms,
                                             solver._inertia, residuals, energies)

            solver._start_iteration(d.input_state.points, d.input_state.points, 0.99, 1.0, 10 * iterations, True)
            pyr_s = time_per_iteration(pyramid, device, iterations, repeats)
            rows.append(dict(vertices=len(points), height_mode=mode, check_every=checks or None,
                             pyramid_us=pyr_s * 1e6, smoothing_us=smooth_s * 1e6, ratio=pyr_s / smooth_s,
                             bind_s=bind_s))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000])
    parser.add_argument("--iterations", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", help="also write the rows to this file")
    args = parser.parse_args()
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    device = wp.get_device(args.device)
    name = device.name if device.is_cuda else platform.processor() or "cpu"
    print(f"device: {device} ({name}), warp {wp.__version__}, float32, {args.iterations} iterations x {args.repeats} repeats")
    print(f"{'vertices':>9} {'height':>10} {'checks':>6} {'pyramid us/it':>14} {'smooth us/it':>13} {'ratio':>6} {'bind s':>7}")
    rows = []
    for size in args.sizes:
        for row in bench_size(size, device, args.iterations, args.repeats):
            rows.append(row)
            print(f"{row['vertices']:>9} {row['height_mode']:>10} {str(row['check_every'] or '-'):>6} "
                  f"{row['pyramid_us']:>14.1f} {row['smoothing_us']:>13.1f} {row['ratio']:>6.2f} {row['bind_s']:>7.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(device=str(device), device_name=name, rows=rows), f, indent=2)


if __name__ == "__main__":
    main()

