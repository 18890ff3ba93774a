"""Bind-time pyramid coordinates against the independent per-vertex reference, and the degenerate
vertex policy."""

import time

import meshes
import numpy as np
import pytest
import reference

from bind_reference import host_pyramid_coordinates, reconstruct, ring_geometry

from pyramid_warp.core.bind import FreezeReason, compute_pyramid_coordinates
from pyramid_warp.core.topology import build_topology


@pytest.mark.parametrize("mesh", [meshes.icosphere(1), meshes.quad_sphere(3), meshes.mixed_cone(14)])
def test_weights_slopes_heights_match_the_reference(mesh):
    points, counts, indices = mesh
    rng = np.random.default_rng(3)
    points = points + rng.normal(scale=0.005, size=points.shape)  # irregular, still well conditioned
    topo = build_topology(len(points), counts, indices)
    coords = compute_pyramid_coordinates(topo, points, device="cpu")
    assert not coords.frozen.any()
    for v in range(len(points)):
        w, s, b = reference.bind_vertex(points, reference.ring_of(topo, v), v)
        lo, hi = topo.ring_offsets[v], topo.ring_offsets[v + 1]
        np.testing.assert_allclose(coords.weights[lo:hi], w, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(coords.slopes[lo:hi], s, rtol=1e-9, atol=1e-12)
        assert coords.heights[v] == pytest.approx(b, rel=1e-9, abs=1e-12)


@pytest.mark.parametrize("mode", ["absolute", "scale_safe"])
def test_rest_pose_is_its_own_reconstruction_in_float64(mode):
    points, counts, indices = meshes.bumpy_grid(7)
    topo = build_topology(len(points), counts, indices)
    coords = compute_pyramid_coordinates(topo, points, device="cpu")
    free = ~coords.frozen
    assert np.abs(reconstruct(topo, coords, points, mode) - points)[free].max() < 1e-13


def test_degenerate_vertices_are_frozen_with_their_reason():
    # Quad grid: four valence-2 corners.  Plus a vertex whose ring is collinear (a flat fan folded
    # onto a line) and a ring with coincident neighbours.
    points, counts, indices = meshes.bumpy_grid(5, quads=True)
    topo = build_topology(len(points), counts, indices)
    coords = compute_pyramid_coordinates(topo, points, device="cpu")
    assert sorted(coords.frozen_ids().tolist()) == [0, 4, 20, 24]
    assert all(coords.degeneracy[v] & FreezeReason.LOW_VALENCE for v in (0, 4, 20, 24))

    collinear = points.copy()
    collinear[[1, 5, 7, 11], :] = collinear[6] + np.array([[0, 0, 0.1], [0, 0, 0.2], [0, 0, -0.1], [0, 0, -0.2]])  # ring of 6 on a line
    coords = compute_pyramid_coordinates(build_topology(len(points), counts, indices), collinear, device="cpu")
    assert coords.degeneracy[6] & FreezeReason.COLLINEAR_RING

    # Neighbours folded onto each other collapse the ring: its normal goes first.
    folded = points.copy()
    folded[7] = folded[5]
    folded[11] = folded[1]
    coords = compute_pyramid_coordinates(build_topology(len(points), counts, indices), folded, device="cpu")
    assert coords.degeneracy[6] == FreezeReason.COLLINEAR_RING
    # Vertex 6 straight above neighbour 1 along its (neighbours-only) ring normal: both project to
    # one point of the plane, so the mean-value weight of that neighbour is undefined.
    normal = ring_geometry(topo, points).area_vector[6]
    coincident = points.copy()
    coincident[6] = points[1] + 0.2 * normal / np.linalg.norm(normal)
    coords = compute_pyramid_coordinates(topo, coincident, device="cpu")
    assert coords.degeneracy[6] == FreezeReason.COINCIDENT_NEIGHBOURS
    for c in (coords.weights, coords.slopes, coords.heights):
        assert np.isfinite(c).all()


def test_ill_conditioned_weights_are_frozen():
    # Noise pushes two crease vertices of the cone outside their projected rings: the mean-value
    # weights extrapolate with |w| sums of 114 and 388, which float32 cannot reproduce.
    points, counts, indices = meshes.mixed_cone(14)
    points = points + np.random.default_rng(3).normal(scale=0.02, size=points.shape)
    coords = compute_pyramid_coordinates(build_topology(len(points), counts, indices), points, device="cpu")
    assert coords.frozen_ids().tolist() == [8, 9]
    assert all(coords.degeneracy[v] == FreezeReason.ILL_CONDITIONED for v in (8, 9))


def test_straight_wedge_uses_the_exact_limit_weights():
    # A flat grid: every non-corner boundary vertex has an open wedge of exactly pi.
    points, counts, indices = meshes.bumpy_grid(5)
    points[:, 2] = 0.0
    topo = build_topology(len(points), counts, indices)
    coords = compute_pyramid_coordinates(topo, points, device="cpu")
    v = 2  # middle of the bottom edge: neighbours 3 and 1 bound the straight wedge
    ring = reference.ring_of(topo, v)
    assert coords.straight_wedge[v]
    w = dict(zip(ring.tolist(), coords.weights[topo.ring_offsets[v]:topo.ring_offsets[v + 1]]))
    assert w[1] == pytest.approx(0.5) and w[3] == pytest.approx(0.5)
    assert sum(abs(w[q]) for q in ring if q not in (1, 3)) < 1e-12
    assert np.abs(reconstruct(topo, coords, points, "scale_safe") - points).max() < 1e-14


@pytest.mark.parametrize("scale", [1e-4, 1.0, 1e5])
def test_a_straight_border_nudged_by_round_off_binds_every_vertex(scale):
    # A flat quad sheet whose points carry float32 round-off (1e-7 of an edge, in the plane): a
    # border vertex sits a hair off the line of its two border neighbours, within the straight-
    # wedge tolerance.  The limit puts it on that line; it must not be frozen for the limit's own
    # error (it was: 31 of the 80 border vertices of a 21 x 21 sheet, and the rho probe with them).
    points, counts, indices = meshes.bumpy_grid(21, quads=True)
    points[:, 2] = 0.0
    edge = np.linalg.norm(points[1] - points[0])
    rng = np.random.default_rng(1)
    for nudge in (1e-7, 1e-6):
        noisy = (points + nudge * edge * rng.standard_normal(points.shape) * [1, 1, 0]) * scale
        topo = build_topology(len(noisy), counts, indices)
        coords = compute_pyramid_coordinates(topo, noisy, device="cpu")
        assert not np.any(coords.degeneracy & FreezeReason.NOT_REPRODUCED), nudge
        valence = np.diff(topo.ring_offsets)
        assert np.count_nonzero(coords.degeneracy) == np.count_nonzero(valence < 3) == 4  # the corners
        # The border moves onto its lines by the nudge's order (its three points' noise, a few
        # sigma at most over the border): float32 round-off of the rest pose, nothing more.
        moved = np.linalg.norm(reconstruct(topo, coords, noisy, "scale_safe") - noisy, axis=1)
        assert moved.max() <= 8.0 * nudge * edge * scale


def test_the_bind_announces_and_times_its_steps():
    import pyramid_warp as pw

    points, counts, indices = meshes.tube(rings=12, segments=12)
    steps = []
    d = pw.Deformer(points, counts, indices, config=pw.SolverConfig(height_mode="auto"), on_bind_step=steps.append)
    n, faces = len(points), len(counts)
    assert steps == [f"welding coincident vertices of {n} points",
                     f"bending hinges of {faces} faces (the one-rings of {n} vertices are built beside them, "
                     "on a second thread)",
                     f"waiting for the one-rings of {n} vertices (built on a second thread beside the hinges)",
                     f"pyramid coordinates of {n} vertices on cpu",
                     f"stability probe of {n} vertices (freezes vertices whose sweep grows)",
                     "solver buffers",
                     f"rho probe of {n} vertices (Chebyshev's spectral radius: 96 sweeps, then up to 3 accelerated checks)",
                     f"height probe of {n} vertices (one solve of a bent rest pose: absolute or scale-safe heights)"]
    assert list(d.bind_seconds) == steps and all(s >= 0.0 for s in d.bind_seconds.values())
    # The steps follow one another: their times add up to the bind's.
    began = time.perf_counter()
    d = pw.Deformer(points, counts, indices, config=pw.SolverConfig(height_mode="auto"))
    assert sum(d.bind_seconds.values()) <= time.perf_counter() - began
    # The rho probe, timed apart, is the one the solves use: the first solve measures no other.
    rho = d.solver.probes._rho_cache.copy()
    d.solve(points)
    assert d.solver.probes._rho_cache == rho and d.stats.rho == next(iter(rho.values())) > 0.0


def test_the_bind_launches_every_kernel_from_its_own_thread(monkeypatch):
    # Warp's CUDA work from a second thread leaves every later graph capture failing ("unknown
    # stream"): only NumPy runs beside the bind, whatever the device.
    import threading

    import pyramid_warp as pw
    import warp as wp

    threads = set()
    launch = wp.launch

    def recorded(*args, **kwargs):
        threads.add(threading.current_thread())
        return launch(*args, **kwargs)

    monkeypatch.setattr(wp, "launch", recorded)
    points, counts, indices = meshes.tube(rings=12, segments=12)
    d = pw.Deformer(points, counts, indices, config=pw.SolverConfig(height_mode="auto"))
    assert d.solver.uses_bending and d.solver.hinges.count > 0
    assert threads == {threading.current_thread()}


def test_deform_says_what_the_set_up_is_doing(tmp_path, monkeypatch):
    import io

    from pyramid_warp import scenes
    from pyramid_warp.app import frame_loop, run_setup
    from pyramid_warp.app.options import DeformOptions
    from pyramid_warp.app.progress import Progress

    source = scenes.write_arm_scene(tmp_path / "arm.usdc", frames=2, rings=8, segments=10)
    monkeypatch.setattr(run_setup, "BIND_STEP_LINES_POINTS", 0)  # announce the steps of this small mesh too
    stream = io.StringIO()
    frame_loop.deform(DeformOptions(input=source, output=tmp_path / "out.usdc", device="cpu"),
                      Progress(stream=stream, bar=False))
    lines = stream.getvalue().splitlines()
    steps = [line for line in lines if line.startswith("binding /Arm/Body: ")]
    assert steps[0].endswith("welding coincident vertices of 82 points") and any("stability probe" in s for s in steps)
    bound = [line for line in lines if line.startswith("bound /Arm/Body (82 points) in ")]
    assert len(bound) == 1 and lines.index(bound[0]) > lines.index(steps[-1])
    # The longest step is named with its time: one of those announced.
    longest = bound[0].split("; longest step: ", 1)[1]
    assert any(longest.startswith(step.split(": ", 1)[1] + " (") for step in steps) and longest.endswith(" s)")
    assert lines.index(bound[0]) < next(i for i, line in enumerate(lines) if line.startswith("frame "))


def _kernel_cases():
    """(points, counts, indices, tolerance) for the kernel against the NumPy bind: valence 3 (the cube
    corners of a quad sphere) to 24 (a cone's apex), n-gons, open boundaries with straight borders, a
    flat sheet, a rough concave sphere, degenerate rings of every geometric kind, and a mesh far
    from the origin."""
    grid = meshes.bumpy_grid(5, quads=True)
    points = grid[0]
    collinear = points.copy()
    collinear[[1, 5, 7, 11], :] = collinear[6] + np.array([[0, 0, 0.1], [0, 0, 0.2], [0, 0, -0.1], [0, 0, -0.2]])
    sliver = points.copy()
    sliver[12] = 0.5 * (points[11] + points[13])  # zero-area triangles, a coincident projection
    sliver[18] = sliver[17]
    flat = meshes.bumpy_grid(8, quads=True)
    flat[0][:, 1] = 0.0
    rough = meshes.icosphere(2)
    rough = (rough[0] + np.random.default_rng(1).normal(0.0, 0.3, rough[0].shape),) + rough[1:]
    cube = meshes.quad_sphere(4)
    # A border vertex between two long border edges, just off their line (a straight wedge at a
    # coarse tolerance), with a fan of short edges: the limit misses it by more than its budget.
    fan = np.linspace(0.0, np.pi, 8)[1:-1]
    border = np.array([[0.0, 0.0, -0.012], [4.0, 0.0, 0.0], *[[0.1 * np.cos(a), 0.0, 0.1 * np.sin(a)] for a in fan],
                       [-4.0, 0.0, 0.0]])
    border_faces = np.array([[0, j, j + 1] for j in range(1, len(border) - 1)]).ravel()
    cases = {
        "quad sphere": cube, "cone": meshes.mixed_cone(24), "polygons": meshes.polygon_sphere(2),
        "open grid": meshes.bumpy_grid(8, quads=False), "flat sheet": flat, "rough sphere": rough,
        "collinear ring": (collinear, *grid[1:]), "sliver": (sliver, *grid[1:]),
        "far away": (cube[0] * 1e-2 + 1e5, *cube[1:]),
    }
    cases = {name: (*mesh, 1e-6) for name, mesh in cases.items()}
    cases["long border"] = (border, np.full(len(border) - 2, 3), border_faces, 1e-2)
    return cases


def test_the_bind_kernel_computes_what_the_numpy_bind_does():

    reasons, straight = set(), 0
    for name, (points, counts, indices, tolerance) in _kernel_cases().items():
        topo = build_topology(len(points), counts, indices)
        host = host_pyramid_coordinates(topo, points, tolerance)
        kernel = compute_pyramid_coordinates(topo, points, tolerance, device="cpu")
        np.testing.assert_array_equal(kernel.degeneracy, host.degeneracy, err_msg=name)
        np.testing.assert_array_equal(kernel.straight_wedge, host.straight_wedge, err_msg=name)
        for field in ("weights", "slopes", "heights", "edge_length"):
            expected = getattr(host, field)
            np.testing.assert_allclose(getattr(kernel, field), expected, rtol=0.0,
                                       atol=1e-12 * max(np.abs(expected).max(), 1e-300), err_msg=f"{name}: {field}")
        reasons |= {r for r in FreezeReason if np.any(host.degeneracy & r)}
        straight += int(host.straight_wedge.sum())
    # Every geometric reason, and the straight-wedge limit, came up.
    assert reasons >= {FreezeReason.LOW_VALENCE, FreezeReason.COLLINEAR_RING, FreezeReason.COINCIDENT_NEIGHBOURS,
                       FreezeReason.ILL_CONDITIONED, FreezeReason.NOT_REPRODUCED}, reasons
    assert straight > 0


def _frame_reference(points, topo, v, min_sine):
    """Vertex v's probe frame by a loop over its neighbours in vertex-number order."""
    ring = sorted(int(u) for u in topo.ring_neighbors[topo.ring_offsets[v]:topo.ring_offsets[v + 1]])
    edges = [(u, points[u] - points[v]) for u in ring if np.linalg.norm(points[u] - points[v]) > 0.0]
    if not edges:
        return np.eye(3)
    e1 = edges[0][1] / np.linalg.norm(edges[0][1])
    for _, edge in edges:
        away = edge - (edge @ e1) * e1
        if np.linalg.norm(away) / np.linalg.norm(edge) >= min_sine:
            e2 = away / np.linalg.norm(away)
            return np.stack([e1, e2, np.cross(e1, e2)], axis=1)
    return np.eye(3)


def test_the_probe_frames_kernel_matches_a_loop_over_the_neighbours():
    from pyramid_warp.solver.probes import FRAME_MIN_SINE, vertex_frames

    grid = meshes.bumpy_grid(5, quads=True)
    collapsed = grid[0].copy()
    collapsed[7] = collapsed[6]  # a zero-length edge: the next neighbour gives the first axis
    line = grid[0].copy()
    line[[1, 5, 7, 11]] = line[6] + np.array([[0.1, 0, 0], [0.2, 0, 0], [-0.1, 0, 0], [-0.2, 0, 0]])
    cases = [meshes.mixed_cone(24), meshes.polygon_sphere(1), (collapsed, *grid[1:]), (line, *grid[1:]),
             (np.vstack([grid[0], [[5.0, 5.0, 5.0]]]), *grid[1:])]  # the last: an unused vertex
    for points, counts, indices in cases:
        topo = build_topology(len(points), counts, indices)
        frames = vertex_frames(points, topo.ring_offsets, topo.ring_neighbors)
        expected = np.stack([_frame_reference(points, topo, v, FRAME_MIN_SINE) for v in range(len(points))])
        np.testing.assert_allclose(frames, expected, rtol=0.0, atol=1e-14)
        np.testing.assert_allclose(np.einsum("nji,njk->nik", frames, frames), np.broadcast_to(np.eye(3), frames.shape),
                                   atol=1e-14)
