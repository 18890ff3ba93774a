"""``PyramidSolver.step(state_in, state_out, control, contacts)``: state in, state out, nothing
hidden.  The solve reads its input and start from the caller's arrays, writes only ``state_out``,
and equals the Deformer's own solve."""

import meshes
import numpy as np
import pytest
import warp as wp

import pyramid_warp as pw
from pyramid_warp.solver.pyramid import PyramidSolver
from pyramid_warp.solver.state import SolverControl, SolverState


def bent_tube():
    points, counts, indices = meshes.tube(rings=16, segments=12)
    pose = points.copy()
    pose[:, 0] += 0.4 * pose[:, 1] ** 2
    return points, counts, indices, pose


def device_points(values, model):
    return wp.array(values.astype(model.numpy_dtype), dtype=model.vec3, device=model.device)


def test_step_from_the_callers_arrays_equals_the_deformers_solve():
    points, counts, indices, pose = bent_tube()
    config = meshes.pyramid_config(iterations=25, edge_strain_weight=2.0)
    d = pw.Deformer(points, counts, indices, config=config)
    expected = d.solve(pose)
    solver = PyramidSolver(d.model, d.config)
    # Deformer.solve solves a host input about its mean: the same local arrays here.
    origin = pose.mean(axis=0)
    local = d.to_solver(pose - origin)
    target = device_points(local, d.model)
    state_in, state_out = SolverState(device_points(local, d.model)), SolverState(wp.zeros_like(target))
    solver.step(state_in, state_out, SolverControl(target, d.solver.weights))
    stats = solver.collect_stats()
    np.testing.assert_array_equal(d.from_solver(state_out.points.numpy().astype(np.float64) + origin), expected)
    assert stats.iterations == 25
    np.testing.assert_array_equal(state_in.points.numpy(), local.astype(np.float32))  # read only
    # step is the one way in: no solver-owned input or output buffer to fill or read instead.
    assert not [name for name in ("target", "start", "result", "inertia_target", "solve", "launch") if hasattr(solver, name)]


def test_step_starts_from_state_in_not_from_the_input():
    points, counts, indices, pose = bent_tube()
    d = pw.Deformer(points, counts, indices, config=meshes.pyramid_config(iterations=1, solver="jacobi"))
    d.solve(pose)
    solver = PyramidSolver(d.model, d.config)
    target = device_points(pose, d.model)
    out_a, out_b = wp.zeros_like(target), wp.zeros_like(target)
    solver.step(SolverState(target), SolverState(out_a), SolverControl(target, d.solver.weights))
    solver.collect_stats()
    solver.step(SolverState(out_a), SolverState(out_b), SolverControl(target, d.solver.weights))
    solver.collect_stats()
    two = pw.Deformer(points, counts, indices, config=meshes.pyramid_config(iterations=2, solver="jacobi")).solve(pose)
    np.testing.assert_allclose(out_b.numpy(), two, atol=1e-6)  # one iteration twice = two iterations
    assert not np.allclose(out_a.numpy(), out_b.numpy())


def test_state_out_may_be_state_in_and_a_new_input_array_is_read():
    points, counts, indices, pose = bent_tube()
    d = pw.Deformer(points, counts, indices, config=meshes.pyramid_config(iterations=10))
    d.solve(pose)
    solver = PyramidSolver(d.model, d.config)
    results = []
    for scale in (1.0, 1.5):  # a fresh input array each step: its values, not a stale copy, drive it
        origin = (pose * scale).mean(axis=0)  # where Deformer.solve solves it
        target = device_points(pose * scale - origin, d.model)
        state = SolverState(device_points(pose * scale - origin, d.model))
        solver.step(state, state, SolverControl(target, d.solver.weights))
        solver.collect_stats()
        results.append(state.points.numpy().astype(np.float64) + origin)
    reference = [pw.Deformer(points, counts, indices, config=meshes.pyramid_config(iterations=10)).solve(pose * s)
                 for s in (1.0, 1.5)]
    for got, want in zip(results, reference):
        np.testing.assert_allclose(got, want, atol=1e-6)


def test_inertia_weights_need_an_inertial_prediction():
    points, counts, indices, pose = bent_tube()
    d = pw.Deformer(points, counts, indices, config=meshes.pyramid_config(iterations=5))
    d.solve(pose)
    weights = d.solver.weights
    with_inertia = type(weights)(pyramid=weights.pyramid, attract=weights.attract, stiffness=weights.stiffness,
                                 locked=weights.locked, inertia=np.full(len(weights.pyramid), 10.0), edge=None)
    solver = PyramidSolver(d.model, d.config)
    target = device_points(pose, d.model)
    with pytest.raises(ValueError, match="inertia_target"):
        solver.step(SolverState(target), SolverState(wp.zeros_like(target)), SolverControl(target, with_inertia))


@pytest.mark.cuda
def test_a_captured_graph_follows_the_input_array_of_each_step_on_cuda():
    # The loop's graph holds the addresses of the bundles' arrays: stepping toward another input
    # array must capture (or pick) the graph for that array, never replay the first one's.
    points, counts, indices, pose = bent_tube()
    config = meshes.pyramid_config(iterations=12, cuda_graph=True)
    d = pw.Deformer(points, counts, indices, config=config, device="cuda:0")
    d.solve(pose)
    solver = PyramidSolver(d.model, d.config)
    poses = [pose, pose * 1.3, pose]
    targets = [device_points(p, d.model) for p in poses]
    outputs = []
    for target in targets:
        state = SolverState(wp.clone(target))
        solver.step(state, state, SolverControl(target, d.solver.weights))
        solver.collect_stats()
        outputs.append(state.points.numpy().astype(np.float64))
    eager = pw.Deformer(points, counts, indices, config=config.replace(cuda_graph=False), device="cuda:0")
    for got, p in zip(outputs, poses):
        np.testing.assert_allclose(got, eager.solve(p), atol=1e-6)


def test_step_refuses_arrays_of_another_size_precision_or_device():
    # A captured graph reads and writes the solver's vertex count at the addresses it was captured
    # with: an array the solver cannot take is refused by name before anything is enqueued.
    points, counts, indices, pose = bent_tube()
    d = pw.Deformer(points, counts, indices, config=meshes.pyramid_config(iterations=5))
    d.solve(pose)
    target = device_points(pose, d.model)
    short = wp.zeros(len(pose) - 1, dtype=d.model.vec3)
    with pytest.raises(ValueError, match=rf"state_out.points must be a wp.array of {len(pose)} vec3f on cpu"):
        d.solver.step(SolverState(target), SolverState(short), SolverControl(target, d.solver.weights))
    doubles = wp.array(pose, dtype=wp.vec3d)
    with pytest.raises(ValueError, match="control.target .*got vec3d"):
        d.solver.step(SolverState(target), SolverState(target), SolverControl(doubles, d.solver.weights))


def test_loop_settings_on_the_same_bind_solve_as_a_new_bind_with_them():
    # The rollback fallback's deformer: plain sweeps and more iterations on the bind already made
    # (its model, hinges and height mode), with states of its own.
    points, counts, indices, pose = bent_tube()
    config = meshes.pyramid_config(iterations=10, edge_strain_weight=2.0, bending_weight=0.5, height_mode="auto")
    d = pw.Deformer(points, counts, indices, config=config)
    first = d.solve(pose)
    kept = d.result_state.points.numpy().copy()
    plain = d.with_loop_settings(solver="jacobi", iterations=30)
    assert plain.model is d.model and plain.solver is not d.solver and plain.solver.hinges is d.solver.hinges
    assert plain.config.solver == "jacobi" and plain.config.iterations == 30 and d.config.solver == "chebyshev"
    fresh = pw.Deformer(points, counts, indices, config=config.replace(solver="jacobi", iterations=30,
                                                                       height_mode=d.height_mode))
    got = plain.solve(pose)
    np.testing.assert_array_equal(got, fresh.solve(pose))
    assert plain.stats.iterations == 30 and not np.array_equal(got, first)
    np.testing.assert_array_equal(d.result_state.points.numpy(), kept)  # the first deformer's result stays
    np.testing.assert_array_equal(d.solve(pose), first)
    with pytest.raises(ValueError, match="not precision: bind a new Deformer"):
        d.with_loop_settings(iterations=5, precision="float64")


@pytest.mark.cuda
def test_a_deformer_replays_one_graph_over_its_own_states_on_cuda():
    # The deformer steps the solver with the same two states every frame: the first frame captures
    # the loop's graph, later frames replay it over those arrays' new contents, and the fallback's
    # solver on the same bind keeps graphs of its own.
    points, counts, indices, pose = bent_tube()
    config = meshes.pyramid_config(iterations=12, cuda_graph=True)
    d = pw.Deformer(points, counts, indices, config=config, device="cuda:0")
    eager = pw.Deformer(points, counts, indices, config=config.replace(cuda_graph=False), device="cuda:0")
    plain = d.with_loop_settings(solver="jacobi", iterations=36)
    for scale in (1.0, 1.3, 0.8):
        np.testing.assert_allclose(d.solve(pose * scale), eager.solve(pose * scale), atol=1e-6)
        plain.solve(pose * scale)
        assert len(d.solver._graphs) == 1 and len(plain.solver._graphs) == 1
