"""The accuracy target (``SolverConfig.accuracy``, ``--accuracy``): a frame stops once the solver's own
estimate of its distance from the converged result is below the target, checked against a float64
solve iterated to convergence on the bending elbow; and what Chebyshev buys over plain sweeps there."""

import numpy as np
import pytest
from test_remaining_estimate import elbow, rms_share

import pyramid_warp as pw

SETTINGS = {"height_mode": "scale_safe"}


def converged(rest, counts, indices, bent, attract):
    reference = pw.Deformer(rest, counts, indices, config=pw.SolverConfig(
        precision="float64", iterations=6000, tolerance=1e-10, **SETTINGS))
    out = reference.solve(bent, maps=pw.PaintedMaps(attract=attract))
    assert reference.stats.converged
    return out


@pytest.fixture(scope="module")
def hard_elbow():
    rest, counts, indices, bent, attract = elbow(110.0)
    return rest, counts, indices, bent, attract, converged(rest, counts, indices, bent, attract)


def test_accuracy_stops_earlier_on_an_easy_frame_and_meets_its_target(hard_elbow):
    rest, counts, indices, bent, attract, hard_reference = hard_elbow
    target = 1e-3
    deformer = pw.Deformer(rest, counts, indices, config=pw.SolverConfig(iterations=2000, accuracy=target, **SETTINGS))
    hard = deformer.solve(bent, maps=pw.PaintedMaps(attract=attract))
    hard_stats = deformer.stats
    _, _, _, slight, _ = elbow(5.0)
    easy = deformer.solve(slight, maps=pw.PaintedMaps(attract=attract))
    easy_stats = deformer.stats
    easy_reference = converged(rest, counts, indices, slight, attract)
    for stats in (hard_stats, easy_stats):
        assert stats.converged and stats.iterations < 2000 and stats.remaining_estimate <= target
    assert easy_stats.iterations < hard_stats.iterations
    assert rms_share(hard, hard_reference, bent) <= target
    assert rms_share(easy, easy_reference, slight) <= target
    # Without the target the same cap runs every iteration.
    capped = pw.Deformer(rest, counts, indices, config=pw.SolverConfig(iterations=hard_stats.iterations + 40, **SETTINGS))
    capped.solve(bent, maps=pw.PaintedMaps(attract=attract))
    assert capped.stats.iterations == hard_stats.iterations + 40 and not capped.stats.converged


def test_an_unreachable_target_runs_to_the_cap_and_says_so():
    rest, counts, indices, bent, attract = elbow(110.0)
    deformer = pw.Deformer(rest, counts, indices, config=pw.SolverConfig(iterations=30, accuracy=1e-4, **SETTINGS))
    deformer.solve(bent, maps=pw.PaintedMaps(attract=attract))
    assert deformer.stats.iterations == 30 and not deformer.stats.converged
    assert deformer.stats.remaining_estimate > 1e-4


def test_accuracy_is_validated():
    with pytest.raises(ValueError, match="accuracy"):
        pw.SolverConfig(accuracy=-1e-4)
    with pytest.raises(ValueError, match="accuracy"):
        pw.SolverConfig(accuracy=1.5)


def iterations_to(error_at, target: float, high: int) -> int:
    """The least iteration count whose error is at most ``target`` (the error falls with the count)."""
    low = 1
    assert error_at(high) <= target
    while high - low > max(low // 20, 1):  # to 5%
        middle = (low + high) // 2
        if error_at(middle) <= target:
            high = middle
        else:
            low = middle
    return high


def test_chebyshev_reaches_1e4_of_the_diagonal_in_four_times_fewer_iterations_than_jacobi(hard_elbow):
    rest, counts, indices, bent, attract, reference = hard_elbow

    def error_at(solver):
        def error(n):
            d = pw.Deformer(rest, counts, indices, config=pw.SolverConfig(
                solver=solver, iterations=n, precision="float64", **SETTINGS))
            return rms_share(d.solve(bent, maps=pw.PaintedMaps(attract=attract)), reference, bent)
        return error

    chebyshev = iterations_to(error_at("chebyshev"), 1e-4, 1000)
    # Jacobi is stationary: a solve restarted from its own result continues exactly, so one pass
    # in chunks finds its count without re-solving from the start.
    chunk = 50
    jacobi = pw.Deformer(rest, counts, indices, config=pw.SolverConfig(
        solver="jacobi", iterations=chunk, precision="float64", **SETTINGS))
    x, runs = bent, 0
    while rms_share(x, reference, bent) > 1e-4 and runs < 8000:
        x = jacobi_continue(jacobi, bent, x, attract)
        runs += chunk
    ratio = runs / chebyshev
    # Measured 4.4x (benchmarks/RESULTS.md "Speed and accuracy"): not the 5x the issue hoped for.
    assert 4.0 <= ratio < 6.0, (chebyshev, runs)


def jacobi_continue(deformer, target, start, attract):
    """One more chunk of a Jacobi solve toward ``target`` from ``start``."""
    import warp as wp

    from pyramid_warp.solver.state import SolverControl, SolverState

    model = deformer.model
    deformer.input_state.points.assign(deformer.to_solver(target).astype(model.numpy_dtype))
    state_in = SolverState(wp.array(deformer.to_solver(start).astype(model.numpy_dtype), dtype=model.vec3,
                                    device=deformer.device))
    weights = deformer._cached_weights(pw.PaintedMaps(attract=attract), None)
    deformer.solver.step(state_in, deformer.result_state, SolverControl(deformer.input_state.points, weights))
    deformer.solver.collect_stats()
    return deformer.from_solver(deformer.result_state.points.numpy().astype(np.float64))


def test_following_the_accuracy_advice_clears_the_warning(tmp_path):
    """A frame that runs its whole cap short of --accuracy says so and advises more iterations;
    following that once (a higher cap) stops every frame at the target, and the warning is gone."""
    from pyramid_warp import scenes
    from pyramid_warp.app.frame_loop import deform
    from pyramid_warp.app.options import DeformOptions

    scene = scenes.write_arm_scene(tmp_path / "arm.usda")

    def warnings(iterations: int) -> list[str]:
        report = deform(DeformOptions(input=scene, output=tmp_path / f"o{iterations}.usdc", frames="20:24",
                                      device="cpu", settings={"accuracy": 1e-4, "iterations": iterations}))
        return [w for row in report["per_frame"] for w in row.get("warnings", []) if "accuracy" in w]

    short = warnings(20)
    assert short and "not confirmed in 20 iterations" in short[0] and "raise iterations" in short[0]
    assert warnings(2000) == []
