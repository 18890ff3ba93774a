"""The bending constraint: hinge data, its projection against an independent float64 reference,
rest and rigid motion kept, the band between rest and the input."""

import dataclasses
from types import SimpleNamespace

from devices import ON_EVERY_DEVICE
import meshes
import numpy as np
import pytest
import reference
import warp as wp

import pyramid_warp as pw
from pyramid_warp.core.hinges import build_hinges, hinge_angle_gradients, hinge_angles
from pyramid_warp.kernels import bending as KB
from pyramid_warp.quality import bind_quality
from pyramid_warp.solver.pyramid import PyramidSolver
from pyramid_warp.solver.state import SolverControl, SolverState
from pyramid_warp.solver.sweep import vertex_hinge_weights
from test_remaining_estimate import elbow


def rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def test_hinges_of_a_closed_mesh():
    points, counts, indices = meshes.icosphere(2)
    topology = pw.Deformer(points, counts, indices).model.topology
    hinges = build_hinges(topology.face_vertex_counts, topology.face_vertex_indices, points)
    assert hinges.count == len(topology.edges)  # every edge of a closed mesh is a hinge
    # Every vertex is an edge end of valence hinges and a wing of valence more.
    np.testing.assert_array_equal(np.diff(hinges.offsets), 2 * topology.valence)
    slots = np.repeat(np.arange(len(points)), np.diff(hinges.offsets))
    np.testing.assert_array_equal(hinges.vertices[hinges.hinge, hinges.role], slots)
    np.testing.assert_array_equal(hinges.corner_slot[4 * hinges.hinge + hinges.role], np.arange(len(slots)))
    np.testing.assert_allclose(hinges.share, 1.0)  # one hinge of share 1 between two triangles
    # Convex: every hinge bends the same way, by the same small angle on a regular sphere.
    assert np.all(hinges.rest_angle > 0.05) or np.all(hinges.rest_angle < -0.05)
    np.testing.assert_allclose(np.median(hinges.sensitivity), 1.0)


def test_open_boundary_edges_are_not_hinges():
    points, counts, indices = meshes.bumpy_grid(5)
    topology = pw.Deformer(points, counts, indices).model.topology
    hinges = build_hinges(topology.face_vertex_counts, topology.face_vertex_indices, points)
    tri = topology.triangles.reshape(-1, 3)
    uses = np.unique(np.sort(np.stack([tri, np.roll(tri, -1, axis=1)], axis=2).reshape(-1, 2), axis=1),
                     axis=0, return_counts=True)[1]
    assert hinges.count == np.count_nonzero(uses == 2) == len(topology.edges) - 16  # 4 x 4 boundary edges


def test_hinges_of_a_quad_mesh_are_both_corner_pairings_of_every_edge_and_both_diagonals_of_every_quad():
    points, counts, indices = meshes.quad_sphere(4)
    topology = pw.Deformer(points, counts, indices).model.topology
    hinges = build_hinges(counts, indices, points)
    assert hinges.count == 2 * len(topology.edges) + 2 * len(counts)
    np.testing.assert_allclose(hinges.share, 0.5)
    faces = [list(f) for f in np.split(indices, np.cumsum(counts)[:-1])]
    edge_wings = {}
    for f in faces:
        for k in range(4):
            edge_wings[(f[k], f[(k + 1) % 4])] = (f[(k + 2) % 4], f[(k + 3) % 4])  # after the edge, before it
    diagonals = {frozenset((f[k], f[(k + 2) % 4])) for f in faces for k in range(2)}
    seen = set()
    for a, b, c, d in hinges.vertices.tolist():
        assert a < b
        if frozenset((a, b)) in diagonals:
            continue
        ab, ba = edge_wings[(a, b)], edge_wings[(b, a)]  # (after, before) of the face a -> b, of b -> a
        assert (c, d) in ((ab[0], ba[0]), (ab[1], ba[1]))  # the two "after" wings, the two "before" wings
        seen.add((a, b, c, d))
    assert len(seen) == 2 * len(topology.edges)


@pytest.mark.parametrize("bend", [70.0, 90.0, 110.0])
def test_the_sweep_reaches_its_fixed_point_on_a_bent_quad_elbow(bend):
    """float64, production settings: the residual falls to 1e-10 of the diagonal with no rollback, by
    Chebyshev (at 110° by plain Jacobi sweeps too, to the same point).  Whether the plain sweep contracts there
    depends on the hinge set and the pose (docs/invariance.md, "Hinges and convergence"): one hinge an
    edge with midpoint wings, or the corner pairings without the diagonals, cycle at some of these bends."""
    rest, counts, indices, bent, attract = elbow(bend)
    results = []
    for solver in ("chebyshev", "jacobi") if bend == 110.0 else ("chebyshev",):
        d = pw.Deformer(rest, counts, indices, config=pw.SolverConfig(
            precision="float64", iterations=6000, tolerance=1e-10, height_mode="scale_safe", solver=solver))
        results.append(d.solve(bent, maps=pw.PaintedMaps(attract=attract)))
        assert d.stats.converged and d.stats.rollbacks == 0, (solver, d.stats.final_residual, d.stats.rollbacks)
        assert d.stats.final_residual <= 1e-10
    assert np.abs(results[-1] - results[0]).max() <= 1e-7 * meshes.diagonal(bent)


@pytest.mark.parametrize("mesh", ["triangles", "quads"])
def test_hinge_angles_and_gradients_against_float64_references(mesh):
    rng = np.random.default_rng(4)
    points, counts, indices = meshes.icosphere(1) if mesh == "triangles" else meshes.quad_sphere(3)
    topology = pw.Deformer(points, counts, indices).model.topology
    hinges = build_hinges(topology.face_vertex_counts, topology.face_vertex_indices, points)
    pose = points + rng.normal(scale=0.05, size=points.shape)
    angles = hinge_angles(pose, hinges.vertices)
    expected = [reference.hinge_angle(*reference.hinge_points(pose, c)) for c in hinges.vertices]
    np.testing.assert_allclose(angles, expected, atol=1e-12)
    gradients = hinge_angle_gradients(pose, hinges.vertices)
    for h in range(0, hinges.count, 7):
        corners = hinges.vertices[h]
        for v in set(corners.tolist()):
            # The derivative with respect to the vertex, wherever it stands in the hinge.
            derivative = gradients[h][corners == v].sum(axis=0)
            for k in range(3):
                up, down = pose.copy(), pose.copy()
                up[v, k] += 1e-6
                down[v, k] -= 1e-6
                fd = (reference.hinge_angle(*reference.hinge_points(up, corners))
                      - reference.hinge_angle(*reference.hinge_points(down, corners))) / 2e-6
                assert abs(derivative[k] - fd) <= 1e-6 * max(1.0, abs(fd))
    if mesh == "quads":
        return
    # The angle the quality figures measure at the same hinges (their sign depends on the order
    # they list a hinge's faces in).
    q = bind_quality(pose, counts, indices)
    ours = {tuple(sorted(c[:2])): a for c, a in zip(hinges.vertices.tolist(), angles)}
    from pyramid_warp.quality import _dihedral, _unit_normals
    theirs = _dihedral(q, q.rest, _unit_normals(q.rest, q.triangles))
    for edge, angle in zip(q.hinge_edges.tolist(), theirs):
        assert abs(abs(ours[tuple(sorted(edge))]) - abs(angle)) <= 1e-12


def bending_deformer(points, counts, indices, device="cpu", **settings):
    config = meshes.pyramid_config(**{"pyramid_weight": 0.0, "attract_weight": 0.25, "bending_weight": 1.0,
                                      "iterations": 1, "solver": "jacobi", "check_interval": 0,
                                      "precision": "float64", "stability_probe": False, **settings})
    return pw.Deformer(points, counts, indices, config=config, device=device)


def step_from(d, start, target):
    """One solve from ``start`` (not the input) toward ``target``, through the solver's step()."""
    as_array = lambda p: wp.array(np.asarray(p, np.float64), dtype=wp.vec3d, device=d.device)
    out = as_array(start)
    d.solver.step(SolverState(as_array(start)), SolverState(out), SolverControl(as_array(target), d.constraint_weights()))
    d.solver.collect_stats()
    return out.numpy()


@ON_EVERY_DEVICE
@pytest.mark.parametrize("mesh", ["triangles", "quads"])
def test_one_iteration_matches_the_float64_reference(device, mesh):
    points, counts, indices = meshes.icosphere(2) if mesh == "triangles" else meshes.quad_sphere(5)
    rng = np.random.default_rng(8)
    d = bending_deformer(points, counts, indices, device=device)
    hinges = d.solver.hinges
    target = points @ rotation([0, 0, 1], 0.2).T + rng.normal(scale=0.01, size=points.shape)
    start = target + rng.normal(scale=0.03, size=points.shape)
    out = step_from(d, start, target)
    weights = d.solver.bending_weights()
    expected = reference.one_bending_iteration(start, target, 0.25, hinges.vertices, hinges.rest_angle, weights)
    assert np.abs(expected - start).max() > 1e-3  # the hinges really move the pose
    assert np.abs(out - expected).max() <= 1e-7 * meshes.diagonal(points)


def octahedron(pull):
    """A regular octahedron with its top vertex pulled up by ``pull`` (its four hinges sharpen)."""
    points = np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0], [0, 0, -1]], float)
    points[0, 2] += pull
    faces = [[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 1], [5, 2, 1], [5, 3, 2], [5, 4, 3], [5, 1, 4]]
    return points, np.full(8, 3), np.array(faces).ravel()


def test_the_angles_are_brought_into_the_band_between_rest_and_input():
    rest, counts, indices = octahedron(0.0)
    d = bending_deformer(rest, counts, indices, attract_weight=0.0, iterations=2000)
    assert not d.frozen_vertices().size
    hinges = d.solver.hinges

    def change(points):
        return hinge_angles(points, hinges.vertices) - hinges.rest_angle

    target = octahedron(0.3)[0]
    band = change(target)
    assert np.abs(band).max() > 0.1
    # Pulled further than the input: back to the input's angles (every hinge at its band's end).
    out = step_from(d, octahedron(0.8)[0], target)
    np.testing.assert_allclose(change(out), band, atol=1e-7)
    # Pulled less than the input: every angle between rest and the input's, nothing moves.
    start = octahedron(0.15)[0]
    np.testing.assert_allclose(step_from(d, start, target), start, atol=1e-15)
    # Pushed in, the other way than the input: back to rest's angles.
    np.testing.assert_allclose(change(step_from(d, octahedron(-0.3)[0], target)), 0.0, atol=1e-7)


# float64: the volume term's own fixed point is 3e-9 off rest (with or without bending).
@pytest.mark.parametrize("precision, tolerance", [("float64", 1e-8), ("float32", 2e-6)])
def test_rest_and_rigid_motion_are_kept_with_bending(precision, tolerance):
    points, counts, indices = meshes.icosphere(3)
    d = pw.Deformer(points, counts, indices, config=pw.SolverConfig(precision=precision))
    assert d.solver.uses_bending
    diagonal = meshes.diagonal(points)
    assert np.abs(d.solve(points) - points).max() <= tolerance * diagonal
    moved = points @ rotation([0.3, -1, 0.5], 2.1).T + [10.0, 3.0, -7.0]
    assert np.abs(d.solve(moved) - moved).max() <= 10 * tolerance * diagonal


@pytest.mark.cuda
def test_the_defaults_agree_between_the_cpu_and_a_replayed_cuda_graph():
    # The CPU run comes from cross_device (recorded on a CPU machine where Warp has no CPU compiler).
    from cross_device import CASES, cpu_result

    name = "bending/defaults-turned-icosphere"
    cpu, gpu = cpu_result(name), CASES[name]("cuda:0")
    tolerance = 1e-9 * meshes.diagonal(cpu["points"])
    np.testing.assert_allclose(cpu["second"], cpu["first"], atol=tolerance)
    for key in ("first", "second"):  # captured, then replayed
        np.testing.assert_allclose(gpu[key], cpu["first"], atol=tolerance)


@pytest.mark.parametrize("mesh", ["triangles", "quads"])
def test_the_bind_s_hinge_sensitivities_are_the_squared_angle_gradients_over_their_median(mesh):
    points, counts, indices = meshes.icosphere(2) if mesh == "triangles" else meshes.quad_sphere(4)
    points = points + np.random.default_rng(5).normal(scale=0.03, size=points.shape)
    hinges = build_hinges(counts, indices, points)
    gradients = hinge_angle_gradients(points, hinges.vertices)
    grad2 = np.einsum("hmk,hmk->h", gradients, gradients)
    np.testing.assert_allclose(hinges.sensitivity, grad2 / np.median(grad2), rtol=1e-12)
    np.testing.assert_allclose(hinges.rest_angle, hinge_angles(points, hinges.vertices), rtol=0, atol=1e-14)


def test_the_slot_arrays_and_per_vertex_hinge_weights_are_exact():
    points, counts, indices = meshes.mixed_cone()
    deformer = pw.Deformer(points, counts, indices, config=pw.SolverConfig(
        precision="float32", stability_probe=False, height_mode="absolute"))
    solver = deformer.solver
    rng = np.random.default_rng(3)
    # Weights over many magnitudes, so that any other order of the additions rounds differently.
    bending = rng.random(solver.hinges.count) * 10.0 ** rng.uniform(-6, 3, solver.hinges.count)
    solver.set_weights(dataclasses.replace(deformer.constraint_weights(), bending=bending))
    slot_weight = bending[solver.hinges.hinge]
    expected = slot_sums_in_order(solver.hinges.offsets, slot_weight)
    np.testing.assert_array_equal(solver._bending.vertex_weight.numpy(), expected.astype(np.float32))
    np.testing.assert_array_equal(solver._bending.slot_weight.numpy(), slot_weight.astype(np.float32))


def test_the_solvers_of_one_bind_share_one_upload_of_the_hinges():
    points, counts, indices = meshes.mixed_cone()
    deformer = pw.Deformer(points, counts, indices)  # its stability probe solved on a solver of its own
    probe = PyramidSolver(deformer.model.with_frozen(np.zeros(deformer.num_solver_points, bool), 0), deformer.config,
                          hinges=deformer.solver.hinges)
    twin = deformer.with_loop_settings(solver="jacobi")
    for solver in (probe, twin.solver):
        for name in ("offsets", "vertices", "rest_angle", "corner_slot"):
            assert getattr(solver._bending, name).ptr == getattr(deformer.solver._bending, name).ptr, name
        assert solver._slot_hinges.ptr == deformer.solver._slot_hinges.ptr
        # What a solve writes is each solver's own.
        for name in ("weight", "band_low", "band_high", "vertex_weight", "slot_weight", "moves"):
            assert getattr(solver._bending, name).ptr != getattr(deformer.solver._bending, name).ptr, name
    np.testing.assert_array_equal(deformer.solver._bending.rest_angle.numpy(),
                                  deformer.solver.hinges.rest_angle.astype(np.float32))


def slot_sums_in_order(offsets, slot_weight):
    """Per vertex, its slots' weights added one after the other (np.bincount adds in input order)."""
    owner = np.repeat(np.arange(len(offsets) - 1), np.diff(offsets))
    return np.bincount(owner, weights=slot_weight, minlength=len(offsets) - 1)


@pytest.mark.parametrize("slots", [0, 1, 7, 8, 9, 128, 1000, 9000])
def test_the_device_slot_sums_add_in_slot_order(slots):
    rng = np.random.default_rng(slots)
    count = 50
    hinge_weight = rng.random(count) * 10.0 ** rng.uniform(-8, 3, count)
    lengths = np.array([slots, 3, slots // 2 + 5])
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32)
    hinge = rng.integers(0, count, offsets[-1]).astype(np.int32)
    hinges = SimpleNamespace(offsets=offsets, hinge=hinge)
    bundle = KB.BENDING_BUNDLES[wp.float32]()
    bundle.offsets = wp.array(offsets, dtype=wp.int32, device="cpu")
    sums = vertex_hinge_weights(bundle, wp.array(hinge, dtype=wp.int32, device="cpu"), hinges, hinge_weight, "cpu")
    np.testing.assert_array_equal(sums, slot_sums_in_order(offsets, hinge_weight[hinge]))
