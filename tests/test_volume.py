"""The volume term's gradient (``core.volume`` wedges, summed by ``kernels.pyramid.volume_gradient``)
against central differences of the float64 enclosed volume, and the volume the sweep measures ahead
of its step against the volume of the iterate it writes."""

from devices import ON_EVERY_DEVICE
import meshes
import numpy as np
import pytest
import reference
import warp as wp

import pyramid_warp as pw
from pyramid_warp.core.model import build_model, enclosed_volume
from pyramid_warp.core.volume import volume_wedges
from pyramid_warp.kernels import loop_control as KL
from pyramid_warp.kernels import pyramid as K
from pyramid_warp.launch import launch_tiled
from pyramid_warp.solver.state import SolverControl, SolverState

MESHES = {"triangles": lambda: meshes.icosphere(2), "quads": lambda: meshes.quad_sphere(4),
          "ngons": lambda: meshes.polygon_sphere(2)}


def volume_gradient_reference(topology, points, vertices, step=1e-6):
    """d V / d x at ``vertices`` by central differences of the float64 enclosed volume (NumPy)."""
    grad = np.zeros((len(vertices), 3))
    for row, v in enumerate(vertices):
        for k in range(3):
            up, down = points.copy(), points.copy()
            up[v, k] += step
            down[v, k] -= step
            grad[row, k] = (reference.enclosed_volume(topology, up) - reference.enclosed_volume(topology, down)) / (2.0 * step)
    return grad


def measured(model, points, origin, device):
    """``volume_measures`` of ``points``: per vertex (x_i - x_origin) . g_i and |g_i|^2 (blocks of one
    thread, so that each row of its block sums is a vertex's terms)."""
    control = KL.LoopControl()
    control.stop_iteration = 1
    measures = wp.zeros((model.num_points, KL.NUM_MEASURES), dtype=wp.float64, device=device)
    launch_tiled(K.volume_measures, model.num_points, 1,
                 [0, model.volume_offsets, model.volume_corners, model.volume_weights, origin,
                  wp.array(points, dtype=wp.vec3d, device=device), wp.array([control], dtype=KL.LoopControl, device=device),
                  0, measures], device)
    return measures.numpy()


@ON_EVERY_DEVICE
@pytest.mark.parametrize("name", MESHES)
def test_the_volume_gradient_is_the_derivative_of_the_enclosed_volume(name, device):
    points, counts, indices = MESHES[name]()
    model = build_model(points, counts, indices, precision="float64", device=device)
    x = points + np.random.default_rng(3).normal(scale=0.03, size=points.shape)
    origin = 5
    m = measured(model, x, origin, device)
    sample = np.arange(0, len(points), 5)
    expected = volume_gradient_reference(model.topology, x, sample)
    np.testing.assert_allclose(m[sample, KL.MEASURE_GRAD2], np.sum(expected ** 2, axis=1), rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(m[sample, KL.MEASURE_VOLUME], np.einsum("ij,ij->i", x[sample] - x[origin], expected),
                               rtol=1e-6, atol=1e-9)
    # The terms add up to three times the volume (the gradients of a closed mesh sum to zero).
    assert m[:, KL.MEASURE_VOLUME].sum() / 3.0 == pytest.approx(reference.enclosed_volume(model.topology, x), rel=1e-12)


def test_a_quad_is_one_wedge_a_corner_and_a_triangle_keeps_its_pair():
    _, counts, indices = meshes.quad_sphere(3)
    wedges = volume_wedges(int(indices.max()) + 1, counts, indices)
    assert len(wedges.weights) == len(indices)
    np.testing.assert_allclose(wedges.weights, 0.5)
    _, counts, indices = meshes.icosphere(1)
    wedges = volume_wedges(int(indices.max()) + 1, counts, indices)
    np.testing.assert_array_equal(wedges.corners[:, [1, 3]], -1)


def test_the_sweep_measures_the_volume_of_the_iterate_it_writes_to_second_order():
    # One sweep from a perturbed rest pose: the volume it sums for the next multiplier against the
    # volume of the iterate it wrote; a tenth of the step leaves about a hundredth of the error.
    # Bending off: the test is of the volume's measure, the step that of the pyramid, attraction and
    # volume terms alone.
    points, counts, indices = meshes.quad_sphere(5)
    config = pw.SolverConfig(precision="float64", iterations=1, check_interval=0, solver="jacobi", bending_weight=0.0)
    d = pw.Deformer(points, counts, indices, config=config)
    rest, topology = d.model.rest_points, d.model.topology
    target = wp.array(rest, dtype=wp.vec3d)
    errors, changes = [], []
    for scale in (1e-2, 1e-3):
        start = rest + np.random.default_rng(2).normal(scale=scale, size=rest.shape)
        result = SolverState(wp.zeros_like(target))
        d.solver.step(SolverState(wp.array(start, dtype=wp.vec3d)), result, SolverControl(target, d.constraint_weights()))
        d.solver.collect_stats()
        ahead = d.solver._partials.numpy()[:, KL.MEASURE_VOLUME].sum() / 3.0
        written = enclosed_volume(topology, result.points.numpy())
        errors.append(abs(ahead - written))
        changes.append(abs(written - enclosed_volume(topology, start)))
    assert errors[0] < 0.05 * changes[0] and errors[1] < 0.05 * changes[1]
    assert errors[1] < 0.03 * errors[0]


def test_after_a_collision_pass_the_volume_is_measured_where_the_contacts_left_the_iterate():
    # A sphere dented by a box: pass 2 moves the sweep's iterates back out of the box, so the volume
    # the next multiplier comes from is the iterate's as the contacts left it, not the sweep's own.
    from collision_scenes import box

    from pyramid_warp.collision import CollisionPipeline, MeshCollider

    points, counts, indices = meshes.icosphere(3)
    vertices, faces = box([0.75, -2.0, -2.0], [3.0, 2.0, 2.0])
    pipeline = CollisionPipeline([MeshCollider(faces, vertices, thickness=0.01)], len(points))
    pipeline.begin_frame(None, 0.0)
    d = pw.Deformer(points, counts, indices, config=pw.SolverConfig(iterations=20, check_interval=0))
    d.solve(pipeline.resolve_input(None, points), contacts=pipeline)
    assert pipeline.frame_report()["pass2_resolved"] > 0 and d.stats.rollbacks == 0
    last = d.solver._x[d.stats.iterations % 3].numpy().astype(np.float64)
    measured_volume = d.solver._partials.numpy()[:, KL.MEASURE_VOLUME].sum() / 3.0
    assert measured_volume == pytest.approx(enclosed_volume(d.model.topology, last), rel=1e-6)
