"""CPU and CUDA give the same answer (run on the GPU machine; skipped where no CUDA device exists)."""

import numpy as np
import pytest
import warp as wp

import meshes
import pyramid_warp as pw

pytestmark = pytest.mark.cuda


def solve_on(device, mesh, pose, **config):
    points, counts, indices = mesh
    d = pw.Deformer(points, counts, indices, device=device, config=pw.SolverConfig(**config))
    return d.solve(pose), d


@pytest.mark.parametrize("config", [
    dict(iterations=60, solver="chebyshev", rho=0.95, height_mode="scale_safe"),
    dict(iterations=60, solver="jacobi", height_mode="absolute", stiffness=0.3),
    dict(iterations=40, solver="chebyshev", rho=0.95, edge_strain_weight=2.0),
    dict(iterations=40, volume_weight=1.0, rho=0.95),
    dict(iterations=30, dynamics=True, time_step=1.0 / 24.0, rho=0.95),
], ids=["chebyshev-scale-safe", "jacobi-absolute-stiffness", "edge-strain", "volume", "dynamics"])
def test_cpu_and_cuda_agree(config):
    mesh = meshes.quad_sphere(8)
    pose = mesh[0] * np.array([1.2, 0.9, 1.0]) + np.random.default_rng(0).normal(scale=0.02, size=mesh[0].shape)
    cpu, _ = solve_on("cpu", mesh, pose, **config)
    gpu, d = solve_on("cuda:0", mesh, pose, **config)
    assert np.abs(cpu - gpu).max() <= 1e-5 * meshes.diagonal(pose)


def test_graph_replay_matches_eager_launches():
    mesh = meshes.icosphere(4)
    pose = mesh[0] * 1.1 + np.random.default_rng(1).normal(scale=0.01, size=mesh[0].shape)
    graph, d = solve_on("cuda:0", mesh, pose, iterations=80, cuda_graph=True, tolerance=1e-7)
    again = d.solve(pose)  # replays the captured graph
    eager, eager_deformer = solve_on("cuda:0", mesh, pose, iterations=80, cuda_graph=False, tolerance=1e-7)
    np.testing.assert_array_equal(graph, again)
    np.testing.assert_array_equal(graph, eager)
    assert d.stats.iterations == eager_deformer.stats.iterations


def test_rest_reproduction_and_rollback_on_cuda():
    mesh = meshes.icosphere(3)
    rest = mesh[0] + np.random.default_rng(1).normal(scale=0.02, size=mesh[0].shape)
    d = pw.Deformer(rest, mesh[1], mesh[2], device="cuda:0", config=pw.SolverConfig(iterations=40))
    assert np.abs(d.solve(rest) - rest).max() <= 1e-6 * meshes.diagonal(rest)
    noisy = rest + np.random.default_rng(2).normal(scale=0.05, size=rest.shape)
    guarded = pw.Deformer(rest, mesh[1], mesh[2], device="cuda:0", config=pw.SolverConfig(
        iterations=300, rho=0.99999, chebyshev_delay=0, attract_weight=0.01))
    out = guarded.solve(noisy)
    assert guarded.stats.rollbacks >= 1 and np.isfinite(out).all()
    assert wp.get_device("cuda:0").is_cuda
