"""Pass 1 (history-based, substepped, swept) on generated scenes, checked by independent inside
tests written here (convex face planes, analytic distances), never by the code under test."""

import logging

import numpy as np
import pytest
from collision_scenes import (
    box,
    capsule_depth,
    convex_depth,
    grid_sheet,
    icosphere,
    inscribed_radius,
    tube,
)

from pyramid_warp.collision import (
    CapsuleCollider,
    CollisionPipeline,
    MeshCollider,
    SphereCollider,
)


def run_frames(pipeline, target_at, frames, weight=None):
    """Drive pass 1 only: the resolved input of each frame is the next frame's history."""
    previous, results, reports = None, [], []
    for f in frames:
        pipeline.begin_frame(None if f == frames[0] else f - 1, f)
        out = pipeline.resolve_input(previous, target_at(f), collision_weight=weight).numpy().astype(np.float64)
        previous = out
        results.append(out)
        reports.append(pipeline.frame_report())
    return results, reports


SPHERE_PATH = {f: np.array([0.03, -0.02, 0.8 - 0.15 * f]) for f in range(9)}


@pytest.mark.parametrize("kind", ["mesh", "analytic"])
def test_sphere_pushing_into_sheet_leaves_no_vertex_inside(kind):
    sheet, _, _ = grid_sheet(21, 2.0)
    radius, thickness = 0.5, 0.02
    vertices, faces = icosphere(radius, 3)
    if kind == "mesh":
        collider = MeshCollider(faces, lambda t: vertices + SPHERE_PATH[int(t)], thickness=thickness)
        depth = lambda pts, f: convex_depth(pts, vertices + SPHERE_PATH[f], faces)  # noqa: E731
    else:
        collider = SphereCollider(lambda t: SPHERE_PATH[int(t)], radius, thickness=thickness)
        depth = lambda pts, f: radius - np.linalg.norm(pts - SPHERE_PATH[f], axis=1)  # noqa: E731
    results, reports = run_frames(CollisionPipeline([collider], len(sheet)), lambda f: sheet, list(range(9)))

    for f, (out, report) in enumerate(zip(results, reports)):
        assert np.isfinite(out).all()
        # no vertex inside, and none inside the thickness layer (1e-3 of the thickness slack)
        assert depth(out, f).max() < -thickness * (1.0 - 1e-3), f"frame {f}"
        # untouched vertices sit exactly on their input
        far = np.linalg.norm(sheet - SPHERE_PATH[f], axis=1) > radius + 2.0 * thickness + 0.15
        np.testing.assert_array_equal(out[far], sheet[far].astype(np.float32))
        assert report["max_penetration"] < 1e-3 * thickness
        assert report["pinched"] == 0
    # the sphere's bottom reaches z = 0 at frame 2, then pushes the sheet down
    assert reports[1]["pass1_resolved"] == 0 and reports[5]["pass1_resolved"] > 20
    assert results[6][:, 2].min() < -0.5


TUBE_PATH = {f: np.array([0.05, -1.5 + 1.0 * f, 0.05]) for f in range(4)}  # 1.0 per frame: 3.3 radii, 100 thicknesses


def tube_run(kind, substeps, friction):
    skin, _, _ = tube(rings=16, segments=24, radius=1.0, length=3.0)
    thickness = 0.01
    settings = dict(thickness=thickness, friction_static=friction, friction_kinetic=friction)
    vertices, faces = icosphere(0.3, 2)
    if kind == "mesh":
        collider = MeshCollider(faces, lambda t: vertices + TUBE_PATH[int(t)], **settings)
        radius = inscribed_radius(vertices, faces, [0.0, 0.0, 0.0])
        depth = lambda pts, f: convex_depth(pts, vertices + TUBE_PATH[f], faces)  # noqa: E731
    else:
        half = np.array([0.05, 0.0, 0.0])  # a short capsule along x
        collider = CapsuleCollider(lambda t: [TUBE_PATH[int(t)] - half, TUBE_PATH[int(t)] + half], 0.3, **settings)
        radius = 0.3
        depth = lambda pts, f: capsule_depth(pts, TUBE_PATH[f] - half, TUBE_PATH[f] + half, 0.3)  # noqa: E731
    pipeline = CollisionPipeline([collider], len(skin), substeps=substeps)
    results, reports = run_frames(pipeline, lambda f: skin, [0, 1, 2, 3])
    depths = [depth(out, f) for f, out in enumerate(results)]
    for f, out in enumerate(results):
        assert np.isfinite(out).all()
        assert depths[f].max() < -thickness * (1.0 - 1e-3), f"frame {f}"
    return skin, radius, results, reports, depths


@pytest.mark.parametrize("substeps", [1, 4])
@pytest.mark.parametrize("kind", ["mesh", "capsule"])
def test_fast_collider_crossing_a_tube_does_not_tunnel(kind, substeps):
    # Frame 1 carries the collider from y = -1.5 to -0.5, wholly through the wall at y = -1 without
    # touching it at either end.  With sticky friction the wall vertices in its path cannot slide
    # off, so each one must end on the collider's front: a tunnelling vertex would stay behind it.
    skin, radius, results, reports, depths = tube_run(kind, substeps, friction=10.0)
    wall = skin[:, 1] < -0.9
    in_path = wall & (np.linalg.norm((skin - TUBE_PATH[1])[:, [0, 2]], axis=1) < 0.9 * radius)
    assert in_path.sum() == 5
    assert np.all(results[1][in_path, 1] - TUBE_PATH[1][1] > 0.1)
    assert np.all(depths[1][in_path] > -0.05)  # riding on the surface
    assert reports[1]["pass1_resolved"] >= 5


@pytest.mark.parametrize("kind", ["mesh", "capsule"])
def test_fast_frictionless_collider_crossing_a_tube(kind):
    # Without friction too, the wall vertices in its path are captured (their inputs lie behind the
    # collider), so they ride on its front on every later frame instead of being deflected round
    # it; none ends inside (checked in tube_run at every frame) and both walls are hit.
    skin, radius, results, reports, depths = tube_run(kind, 4, friction=0.0)
    wall = skin[:, 1] < -0.9
    in_path = wall & (np.linalg.norm((skin - TUBE_PATH[1])[:, [0, 2]], axis=1) < 0.9 * radius)
    assert in_path.sum() == 5
    for f in (1, 2, 3):
        assert np.all(results[f][in_path, 1] - TUBE_PATH[f][1] > 0.1), f"frame {f}"
        assert reports[f]["pass1_resolved"] >= 5


def rotation_z(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotating_plate_run(substeps, friction):
    """Skin points on three circles in z = 0; an open, zero-width plate [0, 1] x [-0.5, 0.5] in the xz
    plane spins about z by 40 degrees per frame, sweeping through all of them.  Returns the skin,
    the results in the plate's frame (x along the plate, y its normal toward the spin) and reports."""
    angles = np.deg2rad(np.arange(5.0, 360.0, 10.0))
    skin = np.array([[r * np.cos(a), r * np.sin(a), 0.0] for r in (0.3, 0.6, 0.9) for a in angles])
    us, zs = np.linspace(0.0, 1.0, 5), np.linspace(-0.5, 0.5, 3)
    plate = np.array([[u, 0.0, z] for u in us for z in zs])
    tris = np.array([t for i in range(4) for j in range(2)
                     for t in ([3 * i + j, 3 * i + j + 3, 3 * i + j + 4], [3 * i + j, 3 * i + j + 4, 3 * i + j + 1])])
    collider = MeshCollider(tris, lambda t: plate @ rotation_z(PLATE_STEP * t).T, thickness=PLATE_THICKNESS,
                            friction_static=friction, friction_kinetic=friction)
    assert not collider.closed
    results, reports = run_frames(CollisionPipeline([collider], len(skin), substeps=substeps), lambda f: skin, list(range(7)))
    local = [out @ rotation_z(PLATE_STEP * f) for f, out in enumerate(results)]
    for f, loc in enumerate(local):
        # Over the plate's footprint no vertex is closer than the thickness (1e-3 of it slack).
        over = (loc[:, 0] >= 0.0) & (loc[:, 0] <= 1.0) & (np.abs(loc[:, 2]) <= 0.5)
        assert np.abs(loc[over, 1]).min() >= PLATE_THICKNESS * (1.0 - 1e-3), f"frame {f}"
        # No vertex went through the plate: in the plate's frame its move over the frame does not
        # change side where it lies over the plate's rectangle.
        if f:
            a, b = local[f - 1], loc
            flips = (a[:, 1] > 0.0) != (b[:, 1] > 0.0)
            t = a[:, 1] / np.where(flips, a[:, 1] - b[:, 1], 1.0)
            at = a + t[:, None] * (b - a)
            # (over the plate at both ends: a frictionless vertex may legitimately slide around its edge)
            on_plate = (a[:, 0] > 0.05) & (b[:, 0] > 0.05) & (a[:, 0] < 1.0) & (b[:, 0] < 1.0)
            through = flips & on_plate & (at[:, 0] >= 0.0) & (at[:, 0] <= 1.0) & (np.abs(at[:, 2]) <= 0.5)
            assert not through.any(), f"frame {f}: vertices {np.flatnonzero(through)} crossed the plate"
    return skin, local, reports


PLATE_STEP, PLATE_THICKNESS = np.deg2rad(40.0), 0.01


@pytest.mark.parametrize("substeps", [1, 4])
def test_thin_rotating_plate_carries_vertices_with_friction(substeps):
    skin, local, reports = rotating_plate_run(substeps, friction=10.0)
    start = np.mod(np.arctan2(skin[:, 1], skin[:, 0]), 2 * np.pi)
    # After 240 degrees the vertices met in the last 90 of them ride on the plate's front (earlier
    # ones, pulled back toward inputs far behind, slide inward and around the plate's inner edge).
    riding = (start > 6 * PLATE_STEP - np.pi / 2) & (start < 6 * PLATE_STEP)
    final = local[-1][riding]
    np.testing.assert_allclose(final[:, 1], PLATE_THICKNESS, atol=1e-3 * PLATE_THICKNESS)
    assert np.all((final[:, 0] > 0.25) & (final[:, 0] < 1.0))
    assert reports[-1]["pass1_resolved"] >= riding.sum()


@pytest.mark.parametrize("substeps", [1, 4])
def test_thin_rotating_plate_frictionless(substeps):
    skin, local, reports = rotating_plate_run(substeps, friction=0.0)
    assert all(r["pass1_resolved"] > 0 for r in reports[1:])


def test_two_colliders_pinching_the_sheet_place_vertices_between_them(caplog):
    sheet, _, _ = grid_sheet(11, 2.0)
    thickness = 0.01
    gap = [0.3, 0.15, 0.05, 0.012, 0.012]  # finally closer than two thicknesses
    upper_v, upper_f = box([-0.4, -0.4, 0.0], [0.4, 0.4, 0.5])
    lower_v, lower_f = box([-0.4, -0.4, -0.5], [0.4, 0.4, 0.0])
    upper = MeshCollider(upper_f, lambda t: upper_v + [0, 0, gap[int(t)] / 2], thickness=thickness, name="upper")
    lower = MeshCollider(lower_f, lambda t: lower_v - [0, 0, gap[int(t)] / 2], thickness=thickness, name="lower")
    with caplog.at_level(logging.WARNING, logger="pyramid_warp.collision"):
        results, reports = run_frames(CollisionPipeline([upper, lower], len(sheet)), lambda f: sheet, list(range(5)))

    between = np.abs(sheet[:, :2]).max(axis=1) < 0.45
    for f, out in enumerate(results):
        assert np.isfinite(out).all()
        assert convex_depth(out, upper_v + [0, 0, gap[f] / 2], upper_f).max() < 0.0
        assert convex_depth(out, lower_v - [0, 0, gap[f] / 2], lower_f).max() < 0.0
    for f in (3, 4):
        assert reports[f]["pinched"] == between.sum() == 25
        # the pushes balance halfway: thickness - gap / 2 remains on both sides
        np.testing.assert_allclose(results[f][between, 2], 0.0, atol=1e-6)
        assert reports[f]["max_penetration"] == pytest.approx(thickness - gap[f] / 2, rel=1e-3)
    assert reports[2]["pinched"] == 0
    assert "25 pinched vertices" in caplog.text


def test_sphere_and_capsule_pinching_stay_finite_and_outside():
    sheet, _, _ = grid_sheet(11, 2.0)
    thickness = 0.02
    gap = [0.3, 0.1, 0.01, 0.01]
    center = lambda t: np.array([0.0, 0.0, 0.3 + gap[int(t)] / 2])  # noqa: E731
    axis = lambda t: np.array([[-1.0, 0.0, -0.2 - gap[int(t)] / 2], [1.0, 0.0, -0.2 - gap[int(t)] / 2]])  # noqa: E731
    colliders = [SphereCollider(center, 0.3, thickness=thickness), CapsuleCollider(axis, 0.2, thickness=thickness)]
    results, reports = run_frames(CollisionPipeline(colliders, len(sheet)), lambda f: sheet, [0, 1, 2, 3])
    for f, out in enumerate(results):
        assert np.isfinite(out).all()
        assert (0.3 - np.linalg.norm(out - center(f), axis=1)).max() < 0.0
        assert capsule_depth(out, *axis(f), 0.2).max() < 0.0
    assert reports[3]["pinched"] >= 1
    assert 0.0 < reports[3]["max_penetration"] <= thickness


def sliding_box_run(friction_static, friction_kinetic, frames=5):
    """A sheet patch pressed 0.05 into the top of a box that slides +x by 0.01 per frame."""
    patch, _, _ = grid_sheet(5, 0.4)
    box_v, box_f = box([-1.0, -1.0, -1.0], [1.0, 1.0, 0.0])
    collider = MeshCollider(box_f, lambda t: box_v + [0.01 * t, 0.0, 0.0], thickness=0.005,
                            friction_static=friction_static, friction_kinetic=friction_kinetic)
    results, _ = run_frames(CollisionPipeline([collider], len(patch)), lambda f: patch - [0, 0, 0.05], list(range(frames)))
    return results[-1] - patch


def test_static_friction_holds_vertices_on_a_sliding_collider():
    moved = sliding_box_run(1.0, 1.0)
    np.testing.assert_allclose(moved[:, 0], 0.04, atol=1e-6)  # 4 frames of box motion
    np.testing.assert_allclose(moved[:, 1], 0.0, atol=1e-6)
    np.testing.assert_allclose(moved[:, 2], 0.005, atol=1e-6)  # on the top face, thickness above it


def test_zero_friction_lets_vertices_slide():
    moved = sliding_box_run(0.0, 0.0)
    np.testing.assert_allclose(moved[:, :2], 0.0, atol=1e-6)
    np.testing.assert_allclose(moved[:, 2], 0.005, atol=1e-6)


def test_kinetic_friction_drags_part_of_the_way():
    kinetic = sliding_box_run(0.0, 0.1)[:, 0]
    assert np.all((kinetic > 0.002) & (kinetic < 0.038))
    np.testing.assert_allclose(kinetic, kinetic[0], atol=1e-6)  # the same for every pressed vertex


def test_first_frame_pushes_vertices_out_of_a_closed_collider_from_any_depth():
    points = np.array([[0.0, 0.0, 0.0], [0.1, 0.2, -0.3], [0.0, 0.0, 0.45], [2.0, 0.0, 0.0]])
    vertices, faces = box([-0.5, -0.5, -0.5], [0.5, 0.5, 0.5])
    pipeline = CollisionPipeline([MeshCollider(faces, vertices, thickness=0.01)], len(points))
    pipeline.begin_frame(None, 0.0)
    out = pipeline.resolve_input(None, points).numpy()
    depth = convex_depth(out.astype(np.float64), vertices, faces)
    np.testing.assert_allclose(depth[:3], -0.01, atol=1e-6)  # all three moved to the nearest face + thickness
    np.testing.assert_allclose(out[2], [0.0, 0.0, 0.51], atol=1e-6)
    np.testing.assert_array_equal(out[3], points[3])
    assert pipeline.frame_report()["pass1_resolved"] == 3


def test_collision_weight_zero_ignores_the_collider():
    sheet, _, _ = grid_sheet(9, 1.0)
    collider = SphereCollider([0.0, 0.0, 0.2], 0.3, thickness=0.01)
    weight = np.ones(len(sheet))
    weight[: len(sheet) // 2] = 0.0
    pipeline = CollisionPipeline([collider], len(sheet))
    pipeline.begin_frame(None, 0.0)
    out = pipeline.resolve_input(None, sheet, collision_weight=weight).numpy()
    inside = 0.3 - np.linalg.norm(out - [0.0, 0.0, 0.2], axis=1) > 0.0
    assert inside[: len(sheet) // 2].sum() > 0 and not inside[len(sheet) // 2:].any()
    np.testing.assert_array_equal(out[: len(sheet) // 2], sheet[: len(sheet) // 2].astype(np.float32))
    with pytest.raises(ValueError, match="vertex 3"):
        pipeline.resolve_input(None, sheet, collision_weight=np.where(np.arange(len(sheet)) == 3, 1.5, 1.0))


def test_broad_phase_skips_vertices_far_from_every_collider():
    sheet, _, _ = grid_sheet(9, 1.0)
    vertices, faces = icosphere(0.2, 1)
    collider = MeshCollider(faces, lambda t: vertices + [0.0, 0.0, 3.0 - 0.1 * t], thickness=0.01)
    pipeline = CollisionPipeline([collider], len(sheet))
    results, reports = run_frames(pipeline, lambda f: sheet + [0.0, 0.0, 0.01 * f], [0, 1, 2])
    assert [r["candidates"] for r in reports] == [0, 0, 0]
    np.testing.assert_array_equal(results[2], (sheet + [0.0, 0.0, 0.02]).astype(np.float32))


def test_bad_input_is_rejected_with_the_vertex_named():
    sheet, _, _ = grid_sheet(5, 1.0)
    pipeline = CollisionPipeline([SphereCollider([0.0, 0.0, 0.0], 0.1)], len(sheet))
    with pytest.raises(RuntimeError, match="begin_frame"):
        pipeline.resolve_input(None, sheet)
    pipeline.begin_frame(None, 0.0)
    bad = sheet.copy()
    bad[7, 1] = np.nan
    with pytest.raises(ValueError, match="vertex 7"):
        pipeline.resolve_input(None, bad)
    with pytest.raises(ValueError, match=r"shape \(25, 3\)"):
        pipeline.resolve_input(None, sheet[:10])
    with pytest.raises(ValueError, match="at least one collider"):
        CollisionPipeline([], len(sheet))
    with pytest.raises(ValueError, match="radius"):
        SphereCollider([0.0, 0.0, 0.0], -1.0)
    with pytest.raises(ValueError, match="thickness"):
        SphereCollider([0.0, 0.0, 0.0], 1.0, thickness=0.0)
