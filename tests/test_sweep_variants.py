"""The sweep's specialisations: the bending term gathered in the sweep and projected separately give
the same solve, and a variant leaves out exactly the terms it is not given."""

from devices import ON_EVERY_DEVICE
import meshes
import numpy as np
import pytest
import warp as wp

import pyramid_warp as pw
from pyramid_warp import scenes
from pyramid_warp.kernels import pyramid as K
from pyramid_warp.launch import launch_vertices
from pyramid_warp.solver.pyramid import ConstraintWeights


def bent_quad_tube():
    """A closed (capped) quad tube bent at its middle: every default term is on, the volume too."""
    rest, counts, indices = scenes.tube_mesh(12, 16, 6.0, 1.0)
    return rest, counts, indices, meshes.joint_bend(rest, 0.9)


def bent_open_triangles():
    """A bumpy triangle grid with its boundary, folded about its middle (no volume: it is open)."""
    rest, counts, indices = meshes.bumpy_grid(12, quads=False, size=2.0)
    return rest, counts, indices, meshes.joint_bend(rest, 0.9)


@ON_EVERY_DEVICE
@pytest.mark.parametrize("mesh", [bent_quad_tube, bent_open_triangles])
@pytest.mark.parametrize("solver", ["jacobi", "chebyshev"])
@pytest.mark.parametrize("precision, bound", [("float64", 1e-12), ("float32", 1e-5)])
def test_hinges_gathered_in_the_sweep_solve_as_the_separate_projections(mesh, solver, precision, bound, device):
    """Bounds in the input's diagonal: float64 round-off, and float32's after 50 iterations (CUDA may
    contract the two paths' products differently)."""
    rest, counts, indices, pose = mesh()
    results, rhos = {}, {}
    for path in ("in_sweep", "separate"):
        config = pw.SolverConfig(iterations=50, solver=solver, precision=precision, hinge_gather=path)
        deformer = pw.Deformer(rest, counts, indices, config=config, device=device)
        assert deformer.solver.hinge_gather == path and deformer.solver.uses_bending
        results[path] = np.asarray(deformer.solve(pose), dtype=np.float64)
        rhos[path] = deformer.stats.rho
    assert rhos["in_sweep"] == rhos["separate"]  # the rho probes iterate the same sweep
    moved = np.abs(results["separate"] - pose).max()
    assert moved > 1e-3 * meshes.diagonal(pose)  # the solve does move the skin (bending is at work)
    assert np.abs(results["in_sweep"] - results["separate"]).max() <= bound * meshes.diagonal(pose)


@ON_EVERY_DEVICE
def test_auto_projects_the_hinges_separately_on_every_device(device):
    rest, counts, indices, _ = bent_quad_tube()
    solver = pw.Deformer(rest, counts, indices, device=device).solver
    assert solver.hinge_gather == "separate"
    # Each path allocates only what it reads: the per-slot moves are the separate path's.
    assert solver._bending.moves.shape[0] == len(solver.hinges.hinge)
    gathered = pw.Deformer(rest, counts, indices, config=pw.SolverConfig(hinge_gather="in_sweep"), device=device)
    assert gathered.solver._bending.moves.shape[0] == 1
    for path in ("in_sweep", "separate"):
        config = pw.SolverConfig(hinge_gather=path)
        assert pw.Deformer(rest, counts, indices, config=config, device=device).solver.hinge_gather == path


def test_a_setting_names_the_paths_it_accepts():
    with pytest.raises(ValueError, match="hinge_gather.*'auto', 'in_sweep', 'separate'"):
        pw.SolverConfig(hinge_gather="gather")


@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_the_pyramid_only_sweep_is_the_full_sweep_with_the_other_terms_weightless(precision):
    """One sweep of the pyramid-only variant against the variant with every term (inertia, edge
    strain, gathered bending, volume, the residual's store) given zero weights: bit for bit the same
    iterate, so specialising drops nothing but work."""
    rest, counts, indices, pose = bent_quad_tube()
    deformer = pw.Deformer(rest, counts, indices, config=pw.SolverConfig(precision=precision, hinge_gather="in_sweep"))
    solver = deformer.solver
    model = solver.model
    n = model.num_points
    solver.set_weights(ConstraintWeights(
        pyramid=np.ones(n), attract=np.full(n, 0.05), stiffness=np.zeros(n), locked=np.zeros(n, bool),
        inertia=np.zeros(n), edge=np.zeros(len(model.topology.ring_neighbors)),
        bending=np.zeros(solver.hinges.count)))
    target = wp.array(pose.astype(model.numpy_dtype), dtype=model.vec3)
    solver._terms.target = solver._inertia.target = target
    solver._start_iteration(target, target, 0.0, 1.0, 1, False)
    start = wp.array((pose + 0.01 * np.sin(7.0 * pose)).astype(model.numpy_dtype), dtype=model.vec3)
    residuals = wp.zeros(n, dtype=wp.vec3d)
    results = []
    for variant, volume_weight in ((K.SweepVariant(), 0.0),
                                   (K.SweepVariant(inertia=True, edges=True, bending="in_sweep", volume=True,
                                                   residual=True), 0.0)):
        out = wp.zeros_like(start)
        launch_vertices(K.sweep_kernel(variant), n, [0],
                        [solver._coords, solver._terms, solver._inertia, solver._edges, solver._bending,
                         wp.float64(volume_weight), solver._volume_origin, solver._omega, start, start, out,
                         solver._control, 1, solver._measures, residuals], "cpu")
        results.append((out.numpy(), solver._measures.numpy()[:, [K.MEASURE_RESIDUAL, K.MEASURE_ENERGY]].copy()))
    moved = np.abs(results[0][0] - start.numpy()).max()
    assert moved > 1e-4 * meshes.diagonal(pose)
    np.testing.assert_array_equal(results[0][0], results[1][0])
    np.testing.assert_array_equal(results[0][1], results[1][1])  # the residual and energy measures
