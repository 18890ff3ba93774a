"""CPU and CUDA give the same answer (run on the GPU machine; skipped where no CUDA device exists)."""

import meshes
import numpy as np
import pytest
from cross_device import CASES, SOLVER_CONFIGS, cpu_result, solver_case_input

import pyramid_warp as pw

pytestmark = pytest.mark.cuda


@pytest.mark.parametrize("name", SOLVER_CONFIGS)
def test_cpu_and_cuda_agree(name):
    cpu = cpu_result(f"solver/{name}")
    gpu = CASES[f"solver/{name}"]("cuda:0")
    diagonal = meshes.diagonal(solver_case_input()[1])
    for key in ("first", "second"):
        assert np.abs(cpu[key] - gpu[key]).max() <= 1e-5 * diagonal, key
    assert int(cpu["iterations"]) == int(gpu["iterations"])


def test_graph_replay_matches_eager_launches():
    points, counts, indices = meshes.icosphere(4)
    pose = points * 1.1 + np.random.default_rng(1).normal(scale=0.01, size=points.shape)

    def solve(graph):
        d = pw.Deformer(points, counts, indices, device="cuda:0",
                        config=meshes.pyramid_config(iterations=80, cuda_graph=graph, tolerance=1e-7))
        return d.solve(pose), d

    captured, d = solve(True)
    replayed = d.solve(pose)
    eager, eager_deformer = solve(False)
    np.testing.assert_array_equal(captured, replayed)
    np.testing.assert_array_equal(captured, eager)
    assert d.stats.iterations == eager_deformer.stats.iterations


def test_rest_reproduction_and_rollback_on_cuda():
    mesh = meshes.icosphere(3)
    rest = mesh[0] + np.random.default_rng(1).normal(scale=0.02, size=mesh[0].shape)
    d = pw.Deformer(rest, mesh[1], mesh[2], device="cuda:0", config=meshes.pyramid_config(iterations=40))
    assert np.abs(d.solve(rest) - rest).max() <= 1e-6 * meshes.diagonal(rest)
    noisy = rest + np.random.default_rng(2).normal(scale=0.05, size=rest.shape)
    guarded = pw.Deformer(rest, mesh[1], mesh[2], device="cuda:0", config=meshes.pyramid_config(
        iterations=300, rho=0.99999, chebyshev_delay=0, attract_weight=0.01))
    out = guarded.solve(noisy)
    assert guarded.input_state.points.device.is_cuda and guarded.model.mvc_weights.device.is_cuda
    assert guarded.stats.rollbacks >= 1 and np.isfinite(out).all()
    assert np.abs(out - rest).max() < 0.05 * meshes.diagonal(rest)  # the safeguard kept it near rest
