"""Continuous collision against colliders moved by their points (vertex-triangle additive CCD):
its broad phase (swept-face BVH, per-step face boxes, earliest possible contact first) must never
drop a true hit.  Each vertex step is checked against a brute-force float64 reference over all
vertex-face pairs (numpy: the pair's distance sampled densely over the step, with a Lipschitz bound
between samples), which knows nothing of BVHs, boxes or conservative advancement; then whole
scenes through the pipeline must leave no vertex inside."""

import numpy as np
import pytest
import warp as wp
from collision_scenes import box, convex_depth, grid_sheet, icosphere, rotation_z_matrix
from pyramid_warp.kernels import ccd

from pyramid_warp.collision import CollisionPipeline, MeshCollider
from pyramid_warp.collision.poses import SweptFaces

THICKNESS = 0.02


@wp.kernel
def _crossing(
    mesh: wp.uint64,
    mesh_prev: wp.uint64,
    swept: wp.uint64,
    closed: int,
    thickness: float,
    x: wp.array(dtype=wp.vec3),
    p: wp.array(dtype=wp.vec3),
    hit: wp.array(dtype=wp.int32),
    face: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    c = ccd.moving_mesh_crossing(mesh, mesh_prev, swept, closed, thickness, x[i], p[i], 0)
    hit[i] = c.hit
    face[i] = c.face


def _segment_closest(p, a, b):
    ab = b - a
    t = np.clip(np.einsum("...i,...i", p - a, ab) / np.maximum(np.einsum("...i,...i", ab, ab), 1e-300), 0.0, 1.0)
    return a + t[..., None] * ab


def _triangle_closest(p, a, b, c):
    """Closest points of triangles (a, b, c) to points p (float64, broadcast): the foot on the
    plane where it lies inside, else the nearest of the three edges' closest points."""
    n = np.cross(b - a, c - a)
    nn = np.einsum("...i,...i", n, n)
    foot = p - (np.einsum("...i,...i", p - a, n) / np.maximum(nn, 1e-300))[..., None] * n
    inside = nn > 1e-30
    for u, v in ((a, b), (b, c), (c, a)):
        inside = inside & (np.einsum("...i,...i", np.cross(v - u, foot - u), n) >= 0.0)
    edges = np.stack([_segment_closest(p, a, b), _segment_closest(p, b, c), _segment_closest(p, c, a)])
    nearest = np.take_along_axis(edges, np.linalg.norm(edges - p, axis=-1).argmin(axis=0)[None, ..., None], 0)[0]
    return np.where(inside[..., None], foot, nearest)


def reference(x, p, corners0, corners1, thickness, closed, samples=256):
    """Brute force over every step i and face f, float64.  Returns per step: ``must_hit`` (some
    face comes within the thickness at a sample and that contact needs a correction by the rules
    of the continuous test: touched from the front of a closed collider's face, the end behind the
    face's plane or within the thickness of the face), ``must_miss`` (no face can come within the
    thickness anywhere in the step, by the Lipschitz bound between samples), and per pair the
    bracket [t_lo, t_hi] of the earliest contact time (inf: none)."""
    dp = (p - x)[:, None, :]
    dc = corners1 - corners0  # (F, 3, 3)
    mean = 0.25 * (dp + dc.sum(axis=1)[None])
    reach = np.linalg.norm(dp - mean, axis=-1) + np.linalg.norm(dc[None] - mean[:, :, None], axis=-1).max(axis=-1)
    h = 1.0 / samples
    shape = (len(x), len(corners0))
    t_lo, t_hi = np.full(shape, np.inf), np.full(shape, np.inf)
    previous = None
    for k in range(samples + 1):
        t = k * h
        at = (x + t * (p - x))[:, None, :]
        tri = corners0 + t * dc
        d = np.linalg.norm(_triangle_closest(at, tri[None, :, 0], tri[None, :, 1], tri[None, :, 2]) - at, axis=-1)
        if previous is not None:
            bound = 0.5 * (previous + d - reach * h)  # the least distance between the two samples
            t_lo = np.where(np.isinf(t_lo) & (bound <= thickness), t - h, t_lo)
        first = np.isinf(t_hi) & (d <= thickness)
        t_lo = np.where(np.isinf(t_lo) & first, t, t_lo)
        t_hi = np.where(first, t, t_hi)
        previous = d
    # the rules at the sampled contact time and at the end
    needs = np.zeros(shape, bool)
    steps, faces = np.nonzero(np.isfinite(t_hi))
    t = t_hi[steps, faces][:, None]
    at = x[steps] + t * (p - x)[steps]
    tri = corners0[faces] + t[:, :, None] * dc[faces]
    normal_t = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    side = np.sign(np.einsum("ij,ij->i", at - _triangle_closest(at, tri[:, 0], tri[:, 1], tri[:, 2]), normal_t))
    end = corners1[faces]
    normal = np.cross(end[:, 1] - end[:, 0], end[:, 2] - end[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    normal *= np.where(side < 0, -1.0, 1.0)[:, None]
    height = np.einsum("ij,ij->i", p[steps] - end[:, 0], normal)
    end_distance = np.linalg.norm(_triangle_closest(p[steps], end[:, 0], end[:, 1], end[:, 2]) - p[steps], axis=1)
    front = (side > 0) | (not closed)
    needs[steps, faces] = front & ((height < 0.0) | (end_distance < thickness))
    # (decisions within rounding of a boundary are left out of both classes)
    clear_cut = (np.abs(height) > 1e-6) & (np.abs(end_distance - thickness) > 1e-6 * thickness) & (side != 0)
    must_hit = np.zeros(len(x), bool)
    np.logical_or.at(must_hit, steps, needs[steps, faces] & clear_cut)
    must_miss = np.isinf(t_lo).all(axis=1)
    return must_hit, must_miss, t_lo, t_hi, needs


def warp_crossing(collider, points0, points1, s0, s1, x, p):
    """moving_mesh_crossing for steps x -> p against ``collider`` moving linearly from points0 to
    points1 over the frame, the step running from frame parameter s0 to s1 (the swept-face BVH
    built over the frame, then refitted to the step, as the pipeline does).  Returns (hit, face)
    per step and the step's start and end points."""
    f32 = lambda a: wp.array(np.asarray(a, np.float32), dtype=wp.vec3)
    indices = wp.array(collider.triangles.reshape(-1), dtype=wp.int32)
    swept = SweptFaces(indices, f32(points0), f32(points1))
    pose = lambda s: (points0.astype(np.float32) * np.float32(1.0 - s) + points1.astype(np.float32) * np.float32(s))
    start, end = wp.Mesh(points=f32(pose(s0)), indices=indices), wp.Mesh(points=f32(pose(s1)), indices=indices)
    swept.refit(start.points, end.points)
    hit = wp.zeros(len(x), dtype=wp.int32)
    face = wp.zeros(len(x), dtype=wp.int32)
    wp.launch(_crossing, dim=len(x), inputs=[end.id, start.id, swept.bvh.id, int(collider.closed), THICKNESS, f32(x), f32(p)],
              outputs=[hit, face])
    return hit.numpy(), face.numpy(), pose(s0).astype(np.float64), pose(s1).astype(np.float64)


def check_against_reference(collider, points0, points1, x, p, s0=0.0, s1=1.0, min_hits=20, min_misses=20, samples=256):
    x, p = np.asarray(x, np.float32).astype(np.float64), np.asarray(p, np.float32).astype(np.float64)
    hit, face, start, end = warp_crossing(collider, points0, points1, s0, s1, x, p)
    tris = collider.triangles
    must_hit, must_miss, t_lo, t_hi, needs = reference(x, p, start[tris], end[tris], THICKNESS, collider.closed, samples)
    assert must_hit.sum() >= min_hits and must_miss.sum() >= min_misses, (must_hit.sum(), must_miss.sum())
    assert (must_hit | must_miss).mean() > 0.8  # (few steps too close to a boundary to call)
    dropped = np.flatnonzero(must_hit & (hit == 0))
    assert len(dropped) == 0, f"true hits dropped at steps {dropped[:10]}"
    spurious = np.flatnonzero(must_miss & (hit != 0))
    assert len(spurious) == 0, f"contacts where no face comes within the thickness: steps {spurious[:10]}"
    # The face reported is touched, and no face needing a correction is touched clearly earlier.
    for i in np.flatnonzero(must_hit):
        assert np.isfinite(t_lo[i, face[i]]), f"step {i}: face {face[i]} is never within the thickness"
        earliest = t_hi[i][needs[i]].min()
        assert t_lo[i, face[i]] <= earliest + 0.05, f"step {i}: face {face[i]} at {t_lo[i, face[i]]}, earliest {earliest}"
    return must_hit.sum(), must_miss.sum()


def _outside_sphere(rng, n, center, r_min, r_max):
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    return center + direction * rng.uniform(r_min, r_max, size=(n, 1))


@pytest.mark.parametrize("s0, s1", [(0.0, 1.0), (0.25, 0.5)])
def test_faces_moving_far_within_a_step_are_all_found(s0, s1):
    # An icosphere inflating from radius 0.2 to 1.0 while moving 0.3 along x: its faces move up to
    # 0.8, forty thicknesses, within the frame.  Steps start outside its start pose.
    vertices, faces = icosphere(1.0, 1)
    points0, points1 = 0.2 * vertices, 1.0 * vertices + [0.3, 0.0, 0.0]
    collider = MeshCollider(faces, lambda t: points0 if t < 0.5 else points1, thickness=THICKNESS)
    assert collider.closed
    rng = np.random.default_rng(7)
    start_radius = 0.2 + (0.8 * s0 if s0 else 0.0)
    x = _outside_sphere(rng, 160, 0.3 * s0 * np.array([1.0, 0.0, 0.0]), start_radius + 0.05, 1.4)
    p = x + rng.uniform(-0.6, 0.6, size=x.shape)
    check_against_reference(collider, points0, points1, x, p, s0, s1)


def test_thin_slivers_are_not_missed():
    # An open comb of 40 needles, each 1 long and 0.004 wide (aspect 250), rising 0.4 and shearing
    # while vertices come down through the comb between and onto the needles.
    points0, tris = [], []
    for k in range(40):
        y = -1.0 + 0.05 * k
        base = len(points0)
        points0 += [[-0.5, y, 0.0], [0.5, y, 0.0], [0.0, y + 0.004, 0.0]]
        tris.append([base, base + 1, base + 2])
    points0 = np.array(points0)
    points1 = points0 + [0.0, 0.0, 0.4]
    points1[:, 0] *= 1.1  # (and stretching along the needles: not a translation)
    collider = MeshCollider(np.array(tris), lambda t: points0 if t < 0.5 else points1, thickness=THICKNESS)
    assert not collider.closed
    rng = np.random.default_rng(3)
    x = np.column_stack([rng.uniform(-0.6, 0.6, 200), rng.uniform(-1.05, 1.05, 200), np.full(200, 0.3)])
    p = x + np.column_stack([rng.uniform(-0.02, 0.02, (200, 2)), np.full(200, -0.6)])
    check_against_reference(collider, points0, points1, x, p)


def test_vertices_grazing_at_the_thickness():
    # A cube whose top face (z = 0.5) stays in its plane while the cube widens by 20 %: vertices
    # sliding along x just inside the thickness over it are caught, just outside are not.
    vertices, faces = box([-0.5] * 3, [0.5] * 3)
    points0 = vertices
    points1 = vertices * [1.2, 1.2, 1.0]
    collider = MeshCollider(faces, lambda t: points0 if t < 0.5 else points1, thickness=THICKNESS)
    rng = np.random.default_rng(11)
    y = rng.uniform(-0.4, 0.4, 100)
    gap = np.where(np.arange(100) % 2 == 0, 0.99, 1.01) * THICKNESS
    x = np.column_stack([np.full(100, -0.45), y, 0.5 + gap])
    p = x + [0.9, 0.0, 0.0]
    hit, _, _, _ = warp_crossing(collider, points0, points1, 0.0, 1.0, x, p)
    np.testing.assert_array_equal(hit, (gap < THICKNESS).astype(np.int32))
    # (a Lipschitz bound between samples fine enough to tell 1.01 thicknesses from contact)
    check_against_reference(collider, points0, points1, x, p, min_hits=45, min_misses=45, samples=4096)


@pytest.mark.parametrize("s0, s1", [(0.0, 1.0), (0.5, 0.75)])
def test_a_paddle_rotating_fast_by_its_points_is_found(s0, s1):
    # A flat box turning 90 degrees about z within the frame, given by its points (linearly
    # interpolated in between, as the collider is), sweeping over vertices that barely move.
    half = np.array([1.0, 0.12, 0.3])
    vertices, faces = box(-half, half)
    points0, points1 = vertices, vertices @ rotation_z_matrix(np.pi / 2)[:3, :3] * 1.02
    collider = MeshCollider(faces, lambda t: points0 if t < 0.5 else points1, thickness=THICKNESS)
    rng = np.random.default_rng(5)
    pose = points0 * (1.0 - s0) + points1 * s0
    x = np.column_stack([rng.uniform(-1.1, 1.1, (400, 2)), rng.uniform(-0.35, 0.35, 400)])
    x = x[convex_depth(x, pose, faces) < -1.5 * THICKNESS][:300]
    p = x + rng.uniform(-0.05, 0.05, size=x.shape)
    check_against_reference(collider, points0, points1, x, p, s0, s1, min_hits=10)


def _run(pipeline, skin, frames):
    previous, results = None, []
    for f in range(frames):
        pipeline.begin_frame(None if f == 0 else f - 1, f)
        previous = pipeline.resolve_input(previous, skin).numpy().astype(np.float64)
        results.append(previous)
    return results


@pytest.mark.parametrize("substeps", [1, 4])
def test_a_sphere_inflating_through_a_sheet_within_a_frame_leaves_no_vertex_inside(substeps):
    # Radius 0.1 -> 1.0 in frame 1 (points moving 0.9, 45 thicknesses, in one step), centre 0.4
    # below the sheet, then still: every vertex it meets is pushed ahead, none is inside.
    skin = grid_sheet(25, 3.0)[0]
    vertices, faces = icosphere(1.0, 2)
    center = np.array([0.0, 0.0, -0.4])
    radius = lambda f: 0.1 if f < 1 else 1.0
    collider = MeshCollider(faces, lambda t: vertices * radius(t) + center, thickness=THICKNESS)
    results = _run(CollisionPipeline([collider], len(skin), substeps=substeps), skin, 4)
    met = np.linalg.norm(skin - center, axis=1) < 1.0
    assert met.sum() >= 20
    for f, out in enumerate(results):
        depth = convex_depth(out, vertices * radius(f) + center, faces)
        assert depth.max() < -THICKNESS * (1.0 - 1e-3), f"frame {f}: vertex {depth.argmax()} inside"
        if f >= 1:
            assert np.all(out[met, 2] > center[2]), f"frame {f}: a met vertex went to the far side"


@pytest.mark.parametrize("substeps", [1, 4, 16])
def test_a_paddle_rotating_by_its_points_never_lets_a_vertex_through(substeps):
    # The paddle of test_collision_continuous's rigid case, here moved by its points (breathing by
    # 2 % as it turns 90 degrees a frame): the vertex-triangle CCD path.
    skin = grid_sheet(17, 2.4)[0]
    half = np.array([1.0, 0.12, 0.3])
    vertices, faces = box(-half, half)
    pose = lambda f: vertices @ rotation_z_matrix(np.pi / 2 * f)[:3, :3] * (1.0 + 0.02 * (f % 2))
    collider = MeshCollider(faces, lambda t: pose(int(t)), thickness=THICKNESS, friction_static=10.0,
                            friction_kinetic=10.0)
    results = _run(CollisionPipeline([collider], len(skin), substeps=substeps), skin, 4)
    for f, out in enumerate(results):
        depth = convex_depth(out, pose(f), faces)
        assert depth.max() < -THICKNESS * (1.0 - 1e-3), f"frame {f}: vertex {depth.argmax()} inside"
    # The vertices the interpolated paddle sweeps over in frame 1 (inside it at some time of the
    # frame, sampled; away from the tips, which shrink to 0.71 of the arm half way) ride on its
    # front: in its frame, the arm along +x turns toward +y, the one along -x toward -y.
    inside_at = [convex_depth(skin, pose(0) * (1.0 - t) + pose(1) * t, faces) > 0.0 for t in np.linspace(0, 1, 201)]
    swept = np.any(inside_at, axis=0) & ~inside_at[0] & (np.linalg.norm(skin[:, :2], axis=1) < 0.6)
    assert swept.sum() >= 8
    local = results[1] @ rotation_z_matrix(np.pi / 2)[:3, :3].T
    assert np.all(local[swept, 1] * np.sign(local[swept, 0]) > 0.0), "a swept vertex is behind the paddle"
