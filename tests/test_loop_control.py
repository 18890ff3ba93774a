"""The loop control's reductions (``kernels.loop_control``): the block sums the sweep and
``volume_measures`` store and the one-block finalising kernels that add them give the float64 sums
numpy gives, on the CPU (one thread a block, as the solver runs them there, and 256 cooperative
threads a block, as on CUDA) and on CUDA."""

import meshes
import numpy as np
import pytest
import warp as wp
from pyramid_warp.kernels import loop_control as K
from pyramid_warp.kernels import pyramid as KP

import pyramid_warp as pw
from pyramid_warp.launch import launch, launch_blocks, launch_tiled
from pyramid_warp.solver.state import SolverControl, SolverState

DEVICES = ["cpu", "cpu-blocks", pytest.param("cuda:0", marks=pytest.mark.cuda)]


@pytest.fixture
def device(request, monkeypatch):
    """The device to run on; ``cpu-blocks`` runs CPU blocks of REDUCTION_BLOCK_DIM threads, so that
    the kernels' per-lane strides and their tile reductions over many lanes are exercised here."""
    if request.param == "cpu-blocks":
        monkeypatch.setattr(wp.config, "enable_cpu_blocks", True)
        return "cpu"
    return request.param


def block_dim(device: str) -> int:
    return K.REDUCTION_BLOCK_DIM if wp.get_device(device).is_cuda or wp.config.enable_cpu_blocks else 1


def measures_sample(rows: int) -> np.ndarray:
    """Per-vertex measures of mixed sign and magnitude (as a sweep fills them)."""
    rng = np.random.default_rng(7)
    return rng.standard_normal((rows, K.NUM_MEASURES)) * np.exp(rng.uniform(-20.0, 5.0, size=(rows, 1)))


def control_block(**fields) -> wp.array:
    control = K.LoopControl()
    control.rho, control.gamma, control.checkpoint_residual = 0.9, 1.0, -1.0
    control.checkpoint_iteration = control.restart_iteration = control.rollbacks = 0
    control.stop_iteration, control.action = 100, K.ACTION_NONE
    control.diagonal, control.num_free, control.input_finite = 1.0, 1.0, 1
    control.volume_lambda = control.rest_volume = 0.0
    for key, value in fields.items():
        setattr(control, key, value)
    return control


@pytest.mark.parametrize("device", DEVICES, indirect=True)
@pytest.mark.parametrize("rows", [1, 13, 10_007, 100_003])
def test_the_volume_multiplier_adds_the_partial_sums_as_numpy_does(device, rows):
    values = measures_sample(rows)
    partials = wp.array(values, dtype=wp.float64, device=device)
    rest_volume = 2.5
    control = wp.array([control_block(rest_volume=rest_volume)], dtype=K.LoopControl, device=device)
    launch_tiled(K.finalize_volume, 1, block_dim(device), [3, partials, control], device)
    expected = values.sum(axis=0)
    scale = np.abs(values).sum(axis=0)
    volume3, grad2 = expected[K.MEASURE_VOLUME], expected[K.MEASURE_GRAD2]
    got = control.numpy()[0]
    assert got["volume_grad2"] == pytest.approx(grad2, rel=0, abs=1e-14 * scale[K.MEASURE_GRAD2])
    expected_lambda = (rest_volume - volume3 / 3.0) / grad2 if grad2 > 0.0 else 0.0
    assert got["volume_lambda"] == pytest.approx(expected_lambda, rel=1e-12,
                                                 abs=1e-14 * abs(rest_volume) / max(abs(grad2), 1e-300))


def volume_gradient(topology, x):
    """grad_i V of the float64 enclosed volume (1/6) sum_t w_t a . (b x c) over ``topology.triangles``
    (``reference.enclosed_volume``), in NumPy."""
    grad = np.zeros_like(x)
    a, b, c = (topology.triangles[:, m] for m in range(3))
    w = topology.triangle_weights[:, None] / 6.0
    for corner, (u, v) in ((a, (b, c)), (b, (c, a)), (c, (a, b))):
        np.add.at(grad, corner, w * np.cross(x[u], x[v]))
    return grad


@pytest.mark.parametrize("device", DEVICES, indirect=True)
def test_the_sweeps_block_sums_give_the_volume_multiplier_and_residual_numpy_gives(device):
    """One measured plain sweep (float64) over a sphere of 642 vertices, 2 full blocks and a partial
    one of 256 threads: the next sweep's volume multiplier from the sums the sweep's blocks stored,
    sum (x_i - o) . g_i + 3 g_i . (x_i' - x_i) and sum |g_i|^2 at x_0 (g the volume's gradient, o
    the origin vertex), and the check's residual, against NumPy's float64 sums of the same terms of
    x_0 and the x_1 the sweep wrote; ``volume_measures``' block sums against NumPy's at x_1."""
    points, counts, indices = meshes.icosphere(3)
    config = pw.SolverConfig(precision="float64", iterations=1, check_interval=1, solver="jacobi", bending_weight=0.0)
    d = pw.Deformer(points, counts, indices, config=config, device=device)
    solver, model = d.solver, d.model
    n = model.num_points
    assert solver.volume_weight > 0.0 and solver._block_dim == block_dim(device)
    assert n > 2 * K.REDUCTION_BLOCK_DIM and n % K.REDUCTION_BLOCK_DIM != 0
    rest = model.rest_points
    x0 = rest + np.random.default_rng(5).normal(scale=0.02, size=rest.shape)
    weights = d.constraint_weights()
    assert not weights.locked.any() and not weights.stiffness.any()
    result = SolverState(wp.zeros(n, dtype=wp.vec3d, device=device))
    solver.step(SolverState(wp.array(x0, dtype=wp.vec3d, device=device)), result,
                SolverControl(wp.array(x0, dtype=wp.vec3d, device=device), weights))
    solver.collect_stats()
    ctl = solver._control.numpy()[0]
    x1 = result.points.numpy()

    g = volume_gradient(model.topology, x0)
    origin = solver._volume_origin
    terms = np.einsum("ij,ij->i", x0 - x0[origin], g) + 3.0 * np.einsum("ij,ij->i", g, x1 - x0)
    grad2 = np.sum(g * g)
    assert ctl["volume_grad2"] == pytest.approx(grad2, rel=1e-12)
    expected_lambda = (model.rest_volume - terms.sum() / 3.0) / grad2
    assert ctl["volume_lambda"] == pytest.approx(expected_lambda, rel=1e-9)
    assert abs(expected_lambda) > 1e-6  # the pose is off its rest volume: the multiplier measures something
    # Plain, undamped: x_1 - x_0 = gamma times the un-accelerated update, whose RMS over the diagonal
    # is the residual.
    step = (x1 - x0) / config.gamma
    residual = np.sqrt(np.sum(step * step) / n) / meshes.diagonal(x0)
    assert solver._residuals.numpy()[0] == pytest.approx(residual, rel=1e-12)

    partials = wp.zeros_like(solver._partials)
    launch_blocks(KP.volume_measures, n, solver._block_dim, [],
                  [model.volume_offsets, model.volume_corners, model.volume_weights, origin, result.points,
                   solver._control, 0, partials], device)
    g1 = volume_gradient(model.topology, x1)
    sums = partials.numpy().sum(axis=0)
    assert sums[K.MEASURE_VOLUME] / 3.0 == pytest.approx(np.einsum("ij,ij->", x1 - x1[origin], g1) / 3.0, rel=1e-12)
    assert sums[K.MEASURE_GRAD2] == pytest.approx(np.sum(g1 * g1), rel=1e-12)


@pytest.mark.parametrize("device", DEVICES, indirect=True)
def test_a_check_records_the_residual_and_a_rollback_rewrites_the_schedule(device):
    rows, iterations, delay = 5_000, 40, 2
    values = np.abs(measures_sample(rows))
    partials = wp.array(values, dtype=wp.float64, device=device)
    diagonal, num_free = 3.0, float(rows)
    # A checkpoint far below this check's residual: a jump, so the check rolls back.
    control = wp.array([control_block(diagonal=diagonal, num_free=num_free, checkpoint_residual=1e-30)],
                       dtype=K.LoopControl, device=device)
    history, energies = (wp.zeros(iterations, dtype=wp.float64, device=device) for _ in range(2))
    omega = wp.ones(iterations, dtype=wp.float64, device=device)
    k = 8
    launch_tiled(K.finalize_check, 1, block_dim(device),
                 [k, partials, 0.0, 10.0, K.STALL_ITERATIONS, 1e-12, control, history, energies, 1, delay, omega,
                  8, 0.0, 0.1, 1e-16], device)
    residual = np.sqrt(values[:, K.MEASURE_RESIDUAL].sum() / num_free) / diagonal
    assert history.numpy()[k] == pytest.approx(residual, rel=1e-13)
    assert energies.numpy()[k] == pytest.approx(values[:, K.MEASURE_ENERGY].sum(), rel=1e-13)
    ctl = control.numpy()[0]
    assert ctl["action"] == K.ACTION_ROLLBACK and ctl["rollbacks"] == 1 and ctl["restart_iteration"] == k + 1
    assert ctl["rho"] == pytest.approx(0.0)  # 1 - 10 (1 - 0.9) = 0: plain sweeps from here
    # The rewritten schedule is the one the start of a solve computes from the same control block.
    expected = wp.zeros(iterations, dtype=wp.float64, device=device)
    launch(K.chebyshev_schedule, dim=iterations, device=device, inputs=[control, 1, delay, expected])
    np.testing.assert_array_equal(omega.numpy(), expected.numpy())
    assert np.all(omega.numpy() == 1.0)  # rho 0: unaccelerated


@pytest.mark.parametrize("device", DEVICES, indirect=True)
def test_the_schedule_after_a_rollback_keeps_acceleration_with_a_wider_gap(device):
    iterations, delay, k = 30, 2, 8
    partials = wp.array(np.array([[1.0, 1.0, 0.0, 0.0]]), dtype=wp.float64, device=device)
    control = wp.array([control_block(rho=0.99, checkpoint_residual=1e-3)], dtype=K.LoopControl, device=device)
    history, energies = (wp.zeros(iterations, dtype=wp.float64, device=device) for _ in range(2))
    omega = wp.ones(iterations, dtype=wp.float64, device=device)
    launch_tiled(K.finalize_check, 1, block_dim(device),
                 [k, partials, 0.0, 10.0, K.STALL_ITERATIONS, 1e-12, control, history, energies, 1, delay, omega,
                  8, 0.0, 0.1, 1e-16], device)
    ctl = control.numpy()[0]
    assert ctl["action"] == K.ACTION_ROLLBACK and ctl["rho"] == pytest.approx(0.9)
    # Chebyshev's omega (Wang 2015) restarted after the rollback: 1 up to the restart plus the delay,
    # then 2 / (2 - rho^2) and omega_{m+1} = 4 / (4 - rho^2 omega_m).
    rho, got = 0.9, omega.numpy()
    accelerated_from = k + 1 + delay
    np.testing.assert_array_equal(got[:accelerated_from], 1.0)
    expected = [2.0 / (2.0 - rho * rho)]
    while len(expected) < iterations - accelerated_from:
        expected.append(4.0 / (4.0 - rho * rho * expected[-1]))
    np.testing.assert_allclose(got[accelerated_from:], expected, rtol=1e-12)


@pytest.mark.parametrize("device", DEVICES, indirect=True)
@pytest.mark.parametrize("rows,blocks", [(1, 1), (10_007, 1), (10_007, 13), (100_003, K.MAX_REDUCTION_BLOCKS)])
def test_the_bounds_reduction_gives_numpys_box_and_flags_a_nan(device, rows, blocks):
    """The two tiled levels of the input's bounding box (bounds_partials -> finalize_bounds): the
    diagonal and largest coordinate of numpy's box, whatever the blocks; a NaN makes it infinite."""
    points = np.random.default_rng(3).normal(size=(rows, 3)) * [1e-3, 7.0, 1e4] + [5.0, -2.0, 0.5]
    for values, finite in ((points, True), (np.vstack([points, [[0.0, np.nan, 0.0]]]), False)):
        lower, upper = (wp.zeros(blocks, dtype=wp.vec3d, device=device) for _ in range(2))
        control = wp.array([control_block()], dtype=K.LoopControl, device=device)
        launch_tiled(K.bounds_partials, blocks, block_dim(device),
                     [wp.array(values, dtype=wp.vec3d, device=device), lower, upper], device)
        launch_tiled(K.finalize_bounds, 1, block_dim(device), [lower, upper, control], device)
        ctl = control.numpy()[0]
        assert ctl["input_finite"] == int(finite)
        if finite:
            lo, hi = values.min(axis=0), values.max(axis=0)
            diagonal = np.linalg.norm(hi - lo)  # a single point's box: 1, a safe normaliser
            assert ctl["diagonal"] == pytest.approx(diagonal if diagonal > 1e-300 else 1.0, rel=1e-15)
            assert ctl["coordinate_scale"] == np.abs(np.vstack([lo, hi])).max()
