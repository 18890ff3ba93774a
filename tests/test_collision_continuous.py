"""Continuous pass 1: colliders that cross the skin within one frame, fast rotation, grazing, and a
pass 2 replayed from a captured graph on a frame without pass 1.  Checked against independent
inside tests and exact answers computed here (numpy only), never by the code under test."""

import functools

import numpy as np
import pytest
import warp as wp
from collision_scenes import (
    box,
    capsule_depth,
    closed_body,
    convex_depth,
    first_entry,
    grid_sheet,
    icosphere,
    rotation_z_matrix,
    translation,
    tube,
)

from pyramid_warp.collision import (
    CapsuleCollider,
    CollisionPipeline,
    MeshCollider,
    SphereCollider,
)

THICKNESS = 0.02
RADIUS = 0.5  # every collider is about 1 across ...
TRAVEL = 5.0  # ... and crosses 5 units (5 times its size) in frame 1, then holds still
FRAMES = 5


def skin_points(kind):
    if kind == "sheet":
        return grid_sheet(15, 3.0)[0]
    if kind == "tube":  # along x, radius 1: the collider goes through both walls
        return tube(rings=9, segments=16, radius=1.0, length=2.0)[0]
    return closed_body(1.6, 2)[0]  # the collider ends inside it


def center_path(skin, direction):
    """Collider center over the frames: crossing z = 0 (sheet, tube) or ending at the body's
    center, moving along ``direction`` (+-z); still from frame 1 on."""
    d = np.array([0.0, 0.0, float(direction)])
    end = 0.0 if skin == "body" else 0.5 * TRAVEL
    return d, (lambda f: d * (end - TRAVEL if f == 0 else end))


def make_collider(kind, center, friction):
    settings = dict(thickness=THICKNESS, friction_static=friction, friction_kinetic=friction)
    half = np.array([0.3, 0.0, 0.0])
    if kind == "sphere":
        return SphereCollider(lambda t: center(int(t)), RADIUS, **settings), lambda p, f: RADIUS - np.linalg.norm(p - center(f), axis=1)
    if kind == "capsule":
        return (CapsuleCollider(lambda t: [center(int(t)) - half, center(int(t)) + half], RADIUS, **settings),
                lambda p, f: capsule_depth(p, center(f) - half, center(f) + half, RADIUS))
    if kind == "cube":
        vertices, faces = box([-RADIUS] * 3, [RADIUS] * 3)
    else:
        vertices, faces = icosphere(RADIUS, 2)
    depth = lambda p, f: convex_depth(p, vertices + center(f), faces)  # noqa: E731
    if kind == "mesh_points":  # translating points: a start carried with them is exact
        return MeshCollider(faces, lambda t: vertices + center(int(t)), **settings), depth
    if kind == "mesh_deforming":  # points that also grow by 3 % in frame 1: vertex-triangle CCD
        return MeshCollider(faces, lambda t: vertices * (0.97 if t < 1 else 1.0) + center(int(t)), **settings), depth
    collider = MeshCollider(faces, vertices, transform=lambda t: translation(center(int(t))), **settings)
    assert collider.rigid
    return collider, depth


@functools.lru_cache(maxsize=None)
def crossing_entry(kind, skin_kind, direction):
    """The reference of a collider crossing the skin in frame 1: where each vertex's straight path
    in the collider's frame first enters it more than a thickness deep (NaN: never met, or only
    grazed: its path passes less than a thickness deep, where a vertex may legitimately slide off
    the collider's side).  It depends on neither friction nor substeps, so each case's reference is
    computed once for every substep count (read-only)."""
    skin = skin_points(skin_kind)
    d, center = center_path(skin_kind, direction)
    depth = make_collider(kind, center, friction=0.0)[1]
    entry = first_entry(skin - center(0), d, lambda p: depth(p + center(1), 1), TRAVEL, margin=THICKNESS)
    entry.flags.writeable = False
    return entry


def run(pipeline, skin, frames):
    previous, results, reports = None, [], []
    for f in range(frames):
        pipeline.begin_frame(None if f == 0 else f - 1, f)
        previous = pipeline.resolve_input(previous, skin).numpy().astype(np.float64)
        results.append(previous)
        reports.append(pipeline.frame_report())
    return results, reports


COLLIDERS = ["sphere", "capsule", "cube", "mesh_transform", "mesh_points", "mesh_deforming"]


@pytest.mark.parametrize("substeps", [1, 4, 16, 64])
@pytest.mark.parametrize("direction", [1, -1])
@pytest.mark.parametrize("skin_kind", ["sheet", "tube", "body"])
@pytest.mark.parametrize("kind", COLLIDERS)
def test_collider_crossing_within_a_frame_keeps_every_met_vertex_ahead(kind, skin_kind, direction, substeps):
    skin = skin_points(skin_kind)
    d, center = center_path(skin_kind, direction)
    # Sticky friction: a met vertex rides where it met the collider, so there is an exact answer.
    collider, depth = make_collider(kind, center, friction=10.0)
    results, reports = run(CollisionPipeline([collider], len(skin), substeps=substeps), skin, FRAMES)

    # In the collider's frame each vertex moves along -d; where that line first enters the
    # collider is where it is met.
    entry = crossing_entry(kind, skin_kind, direction)
    met = ~np.isnan(entry[:, 0])
    lateral = lambda v: v - np.outer(v @ d, d)  # noqa: E731
    # (the point where the path enters the thickness layer lies off the entry point by up to
    # thickness x tan(incidence): compare only where the surface faces the path)
    facing = met & (np.linalg.norm(lateral(entry), axis=1) < 0.6 * RADIUS)
    assert facing.sum() >= (1 if skin_kind == "body" else 3)
    for f, out in enumerate(results):
        assert np.isfinite(out).all()
        assert depth(out, f).max() < -THICKNESS * (1.0 - 1e-3), f"frame {f}: a vertex is inside"
        if f == 0:
            continue
        rel = out - center(f)
        # every met vertex is ahead of the collider's center, and those it met face-on sit where
        # the exact answer puts them: on its surface plus the thickness, at the entry point
        assert np.all(rel[met] @ d > 0.0), f"frame {f}: a met vertex is behind the collider"
        np.testing.assert_allclose(depth(out[facing], f), -THICKNESS, atol=0.5 * THICKNESS)
        np.testing.assert_allclose(lateral(rel[facing]), lateral(entry[facing]), atol=1.5 * THICKNESS)
    assert reports[1]["pass1_resolved"] >= met.sum()
    assert all(r["pinched"] == 0 for r in reports)


@pytest.mark.parametrize("kind", COLLIDERS)
def test_substeps_agree_within_the_thickness_on_every_frame(kind):
    # Frictionless, the face of a cube meeting the sheet flat-on pushes it exactly; with sticky
    # friction the other colliders carry what they meet: 1, 4, 16 and 64 substeps give one answer.
    skin = skin_points("sheet")
    d, center = center_path("sheet", 1)
    runs = []
    for substeps in (1, 4, 16, 64):
        collider, depth = make_collider(kind, center, friction=0.0 if kind == "cube" else 10.0)
        runs.append(run(CollisionPipeline([collider], len(skin), substeps=substeps), skin, FRAMES)[0])
    # (a vertex met at a glancing angle by a faceted sphere with sticky friction sticks where its
    # path entered the thickness layer, which depends on the step: compare those met face-on)
    face_on = np.linalg.norm(skin[:, :2], axis=1) < (RADIUS if kind == "cube" else 0.6 * RADIUS)
    for f in range(FRAMES):
        for other in runs[:-1]:
            assert np.abs(other[f] - runs[-1][f])[face_on].max() <= THICKNESS, f"frame {f}"
    if kind == "cube":
        # exact: the vertices under the cube's face on its far side plus the thickness
        under = np.abs(skin[:, :2]).max(axis=1) < RADIUS - 1e-6
        for out in runs:
            np.testing.assert_allclose(out[-1][under, 2], center(1)[2] + RADIUS + THICKNESS, atol=1e-5)
            np.testing.assert_allclose(out[-1][under, :2], skin[under, :2], atol=1e-5)


@pytest.mark.parametrize("substeps", [1, 4, 16])
@pytest.mark.parametrize("kind", ["paddle", "capsule"])
def test_collider_rotating_90_degrees_a_frame_never_lets_a_vertex_through(kind, substeps):
    # A paddle (a flat box, rigid) or a capsule lying in the sheet, spinning about z through its
    # middle by 90 degrees a frame: every vertex it sweeps is carried on its front (sticky friction).
    skin = grid_sheet(17, 2.4)[0]
    step = np.pi / 2
    half = np.array([1.0, 0.12, 0.3])
    settings = dict(thickness=THICKNESS, friction_static=10.0, friction_kinetic=10.0)
    if kind == "paddle":
        vertices, faces = box(-half, half)
        collider = MeshCollider(faces, vertices, transform=lambda t: rotation_z_matrix(step * t), **settings)
        depth = lambda p, f: convex_depth(p, vertices @ rotation_z_matrix(step * f)[:3, :3], faces)  # noqa: E731
    else:
        axis = lambda t: np.array([[-0.88, 0.0, 0.0], [0.88, 0.0, 0.0]]) @ rotation_z_matrix(step * t)[:3, :3]  # noqa: E731
        collider = CapsuleCollider(axis, 0.12, **settings)
        depth = lambda p, f: capsule_depth(p, *axis(f), 0.12)  # noqa: E731
    results, reports = run(CollisionPipeline([collider], len(skin), substeps=substeps), skin, 4)
    radius = np.linalg.norm(skin[:, :2], axis=1)
    # The vertices its arms sweep over in frame 1 (start angle within (0, 90) deg, or (180, 270)
    # for the arm along -x, within their reach) ...
    angle = np.mod(np.arctan2(skin[:, 1], skin[:, 0]), np.pi)
    swept = (angle > 0.1) & (angle < step - 0.1) & (radius > 0.3) & (radius < 0.8)
    assert swept.sum() >= 8
    local = [out @ rotation_z_matrix(step * f)[:3, :3].T for f, out in enumerate(results)]
    for f, out in enumerate(results):
        assert depth(out, f).max() < -THICKNESS * (1.0 - 1e-3), f"frame {f}"
    # ... ride on its front: in its frame, the arm along +x turns toward +y, the one along -x toward -y
    assert np.all(local[1][swept, 1] * np.sign(local[1][swept, 0]) > 0.0), "a swept vertex is behind"
    # Later (pulled back toward their inputs, they may slide along its faces), no vertex changes
    # sides of it in its frame without going round a tip.
    for f in range(2, len(results)):
        a, b = local[f - 1], local[f]
        clear_of_tips = (np.linalg.norm(a[:, :2], axis=1) < 0.9) & (np.linalg.norm(b[:, :2], axis=1) < 0.9)
        flipped = clear_of_tips & (np.sign(a[:, 1]) != np.sign(b[:, 1]))
        assert not flipped.any(), f"frame {f}: vertices {np.flatnonzero(flipped)} went through"
    assert reports[1]["pass1_resolved"] > 0


@pytest.mark.parametrize("kind", ["sphere", "capsule", "cube"])
def test_collider_grazing_at_the_thickness_moves_nothing_and_pushes_closer_vertices_to_it(kind):
    skin = grid_sheet(21, 2.0)[0]
    for gap, moved in ((THICKNESS, False), (0.5 * THICKNESS, True)):
        # the collider slides along x over the sheet, its lowest point ``gap`` above it
        center = lambda f: np.array([-1.5 + 0.75 * f, 0.0, RADIUS + gap])  # noqa: E731
        collider, depth = make_collider(kind, center, friction=0.0)
        results, reports = run(CollisionPipeline([collider], len(skin), substeps=4), skin, 5)
        for f, out in enumerate(results):
            assert depth(out, f).max() <= -THICKNESS * (1.0 - 1e-3), f"gap {gap}, frame {f}"
            if not moved:
                np.testing.assert_allclose(out, skin, atol=1e-5 * THICKNESS + 1e-6)
        if moved:  # frame 2: the collider is over the sheet's middle
            pushed = np.abs(results[2] - skin).max(axis=1) > 1e-4
            assert pushed.sum() > 0
            np.testing.assert_allclose(depth(results[2][pushed], 2), -THICKNESS, atol=0.05 * THICKNESS)


def test_vertex_found_inside_leaves_through_the_face_it_came_from():
    # A still box met from above; then a step starts just inside its top face (the previous
    # output, within rounding of the surface) and this frame's input lies beyond the box's bottom
    # or inside it: the step must be stopped at the top, not left through the bottom (the nearest
    # face of the far point) or let through.
    # (a second, far piece makes the mesh non-convex, so no cached face decides the step)
    vertices, faces = box([-0.5, -0.5, -0.5], [0.5, 0.5, 0.5])
    far_v, far_f = box([5.0, 5.0, 5.0], [5.5, 5.5, 5.5])
    vertices, faces = np.concatenate([vertices, far_v]), np.concatenate([faces, far_f + len(vertices)])
    for transform in (None, translation([0.0, 0.0, 0.0])):
        for below in (-0.9, -0.45):
            collider = MeshCollider(faces, vertices, thickness=THICKNESS, transform=transform)
            pipeline = CollisionPipeline([collider], 1, substeps=1)  # (one step: its end is near the bottom)
            pipeline.begin_frame(None, 0)
            pipeline.resolve_input(None, np.array([[0.1, 0.0, 0.5 + 2.0 * THICKNESS]]))
            pipeline.begin_frame(0, 1)
            out = pipeline.resolve_input(np.array([[0.1, 0.0, 0.5 - 1e-6]]), np.array([[0.1, 0.0, below]]))
            np.testing.assert_allclose(out.numpy()[0], [0.1, 0.0, 0.5 + THICKNESS], atol=1e-5)


def _stale_replay(device):
    """Pass 2 captured in a graph on frame 0, replayed on frame 1 after the colliders moved and
    without pass 1 (as the solver replays its captured loop): the replay must see frame 1's poses."""
    vertices, faces = box([-0.5, -0.5, -0.5], [0.5, 0.5, 0.5])
    offset = lambda t: np.array([0.0, 0.0, 2.0 * t])  # noqa: E731
    colliders = [
        MeshCollider(faces, lambda t: vertices + offset(t) + [-1.5, 0, 0], thickness=THICKNESS, name="points"),
        MeshCollider(faces, vertices, transform=lambda t: translation(offset(t) + [1.5, 0, 0]), thickness=THICKNESS),
        SphereCollider(lambda t: offset(t), 0.5, thickness=THICKNESS),
    ]
    pipeline = CollisionPipeline(colliders, 3, device=device, substeps=4)
    centers = np.array([[-1.5, 0.0, 0.0], [1.5, 0.0, 0.0], [0.0, 0.0, 0.0]])
    above = centers + [0.0, 0.0, 3.0]
    x_prev = wp.array(above, dtype=wp.vec3, device=device)
    x_next = wp.zeros(3, dtype=wp.vec3, device=device)
    pipeline.begin_frame(None, 0)
    pipeline.resolve_input(None, above)
    with wp.ScopedCapture(device=device) as capture:
        pipeline.resolve_iterate(x_prev, x_next)
    pipeline.begin_frame(0, 1)  # every collider moves 2 up; no pass 1 this frame
    # each vertex moves from 3 above its collider's old center down to 0.1 above its new center + ...
    wp.copy(x_next, wp.array(centers + [0.0, 0.0, 2.1], dtype=wp.vec3, device=device))
    wp.capture_launch(capture.graph)
    out = x_next.numpy().astype(np.float64)
    # ... so it must end on top of the collider at its new pose (2 + 0.5 + thickness), not inside
    np.testing.assert_allclose(out[:, 2], 2.5 + THICKNESS, atol=1e-5)


def test_pass2_replayed_from_a_graph_sees_colliders_moved_on_a_frame_without_pass1():
    _stale_replay("cpu")


@pytest.mark.cuda
def test_pass2_replayed_from_a_cuda_graph_sees_colliders_moved_on_a_frame_without_pass1():
    _stale_replay("cuda:0")


def test_the_cross_device_case_leaves_no_vertex_inside_also_on_its_frame_without_pass1():
    # (the CPU side of test_collision_cuda's continuous case, checked here on its own)
    from cross_device import continuous_collision_case

    outputs = continuous_collision_case("cpu")["outputs"]
    ball_v, ball_f = icosphere(0.3, 2)
    cube_v, cube_f = box([-0.25] * 3, [0.25] * 3)
    for f, out in enumerate(outputs):
        out = out.astype(np.float64)
        ball = (ball_v @ rotation_z_matrix(0.5 * np.pi * f)[:3, :3]) + [-0.4, -0.3, -1.5 if f < 1 else 0.3 + 0.02 * f]
        cube = cube_v + [0.45, 0.3, 1.5 if f < 1 else -0.28 - 0.02 * f]
        assert convex_depth(out, ball, ball_f).max() < 0.0, f"frame {f}"
        assert convex_depth(out, cube, cube_f).max() < 0.0, f"frame {f}"
