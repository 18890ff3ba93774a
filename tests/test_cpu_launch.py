"""CPU launches split over threads: the ranges cover every vertex once and the result is identical,
bit for bit, to one launch, for every constraint the sweep composes."""

import meshes
import numpy as np
import pytest

import pyramid_warp as pw
from pyramid_warp.solver import launch


@pytest.mark.parametrize("n, threads, minimum", [(0, 4, 10), (5, 4, 10), (100, 4, 10), (101, 3, 10), (1000, 7, 1)])
def test_split_ranges_cover_every_vertex_once(n, threads, minimum):
    ranges = launch.split_ranges(n, threads, minimum)
    assert 1 <= len(ranges) <= threads
    covered = np.concatenate([np.arange(first, first + count) for first, count in ranges]) if n else np.zeros(0)
    np.testing.assert_array_equal(covered, np.arange(n))
    if len(ranges) > 1:
        assert min(count for _, count in ranges) >= minimum


def test_thread_count_comes_from_the_environment(monkeypatch):
    monkeypatch.setenv("PYRAMID_WARP_CPU_THREADS", "3")
    assert launch.cpu_threads() == 3
    for bad in ("0", "two"):
        monkeypatch.setenv("PYRAMID_WARP_CPU_THREADS", bad)
        with pytest.raises(ValueError, match="PYRAMID_WARP_CPU_THREADS"):
            launch.cpu_threads()


@pytest.mark.parametrize("settings", [
    {"height_mode": "scale_safe"},
    {"height_mode": "absolute", "stiffness": 0.3},
    {"edge_strain_weight": 4.0, "volume_weight": 1.0, "height_mode": "auto"},
])
def test_a_solve_split_over_threads_equals_one_launch_bit_for_bit(monkeypatch, settings):
    points, counts, indices = meshes.tube(rings=30, segments=24)
    pose = points.copy()
    pose[:, 0] += 0.3 * pose[:, 1] ** 2  # a bend, so every term works
    results = {}
    for threads in (1, 3):
        monkeypatch.setenv("PYRAMID_WARP_CPU_THREADS", str(threads))
        monkeypatch.setattr(launch, "MIN_VERTICES_PER_THREAD", 50)
        d = pw.Deformer(points, counts, indices, config=meshes.pyramid_config(iterations=30, **settings))
        results[threads] = d.solve(pose)
        assert d.stats.iterations == 30
    assert len(launch.split_ranges(len(points), 3, 50)) == 3
    np.testing.assert_array_equal(results[1], results[3])
    assert not np.allclose(results[1], pose)  # the solve moved the input: the comparison means something
