"""The report's distance to the converged result (``SolveStats.remaining_estimate``): the last
residual over the share of the sweep's weight that pulls a rigid translation back
(``restoring_share``), checked against a float64 solve iterated to convergence on a bending elbow."""

import meshes
import numpy as np
import pytest

import pyramid_warp as pw
from pyramid_warp.solver.pyramid import ConstraintWeights, restoring_share


def elbow(bend_degrees=110.0):
    """A tube bent at its middle as linear blend skinning bends it, and an attraction map lower at the
    elbow (the demo arm's, ``scenes.write_arm_scene``)."""
    points, counts, indices = meshes.tube(rings=13, segments=12, length=30.0, radius=4.0)
    x = points[:, 0] - points[:, 0].min()
    share = np.clip((x - 10.5) / 9.0, 0.0, 1.0)
    share = share * share * (3.0 - 2.0 * share)
    angle = np.radians(bend_degrees) * share
    elbow_x = points[:, 0].min() + 15.0
    local = points - [elbow_x, 0.0, 0.0]
    bent = points.copy()
    bent[:, 0] = elbow_x + np.cos(angle) * local[:, 0] - np.sin(angle) * local[:, 1]
    bent[:, 1] = np.sin(angle) * local[:, 0] + np.cos(angle) * local[:, 1]
    attract = 1.0 - 0.8 * np.exp(-((x - 15.0) / 6.0) ** 2)
    return points, counts, indices, bent, attract


def rms_share(a, b, reference_points):
    return np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))) / meshes.diagonal(reference_points)


def test_restoring_share_is_the_attractions_share_of_the_weight():
    n = 4
    weights = ConstraintWeights(pyramid=np.ones(n), attract=np.array([0.1, 0.1, 0.3, 0.1]), stiffness=np.zeros(n),
                                locked=np.array([0, 0, 0, 1], dtype=bool), inertia=None, edge=None)
    sweep = weights.pyramid + weights.attract
    expected = np.sqrt(np.mean((np.array([0.1, 0.1, 0.3]) / sweep[:3]) ** 2))  # the locked vertex is not free
    assert restoring_share(weights, sweep) == pytest.approx(expected)
    weights.stiffness[:] = 1.0
    assert restoring_share(weights, sweep) == 0.0  # nothing free: no estimate


def test_the_estimate_tracks_the_distance_to_the_converged_result():
    rest, counts, indices, bent, attract = elbow()
    reference = pw.Deformer(rest, counts, indices, config=pw.SolverConfig(
        precision="float64", iterations=6000, tolerance=1e-10, height_mode="scale_safe"))
    converged = reference.solve(bent, maps=pw.PaintedMaps(attract=attract))
    assert reference.stats.converged
    for solver, iterations in (("chebyshev", 20), ("chebyshev", 80), ("jacobi", 80)):
        d = pw.Deformer(rest, counts, indices, config=pw.SolverConfig(solver=solver, iterations=iterations,
                                                                      height_mode="scale_safe"))
        out = d.solve(bent, maps=pw.PaintedMaps(attract=attract))
        true = rms_share(out, converged, bent)
        estimate = d.stats.remaining_estimate
        # The residual alone understates the distance about 300 fold here.
        assert d.stats.final_residual < 0.01 * true
        assert 0.6 * true < estimate < 2.0 * true, (solver, iterations, estimate, true)


def test_a_converged_solve_estimates_no_distance_and_unmeasured_is_nan():
    rest, counts, indices, _, _ = elbow()
    d = pw.Deformer(rest, counts, indices, config=pw.SolverConfig(iterations=20))
    d.solve(rest)
    assert d.stats.remaining_estimate < 1e-5
    off = pw.Deformer(rest, counts, indices, config=pw.SolverConfig(iterations=20, check_interval=0))
    off.solve(rest)
    assert np.isnan(off.stats.remaining_estimate)
