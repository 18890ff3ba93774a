"""The safeguard's divergence test (``kernels.loop_control.finalize_check``), read on residual sequences
fed to the kernel itself, and on meshes: a transient rise is not divergence, a divergence is caught
however its residual oscillates."""

import math

import meshes
import numpy as np
import pytest
import warp as wp
from pyramid_warp.kernels import loop_control as K

import pyramid_warp as pw
from pyramid_warp import scenes
from pyramid_warp.usd.reader import load_skins
from pyramid_warp.usd.stage import open_stage, select_skin_prims

RATIO = pw.SolverConfig().divergence_ratio
FLOOR = 1e-6


def first_rollback(residual, iterations, interval=8, rho=0.95):
    """Feed ``residual(k)`` at the solver's check schedule to ``finalize_check`` (CPU); the first
    iteration it rolls back at, or None.  The sequence is what the solve would have measured
    without a rollback, so only the first decision is meaningful."""
    control = K.LoopControl()
    control.rho, control.gamma, control.checkpoint_residual = rho, 1.0, -1.0
    control.checkpoint_iteration = control.restart_iteration = control.rollbacks = 0
    control.stop_iteration, control.action = iterations, K.ACTION_NONE
    control.diagonal, control.num_free, control.input_finite = 1.0, 1.0, 1
    control.volume_lambda = control.rest_volume = 0.0
    control_array = wp.array([control], dtype=K.LoopControl, device="cpu")
    partials = wp.zeros((1, K.NUM_MEASURES), dtype=wp.float64, device="cpu")
    history = wp.zeros(iterations, dtype=wp.float64, device="cpu")
    energies = wp.zeros(iterations, dtype=wp.float64, device="cpu")
    omega = wp.ones(iterations, dtype=wp.float64, device="cpu")
    for k in sorted(set(range(0, iterations, interval)) | {iterations - 1}):
        r = residual(k)
        partials.assign(np.array([[r * r, r, 0.0, 0.0]]))
        wp.launch_tiled(K.finalize_check, dim=1, block_dim=1, device="cpu",
                        inputs=[k, partials, 0.0, RATIO, K.STALL_ITERATIONS, FLOOR, control_array, history, energies,
                                1, 2, omega, interval, 0.0, 0.0, float(np.finfo(np.float64).eps)])
        if control_array.numpy()[0]["action"] == K.ACTION_ROLLBACK:
            return k
    return None


def transient(peak, width=5.0, at=20.0):
    """A converging residual lifted ``peak`` fold for a few iterations: edge-strain constraints
    switching on (the 100k-point elbow measured up to 7.4x, back below its start within 33)."""
    return lambda k: 1e-5 * 0.99 ** k * (1.0 + (peak - 1.0) * math.exp(-0.5 * ((k - at) / width) ** 2))


def oscillating_divergence(growth, period, depth=0.9):
    """An exponential divergence whose residual swings by ``depth`` with ``period`` iterations (a
    complex pair of the accelerated sweep's eigenvalues outside Chebyshev's ellipse)."""
    return lambda k: 1e-4 * growth ** k * (1.0 + depth * math.cos(2.0 * math.pi * k / period))


@pytest.mark.parametrize("iterations", [20, 60, 300])
@pytest.mark.parametrize("at", [12.0, 18.0, 40.0])
@pytest.mark.parametrize("peak", [2.0, 7.4])
def test_a_transient_rise_is_not_divergence(iterations, at, peak):
    assert first_rollback(transient(peak, at=at), iterations) is None


@pytest.mark.parametrize("interval", [1, 3, 8])
@pytest.mark.parametrize("period", [2.0, 5.0, 12.0, 40.0])
@pytest.mark.parametrize("growth", [1.02, 1.1])
def test_an_oscillating_exponential_divergence_is_caught(growth, period, interval):
    # Its swings below the trend never reach a new low for long: it is rolled back within the
    # stall span of its best check, or at once when it jumps tenfold, before it grows a hundredfold.
    at = first_rollback(oscillating_divergence(growth, period), 300, interval)
    assert at is not None and at <= K.STALL_ITERATIONS + 2 * interval + 1, at
    assert growth ** at < 100.0


def test_a_stall_above_the_checkpoint_is_caught_and_a_fast_jump_at_once():
    # Chebyshev with rho a little too high can settle into ringing above its start (measured on an
    # icosphere: 1.3x the input's residual for 300 iterations, the result twice as far off).
    stalled = lambda k: 1e-3 * (0.8 if k == 0 else 1.0 + 0.3 * abs(math.sin(0.3 * k)))
    assert first_rollback(stalled, 300) == K.STALL_ITERATIONS
    assert first_rollback(lambda k: 1e-4 * 1.5 ** k, 300) == 8  # 25.6x by the second check
    assert first_rollback(lambda k: 1e-4 if k < 16 else math.nan, 300) == 16


def test_plain_sweeps_are_read_on_the_rise_alone_and_noise_is_not_divergence():
    # Unaccelerated sweeps of a bound mesh are stable: a long plateau is no stall, only a tenfold
    # rise is divergence; nothing under the round-off floor counts.
    plateau = lambda k: 1e-5 * (1.0 if k < 10 else 5.0)
    assert first_rollback(plateau, 300, rho=0.0) is None
    assert first_rollback(lambda k: 1e-5 * (1.0 if k < 10 else 11.0), 300, rho=0.0) == 16
    noise = lambda k: FLOOR * (0.5 if k == 0 else 0.9)
    assert first_rollback(noise, 300) is None


def solved_arm(rings=200, segments=100, frames=10, t=5.0, **settings):
    """The arm scene's skin at frame ``t``, bound with ``settings`` (scale-safe heights, as the scene
    asks) and solved once with its painted attraction; returns the deformer and the pose.  By
    default a finely tessellated elbow (20k points) at the production defaults, at the frame where
    edge strain switching on lifted the residual past the former ratio (1.5) twofold."""
    import tempfile
    from pathlib import Path

    from pyramid_warp.usd.schema import read_painted_weights

    scene = scenes.write_arm_scene(Path(tempfile.mkdtemp()) / "fine_arm.usda", frames=frames, rings=rings,
                                   segments=segments)
    stage = open_stage(scene)
    skin = load_skins(stage, select_skin_prims(stage, ["/Arm/Body"]), "cpu", 1.0)[0]
    rest, _ = skin.rest_points(None, 1.0)
    pose = skin.world_points(t).numpy()
    attract = read_painted_weights(stage.GetPrimAtPath("/Arm/Body"), len(rest), t)["attract"]
    config = pw.SolverConfig(**{"height_mode": "scale_safe", **settings})
    d = pw.Deformer(rest, skin.face_vertex_counts, skin.face_vertex_indices, config=config)
    d.solve(pose, maps=pw.PaintedMaps(attract=attract))
    return d, pose


def solve_again(d, **settings):
    """The deformer's last (quasi-static) solve, from its input with the same weights and heights,
    with other settings, in the solver's vertex order: (result, stats)."""
    import dataclasses

    from pyramid_warp.solver.pyramid import PyramidSolver
    from pyramid_warp.solver.state import SolverControl, SolverState

    settings.setdefault("rho", d.stats.rho)  # the deformer's estimate (no second probe)
    solver = PyramidSolver(d.model, dataclasses.replace(d.config, **settings))
    solver.set_scale_safe(d.solver.scale_safe)
    result = SolverState(wp.clone(d.input_state.points))
    solver.step(result, result, SolverControl(d.input_state.points, d.solver.weights))
    return result.points.numpy().astype(np.float64), solver.collect_stats()


def test_a_fine_elbow_s_transient_is_not_rolled_back_and_the_solve_settles():
    d, pose = solved_arm()
    assert d.stats.rollbacks == 0
    diagonal = meshes.diagonal(pose)
    reference, plain = solve_again(d, solver="jacobi", iterations=600)
    start = d.input_state.points.numpy().astype(np.float64)

    def off(x):
        return float(np.sqrt(np.mean(np.sum((x - reference) ** 2, axis=1)))) / diagonal

    # The case is the false alarm: the former ratio rolls this solve back, on a rise of the residual
    # that decays again without a rollback.
    rolled_back, former = solve_again(d, divergence_ratio=1.5)
    assert former.rollbacks >= 1
    long, stats = solve_again(d, iterations=200)
    r = stats.residual_history
    assert stats.rollbacks == 0 and r.max() > 1.5 * r[: int(np.argmax(r)) + 1].min()
    # Chebyshev settles toward where 600 plain sweeps go (further: its residual ends lower; the
    # plain sweeps have not arrived either, measured 3.2e-4 of the diagonal apart against 1.2e-3 for
    # the input), and its 20 iterations end nearer there than the checkpoint the former ratio kept.
    assert stats.final_residual < min(1e-6, plain.final_residual)
    assert off(long) < 0.35 * off(start), (off(long), off(start))
    short = d.result_state.points.numpy().astype(np.float64)
    assert off(short) < 0.95 * off(rolled_back), (off(short), off(rolled_back))


def test_an_oscillating_divergence_on_a_mesh_is_rolled_back_and_the_solve_recovers():
    # The demo arm, pyramid and attraction only, with rho = 0.9999: Chebyshev swings with a period of
    # about 8 iterations, then the swings grow 8% an iteration (checked every 2 iterations here).
    d, pose = solved_arm(rings=9, segments=8, frames=24, t=10.0, rho=0.9999, rho_margin=0.0, iterations=200,
                         check_interval=2, edge_strain_weight=0.0, bending_weight=0.0, volume_weight=0.0)
    diagonal = meshes.diagonal(pose)
    reference, _ = solve_again(d, solver="jacobi", iterations=600)
    unguarded, _ = solve_again(d, check_interval=0)
    assert np.abs(unguarded - reference).max() > 0.5 * diagonal  # it does diverge
    early = d.stats.residual_history[d.stats.residual_iterations < 40]  # before any rollback
    peaks = (early[1:-1] > early[:-2]) & (early[1:-1] > early[2:])
    assert d.stats.rollbacks >= 1 and np.count_nonzero(peaks) >= 3  # it swung before it was caught
    out = d.result_state.points.numpy().astype(np.float64)
    assert np.isfinite(out).all() and np.abs(out - reference).max() < 1e-3 * diagonal
