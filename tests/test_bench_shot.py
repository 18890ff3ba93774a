"""The production-shot benchmark (benchmarks/bench_shot.py) on its tiny configuration: the table and
the JSON hold every figure, the output passes the checks, and the penetration check finds the
collider's intrusion into the unsolved input (so that its zero on the output means something)."""

import json
import math
import sys
from pathlib import Path

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import bench_shot  # noqa: E402

COLUMNS = ("preset", "device", "points", "frames", "iterations", "frames/s (loop, with USD writing)",
           "frames/s (with set-up)", "read / solve / write ms/frame (run)",
           "skin / solve / collide / output / quality / copies ms/frame (kernels)", "set-up s", "peak GPU MB",
           "peak RSS MB (writer)", "contacts/frame", "penetrations (max depth)", "validated")


def test_the_tiny_shot_runs_validated_and_without_penetrations(tmp_path, capsys):
    figures = tmp_path / "shot.json"
    assert bench_shot.main(["--points", "1500", "--frames", "5", "--presets", "production", "--split-frames", "2",
                            "--in-process", "--folder", str(tmp_path / "work"), "--keep", "--json", str(figures)]) == 0
    header, rule, row = capsys.readouterr().out.strip().splitlines()[:3]
    assert [cell.strip() for cell in header.strip("|").split("|")] == list(COLUMNS)
    cells = [cell.strip() for cell in row.strip("|").split("|")]
    assert len(cells) == len(COLUMNS) and cells[0] == "production" and cells[-1] == "yes"

    (result,) = json.loads(figures.read_text())["rows"]
    assert result["frames"] == 5 and result["points"] >= 1500
    for name in ("fps", "fps_with_setup", "setup_s", "read_ms_per_frame", "solve_ms_per_frame", "write_ms_per_frame",
                 "peak_rss_mb"):
        assert math.isfinite(result[name]) and result[name] > 0.0, name
    assert result["peak_gpu_mb"] is None  # the CPU: n/a
    assert result["validated"] and result["validation_errors"] == [] and result["non_finite_samples"] == []
    assert result["penetrations"] == 0 and result["max_penetration_depth"] == 0.0
    assert result["contacts_resolved_per_frame"] > 0  # the collider did press on the skin
    split = result["kernel_split"]["ms_per_frame"]
    assert split["solve"] > 0.0 and split["collide"] > 0.0 and split["skin"] > 0.0

    # The unsolved input (rest points, which UsdSkel barely turns near the shoulder) has the pusher
    # inside the skin on the frames it presses: the same check counts those vertices.
    source = tmp_path / "work" / "shot.usdc"
    inside = bench_shot.penetrations(source, [2.0, 3.0])
    assert inside["count"] > 0 and inside["max_depth"] > 0.5 * bench_shot.PRESS_DEPTH * bench_shot.PUSHER_RADIUS


def test_convex_depth_is_the_distance_behind_the_nearest_face():
    box = trimesh.creation.box(extents=(2.0, 4.0, 6.0))  # outward-wound, centred on the origin
    points = np.array([[0.0, 0.0, 0.0], [0.5, 1.9, 0.0], [1.5, 0.0, 0.0], [0.0, 0.0, -2.75]])
    depths = bench_shot.convex_depths(points, np.asarray(box.vertices), np.asarray(box.faces))
    np.testing.assert_allclose(depths, [1.0, 0.1, -0.5, 0.25], atol=1e-12)


def test_the_cuda_split_sorts_warps_activity_names_by_kernel_module():
    import warp as wp
    from warp._src.utils import TimingResult

    import pyramid_warp.kernels.collision as collision
    import pyramid_warp.kernels.pyramid as pyramid
    import pyramid_warp.kernels.skinning as skinning

    wp.load_module(pyramid, device="cpu")  # hashes the modules: the names CUDA's activities carry
    wp.load_module(collision, device="cpu")
    wp.load_module(skinning, device="cpu")
    def mangled(kernel):  # a generic kernel launches as one of its overloads
        return (next(iter(kernel.overloads.values())) if kernel.is_generic else kernel).get_mangled_name()

    sweep = pyramid.sweep_kernel(pyramid.SweepVariant(edges=True, bending=True, volume=True))
    wp.load_module(sweep.module, device="cpu")
    names = {f"forward kernel {mangled(sweep)}": 1.0,
             f"forward kernel {mangled(collision.pass2_resolve)}": 2.0,
             f"forward kernel {mangled(skinning.skin_points_lbs)}": 4.0}
    activities = [TimingResult(None, name, wp.TIMING_KERNEL, ms) for name, ms in names.items()]
    activities += [TimingResult(None, "builtin kernel bvh_refit_kernel", wp.TIMING_KERNEL_BUILTIN, 8.0),
                   TimingResult(None, "memcpy DtoH", wp.TIMING_MEMCPY, 16.0),
                   TimingResult(None, "forward kernel someone_elses_kernel_0123abcd", wp.TIMING_KERNEL, 32.0)]
    split = bench_shot.cuda_split_milliseconds(activities)
    assert split == {"skin": 4.0, "solve": 1.0, "collide": 10.0, "output": 0.0, "quality": 0.0, "copies": 16.0,
                     "other": 32.0}
