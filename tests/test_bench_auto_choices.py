"""benchmarks/bench_auto_choices.py times each automatic choice against the same solve forced the
expensive way: the forced variants must solve the same frame to the same result (else the table
would compare different work), and the table must hold every variant."""

import sys
from pathlib import Path

import numpy as np
import warp as wp

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import bench_auto_choices as bench  # noqa: E402
import characters  # noqa: E402
from pyramid_warp import scenes  # noqa: E402


def bent_tube(frames: int = 3) -> characters.SkinnedMesh:
    rest, counts, indices = scenes.tube_mesh(9, 10, 12.0, 2.0)
    share = np.clip((rest[:, 0] - 4.0) / 4.0, 0.0, 1.0)[:, None]
    poses = [(1.0 - share) * rest + share * ((rest - [6.0, 0, 0]) @ scenes.rotation_z(30.0 * f) + [6.0, 0, 0])
             for f in range(frames)]
    return characters.SkinnedMesh("tube", "/Tube", rest, counts, indices, np.arange(frames, dtype=float),
                                  np.stack(poses))


def solved(variant: bench.Variant, pose: np.ndarray) -> np.ndarray:
    variant.step(wp.array(pose.astype(np.float32), dtype=wp.vec3, device="cpu"))
    return variant.out.numpy().astype(np.float64)


def test_the_forced_variants_solve_the_same_frame_alike():
    mesh = bent_tube()
    diagonal = np.linalg.norm(np.ptp(mesh.rest, axis=0))
    pose = mesh.frames[-1]
    automatic = solved(bench.Variant(mesh, "cpu", {}), pose)
    assert np.abs(automatic - pose).max() > 1e-3 * diagonal  # the solve moved the skin: a real comparison
    # The far collider resolves nothing: the same result (the tube has no seams, so welded order is the mesh's).
    np.testing.assert_allclose(solved(bench.Variant(mesh, "cpu", {}, far_collider=True), pose), automatic,
                               atol=1e-5 * diagonal)
    alone = solved(bench.Variant(mesh, "cpu", bench.TERMS_ALONE), pose)
    coupled = bench.Variant(mesh, "cpu", {**bench.TERMS_ALONE, "edge_strain_weight": bench.TINY_EDGE_WEIGHT})
    np.testing.assert_allclose(solved(coupled, pose), alone, atol=1e-4 * diagonal)
    assert coupled.deformer.constraint_weights(quasi_static=True).edge is not None  # the coupled sweep ran


def test_the_table_holds_every_variant():
    row = bench.measure(bent_tube(), "cpu", frames=2, repeats=1)
    assert set(row["ms"]) == {"automatic", "other height mode", "far collider", "terms alone",
                              "terms alone, coupled sweep"}
    assert all(ms > 0.0 for ms in row["ms"].values())
    assert row["open"] is False and row["height_mode"] in ("absolute", "scale_safe")
    assert row["other_height_mode"] != row["height_mode"]
    header, rule, line = bench.markdown_table([row]).splitlines()
    assert line.startswith("| tube (92) |") and line.count("|") == header.count("|")
