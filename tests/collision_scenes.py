"""Generated collision scenes and an independent inside test (numpy only), shared by the
tests/test_collision_*.py files."""

import numpy as np
import trimesh

from pyramid_warp import scenes


def grid_sheet(n=21, size=2.0):
    """An n x n quad grid in the plane z = 0, centred on the origin: (points, counts, indices)."""
    return scenes.grid_sheet(n - 1, size, plane="xy")


def tube(rings=16, segments=24, radius=1.0, length=3.0):
    """An open cylinder of quads along x, centred on the origin: (points, counts, indices)."""
    points, counts, indices = scenes.tube_mesh(rings, segments, length, radius, capped=False)
    return points - [0.5 * length, 0.0, 0.0], counts, indices


def icosphere(radius=0.5, subdivisions=2):
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def box(lower, upper):
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    m = trimesh.creation.box(extents=upper - lower)
    return np.asarray(m.vertices) + 0.5 * (lower + upper), np.asarray(m.faces, dtype=np.int64)


def convex_depth(points, vertices, faces):
    """Signed depth of each point inside a convex polytope given by its triangles: the smallest
    distance to a face plane, positive inside.  Written from the face planes only (no Warp, no
    winding assumption: each plane is oriented away from the centroid)."""
    v0, v1, v2 = (vertices[faces[:, k]] for k in range(3))
    normals = np.cross(v1 - v0, v2 - v0)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    centroid = vertices.mean(axis=0)
    outward = np.sign(np.einsum("ij,ij->i", normals, v0 - centroid))[:, None] * normals
    # distance below each plane (positive on the inner side), minimum over planes
    below = np.einsum("fj,fj->f", outward, v0)[None, :] - points @ outward.T
    return below.min(axis=1)


def inscribed_radius(vertices, faces, center):
    """Radius of the largest ball around ``center`` inside the convex polytope."""
    return float(convex_depth(np.asarray(center, float)[None, :], vertices, faces)[0])


def capsule_depth(points, a, b, radius):
    """Depth of each point inside the capsule (a, b, radius), positive inside."""
    ab = b - a
    t = np.clip(((points - a) @ ab) / max(ab @ ab, 1e-300), 0.0, 1.0)
    return radius - np.linalg.norm(points - (a + t[:, None] * ab), axis=1)


def closed_body(radius=1.5, subdivisions=2):
    """A closed skin (an icosphere): (points, counts, indices)."""
    vertices, faces = icosphere(radius, subdivisions)
    return vertices, np.full(len(faces), 3), faces.ravel()


def translation(offset):
    """A 4x4 row-vector (USD) transform moving by ``offset``."""
    m = np.eye(4)
    m[3, :3] = offset
    return m


def rotation_z_matrix(angle, offset=(0.0, 0.0, 0.0)):
    """A 4x4 row-vector (USD) transform rotating about z by ``angle``, then moving by ``offset``."""
    c, s = np.cos(angle), np.sin(angle)
    m = np.eye(4)
    m[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T
    m[3, :3] = offset
    return m


def first_entry(points, direction, depth, length, steps=1000, margin=1e-6):
    """Where each point's line ``point - s * direction`` (s in [0, length]) first enters the shape
    with signed ``depth`` (positive inside) by more than ``margin``, found by sampling and
    bisection, or NaN where it never does (or starts inside)."""
    s = np.linspace(0.0, length, steps)
    samples = points[:, None, :] - s[None, :, None] * direction[None, None, :]
    inside = (depth(samples.reshape(-1, 3)) > margin).reshape(len(points), steps)
    first = np.argmax(inside, axis=1)
    found = inside.any(axis=1) & (first > 0)
    lo, hi = s[np.maximum(first - 1, 0)], s[first]
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        into = depth(points - mid[:, None] * direction[None, :]) > margin
        lo, hi = np.where(into, lo, mid), np.where(into, mid, hi)
    entry = points - hi[:, None] * direction[None, :]
    entry[~found] = np.nan
    return entry
