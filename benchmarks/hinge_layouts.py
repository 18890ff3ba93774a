"""Where the bending's time goes and what a layout of its moves would buy: a probe, not product code.

    python benchmarks/hinge_layouts.py DEVICE [POINTS ...]      # e.g. cuda:0 100000 1000000

On ``profile_solve.py``'s tube with graded caps (its real hinges, the bands of a real solve), times standalone:
  product: kernels.bending.hinge_projections (scattered slot writes) + the sweep-side slot sum;
  coalesced: the same projection writing moves at 4 h + m, the slot sum gathering through an index;
  role-major: writes at m H + h (four coalesced streams), gathered likewise;
  half: the product's layout with vec3h moves (not bit-identical; bytes halved);
  math only: the projection with its sum written once per hinge (no slot traffic).
Checks on each device that coalesced and role-major sums equal the product's bit for bit."""
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a source checkout
from profile_solve import bent_tube  # noqa: E402
import pyramid_warp as pw  # noqa: E402
from pyramid_warp.kernels import bending as KB  # noqa: E402

Bundle = KB.BENDING_BUNDLES[wp.float32]


@wp.kernel
def proj_coalesced(bending: Bundle, x: wp.array(dtype=wp.vec3), moves: wp.array(dtype=wp.vec3)):
    h = wp.tid()
    ga, gb, gc, gd, step = KB.hinge_projection(bending, x, h)
    moves[4 * h] = ga * step
    moves[4 * h + 1] = gb * step
    moves[4 * h + 2] = gc * step
    moves[4 * h + 3] = gd * step


@wp.kernel
def proj_role_major(bending: Bundle, x: wp.array(dtype=wp.vec3), count: int, moves: wp.array(dtype=wp.vec3)):
    h = wp.tid()
    ga, gb, gc, gd, step = KB.hinge_projection(bending, x, h)
    moves[h] = ga * step
    moves[count + h] = gb * step
    moves[2 * count + h] = gc * step
    moves[3 * count + h] = gd * step


@wp.kernel
def proj_half(bending: Bundle, x: wp.array(dtype=wp.vec3), moves: wp.array(dtype=wp.vec3h)):
    h = wp.tid()
    ga, gb, gc, gd, step = KB.hinge_projection(bending, x, h)
    moves[bending.corner_slot[4 * h]] = wp.vec3h(ga * step)
    moves[bending.corner_slot[4 * h + 1]] = wp.vec3h(gb * step)
    moves[bending.corner_slot[4 * h + 2]] = wp.vec3h(gc * step)
    moves[bending.corner_slot[4 * h + 3]] = wp.vec3h(gd * step)


@wp.kernel
def proj_math_only(bending: Bundle, x: wp.array(dtype=wp.vec3), out: wp.array(dtype=wp.vec3)):
    h = wp.tid()
    ga, gb, gc, gd, step = KB.hinge_projection(bending, x, h)
    out[h] = (ga + gb + gc + gd) * step


@wp.kernel
def sum_slots(offsets: wp.array(dtype=wp.int32), moves: wp.array(dtype=wp.vec3), out: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    total = wp.vec3(0.0)
    for s in range(offsets[i], offsets[i + 1]):
        total += moves[s]
    out[i] = total


@wp.kernel
def sum_gathered(offsets: wp.array(dtype=wp.int32), where: wp.array(dtype=wp.int32), moves: wp.array(dtype=wp.vec3),
                 out: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    total = wp.vec3(0.0)
    for s in range(offsets[i], offsets[i + 1]):
        total += moves[where[s]]
    out[i] = total


@wp.kernel
def sum_half(offsets: wp.array(dtype=wp.int32), moves: wp.array(dtype=wp.vec3h), out: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    total = wp.vec3(0.0)
    for s in range(offsets[i], offsets[i + 1]):
        total += wp.vec3(moves[s])
    out[i] = total


def timed(kernel, dim, inputs, device, repeats=30):
    wp.launch(kernel, dim=dim, inputs=inputs, device=device)
    wp.synchronize_device(device)
    if wp.get_device(device).is_cuda:
        stream = wp.get_stream(device)
        start, stop = wp.Event(device, enable_timing=True), wp.Event(device, enable_timing=True)
        best = 1e30
        for _ in range(5):
            stream.record_event(start)
            for _ in range(repeats):
                wp.launch(kernel, dim=dim, inputs=inputs, device=device)
            stream.record_event(stop)
            wp.synchronize_device(device)
            best = min(best, wp.get_event_elapsed_time(start, stop) * 1e3 / repeats)
        return best
    best = 1e30
    for _ in range(3):
        t = time.perf_counter()
        wp.launch(kernel, dim=dim, inputs=inputs, device=device)
        best = min(best, time.perf_counter() - t)
    return best * 1e6


def main():
    device = sys.argv[1] if len(sys.argv) > 1 else "cuda:0"
    sizes = [int(s) for s in sys.argv[2:]] or [100000, 1000000]
    for points in sizes:
        rest, counts, indices, pose = bent_tube(points, 60.0, 200, "graded")
        d = pw.Deformer(rest, counts, indices, device=device)
        d.solve(pose)  # real bands and an iterate near a real solve
        h = d.solver.hinges
        n, count, slots = d.num_solver_points, h.count, len(h.hinge)
        b = d.solver._bending
        with wp.ScopedDevice(device):
            x = wp.array(d.to_solver(d.solve(pose)).astype(np.float32), dtype=wp.vec3)
            offsets = b.offsets
            out0, out1, out2, out3 = (wp.zeros(n, dtype=wp.vec3) for _ in range(4))
            coalesced = wp.zeros(4 * count, dtype=wp.vec3)
            role_major = wp.zeros(4 * count, dtype=wp.vec3)
            half = wp.zeros(slots, dtype=wp.vec3h)
            math_out = wp.zeros(count, dtype=wp.vec3)
            where4 = wp.array((4 * h.hinge + h.role).astype(np.int32), dtype=wp.int32)
            where_r = wp.array((h.role.astype(np.int64) * count + h.hinge).astype(np.int32), dtype=wp.int32)
            rows = {}
            rows["product: hinge_projections"] = timed(KB.hinge_projections, count, [0, b, x], device)
            rows["product: slot sum"] = timed(sum_slots, n, [offsets, b.moves, out0], device)
            rows["coalesced: projections"] = timed(proj_coalesced, count, [b, x, coalesced], device)
            rows["coalesced: gathered sum"] = timed(sum_gathered, n, [offsets, where4, coalesced, out1], device)
            rows["role-major: projections"] = timed(proj_role_major, count, [b, x, count, role_major], device)
            rows["role-major: gathered sum"] = timed(sum_gathered, n, [offsets, where_r, role_major, out2], device)
            rows["half: projections"] = timed(proj_half, count, [b, x, half], device)
            rows["half: slot sum"] = timed(sum_half, n, [offsets, half, out3], device)
            rows["math only"] = timed(proj_math_only, count, [b, x, math_out], device)
            a0, a1, a2, a3 = out0.numpy(), out1.numpy(), out2.numpy(), out3.numpy()
        active = float(np.mean(np.any(b.moves.numpy() != 0, axis=1)))
        print(f"## {n} vertices, {count} hinges ({active:.2f} of slots moving), {slots} slots, {device}")
        print(f"coalesced == product bitwise: {np.array_equal(a0, a1)}; role-major: {np.array_equal(a0, a2)}; "
              f"half max rel diff {np.abs(a3 - a0).max() / max(np.abs(a0).max(), 1e-30):.2e}")
        for k, v in rows.items():
            print(f"| {k} | {v:9.2f} us |")
        for name in ("product", "coalesced", "role-major", "half"):
            keys = [k for k in rows if k.startswith(name)]
            print(f"| {name} total | {sum(rows[k] for k in keys):9.2f} us |")


if __name__ == "__main__":
    main()
