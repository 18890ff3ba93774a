"""Launches: CPU launches split over threads cover every vertex once and give the result of one
launch, bit for bit, for every constraint the sweep composes; generic kernels are launched through
their concrete overload, so no frame after the first pays Warp's per-launch overload inference."""

import meshes
import numpy as np
import pytest

import warp as wp

import pyramid_warp as pw
from pyramid_warp import launch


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
        d = pw.Deformer(points, counts, indices, config=meshes.pyramid_config(iterations=30, **settings), device="cpu")
        results[threads] = d.solve(pose)
        assert d.stats.iterations == 30
    assert len(launch.split_ranges(len(points), 3, 50)) == 3
    np.testing.assert_array_equal(results[1], results[3])
    assert not np.allclose(results[1], pose)  # the solve moved the input: the comparison means something


def test_a_generic_kernel_launches_the_overload_warp_would_infer():
    from pyramid_warp.kernels import frame as KF

    representative = wp.array([0, 1, 1], dtype=wp.int32)
    chosen = {}
    for vec in (wp.vec3f, wp.vec3d):
        welded = wp.array([[1, 2, 3], [4, 5, 6]], dtype=vec)
        points = wp.zeros(3, dtype=vec)
        args = [welded, representative, points]
        kernel = launch.concrete_kernel(KF.expand_welded, args)
        assert not kernel.is_generic
        assert kernel is KF.expand_welded.get_overload(KF.expand_welded.infer_argument_types(args))
        launch.launch(KF.expand_welded, dim=3, inputs=args)
        np.testing.assert_array_equal(points.numpy(), [[1, 2, 3], [4, 5, 6], [4, 5, 6]])
        chosen[vec] = kernel
    assert chosen[wp.vec3f] is not chosen[wp.vec3d]


def test_no_frame_after_the_first_infers_a_kernel_overload(tmp_path, monkeypatch):
    """Warp infers a generic kernel's overload at every launch it is not handed one (about 0.1 ms of
    Python each): a shot's frames, with collisions and dynamics substeps, must not pay it."""
    from warp._src.context import Kernel

    from pyramid_warp import scenes
    from pyramid_warp.app.frame_loop import deform
    from pyramid_warp.app.options import DeformOptions

    scene = scenes.write_belly_scene(tmp_path / "belly.usda", frames=8)
    real = Kernel.infer_argument_types
    calls = []
    monkeypatch.setattr(Kernel, "infer_argument_types", lambda self, args: calls.append(self.key) or real(self, args))
    counts = {}
    for frames in ("1:2", "1:8"):
        monkeypatch.setattr(launch, "_overloads", {})  # as in a fresh process
        calls.clear()
        deform(DeformOptions(input=scene, output=tmp_path / f"out{frames[-1]}.usdc", frames=frames, device="cpu",
                             settings={"dynamics": True, "dynamics_substeps": 2}))
        counts[frames] = list(calls)
    assert counts["1:2"], "the run inferred no overload at all: the check counts nothing"
    assert sorted(counts["1:8"]) == sorted(counts["1:2"]), set(counts["1:8"]) - set(counts["1:2"])


def test_cpu_blocks_of_many_threads_are_one_launch_whatever_the_thread_count(monkeypatch):
    """Warp's CPU blocks of many threads (``wp.config.enable_cpu_blocks``) run as cooperative fibers,
    which Warp cannot run from several threads at once (a process crashes now and then): the
    sweep's launches in blocks (``launch.launch_blocks``) are not split over CPU threads then, and
    give the one-thread result."""
    monkeypatch.setattr(wp.config, "enable_cpu_blocks", True)
    monkeypatch.setattr(launch, "MIN_VERTICES_PER_THREAD", 50)
    plain_launch, sweep_threads = wp.launch, []

    def recording(kernel, *args, **options):
        if kernel.key.startswith("pyramid_iteration"):
            sweep_threads.append(options["dim"])
        return plain_launch(kernel, *args, **options)

    monkeypatch.setattr(wp, "launch", recording)
    points, counts, indices = meshes.icosphere(3)  # closed: the volume term is on
    pose = points * [1.2, 1.0, 0.9]
    results = {}
    for threads in (1, 3):
        monkeypatch.setenv("PYRAMID_WARP_CPU_THREADS", str(threads))
        d = pw.Deformer(points, counts, indices, config=pw.SolverConfig(iterations=5, bending_weight=0.0))
        assert d.solver._block_dim == 256 and d.solver._partials.shape[0] == 3 and d.solver.volume_weight > 0.0
        results[threads] = d.solve(pose)
    assert sweep_threads and set(sweep_threads) == {3 * 256}  # every sweep one launch of all three blocks
    np.testing.assert_array_equal(results[1], results[3])
    assert not np.allclose(results[1], pose)
