"""Small procedural test meshes (numpy only) in USD's polygon layout: (points, counts, indices)."""

import numpy as np
import trimesh

from pyramid_warp import scenes


def icosphere(subdivisions=2, radius=1.0):
    m = trimesh.creation.icosphere(subdivisions, radius=radius)
    return m.vertices.copy(), np.full(len(m.faces), 3), m.faces.ravel().copy()


def bumpy_grid(n=8, quads=False, size=1.0):
    """Open n x n grid with a smooth bump: boundary, valence-2 (quads) or valence-2/3 (triangles) corners."""
    x, y = np.meshgrid(np.linspace(0.0, size, n), np.linspace(0.0, size, n))
    z = 0.15 * size * np.sin(3.0 * x / size) * np.cos(2.0 * y / size)
    points = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    counts, indices = [], []
    for i in range(n - 1):
        for j in range(n - 1):
            a = i * n + j
            if quads:
                counts.append(4)
                indices += [a, a + 1, a + n + 1, a + n]
            else:
                counts += [3, 3]
                indices += [a, a + 1, a + n + 1, a, a + n + 1, a + n]
    return points, np.array(counts), np.array(indices)


def quad_sphere(n=6):
    """Closed all-quad mesh (a subdivided cube pushed to a sphere): valence-3 corners, valence 4 elsewhere."""
    points, counts, indices = _cube_quads(n)
    return points / np.linalg.norm(points, axis=1, keepdims=True), counts, indices


def _cube_quads(n):
    verts = {}
    pts = []
    faces = []

    def vid(p):
        key = tuple(np.round(p, 9))
        if key not in verts:
            verts[key] = len(pts)
            pts.append(p)
        return verts[key]

    t = np.linspace(-1.0, 1.0, n + 1)
    for axis in range(3):
        for sign in (-1.0, 1.0):
            u_axis, v_axis = [a for a in range(3) if a != axis]
            for i in range(n):
                for j in range(n):
                    quad = []
                    for du, dv in ((0, 0), (1, 0), (1, 1), (0, 1)):
                        p = np.zeros(3)
                        p[axis] = sign
                        p[u_axis] = t[i + du]
                        p[v_axis] = t[j + dv]
                        quad.append(vid(p))
                    # Outward winding on every face.
                    normal = np.zeros(3)
                    normal[axis] = sign
                    a, b, c = (np.array(pts[q]) for q in quad[:3])
                    if np.dot(np.cross(b - a, c - a), normal) < 0:
                        quad = quad[::-1]
                    faces.append(quad)
    return np.array(pts), np.full(len(faces), 4), np.array(faces).ravel()


def mixed_cone(segments=20, height=1.0):
    """A closed cone mixing triangles and quads: a band of quads, then triangle fans to an apex and
    to a base centre, both of valence `segments` (>= 12)."""
    ang = np.linspace(0.0, 2.0 * np.pi, segments, endpoint=False)
    ring_lo = np.stack([np.cos(ang), np.sin(ang), np.zeros(segments)], 1)
    ring_hi = np.stack([0.6 * np.cos(ang), 0.6 * np.sin(ang), np.full(segments, 0.5 * height)], 1)
    apex = np.array([[0.0, 0.0, height]])
    base = np.array([[0.0, 0.0, 0.0]])
    points = np.concatenate([ring_lo, ring_hi, apex, base])
    lo, hi, top, bottom = 0, segments, 2 * segments, 2 * segments + 1
    counts, indices = [], []
    for s in range(segments):
        t = (s + 1) % segments
        counts.append(4)
        indices += [lo + s, lo + t, hi + t, hi + s]
        counts.append(3)
        indices += [hi + s, hi + t, top]
        counts.append(3)
        indices += [lo + t, lo + s, bottom]
    return points, np.array(counts), np.array(indices)


def tube(rings=40, segments=32, length=4.0, radius=0.5):
    """Open quad cylinder along x (two boundary loops)."""
    return scenes.tube_mesh(rings, segments, length, radius, capped=False)


def diagonal(points):
    points = np.asarray(points)
    return float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))


def random_rotation(rng):
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    return q * np.sign(np.linalg.det(q))


def pyramid_config(**settings):
    """Solver settings for the tests of the pyramid iteration's mechanics: the pyramid, attraction
    and stiffness terms only (the float64 reference has no edge-strain, bending or volume term) and
    the absolute heights the tests name unless they ask otherwise; the production defaults (edge
    strain, bending and volume on, the "auto" height mode) are tested on the characters in
    test_quality.py, the bending term in test_bending.py."""
    import pyramid_warp as pw

    base = {"edge_strain_weight": 0.0, "bending_weight": 0.0, "volume_weight": 0.0, "height_mode": "absolute"}
    return pw.SolverConfig(**{**base, **settings})


def split_icosphere(subdivisions=2):
    """An icosphere with its vertices split along a seam, as glTF exports do for UVs:
    (points, counts, indices, whole points, copies), the copies of ``copies`` appended at the end."""
    points, counts, indices = icosphere(subdivisions)
    tris = indices.reshape(-1, 3)
    seam_faces = points[tris].mean(axis=1)[:, 0] > 0.0
    copies = np.unique(tris[seam_faces])
    remap = np.arange(len(points))
    remap[copies] = len(points) + np.arange(copies.size)
    split = np.where(seam_faces[:, None], remap[tris], tris).ravel()
    return np.concatenate([points, points[copies]]), counts, split, points, copies


def polygon_sphere(subdivisions=2, seed=0):
    """A closed mesh of triangles, quads, pentagons and hexagons: an icosphere whose triangles are
    merged, in a seeded random order, into neighbouring faces of up to six corners."""
    points, _, indices = icosphere(subdivisions)
    faces = [list(t) for t in indices.reshape(-1, 3)]
    alive = [True] * len(faces)
    face_of_edge = {(a, b): f for f, face in enumerate(faces) for a, b in zip(face, face[1:] + face[:1])}
    rng = np.random.default_rng(seed)
    for f in rng.permutation(len(faces)):
        face = faces[f]
        if not alive[f] or len(face) != 3:
            continue
        for a, b in zip(face, face[1:] + face[:1]):
            g = face_of_edge.get((b, a))
            if g is None or not alive[g] or len(faces[g]) >= 6 or (len(faces[g]) >= 5 and rng.random() < 0.5):
                continue
            corner = next(v for v in face if v not in (a, b))
            other = faces[g]
            if corner in other:
                continue
            other.insert(other.index(b) + 1, corner)  # the triangle's third corner between b and a
            alive[f] = False
            face_of_edge.update({(x, y): g for x, y in zip(other, other[1:] + other[:1])})
            break
    kept = [face for face, keep in zip(faces, alive) if keep]
    return points, np.array([len(face) for face in kept]), np.array([v for face in kept for v in face])


def bunny():
    """Warp's Stanford bunny (a closed triangle mesh of 6102 points, from warp's example assets)."""
    import os

    import warp as wp
    from pxr import Usd, UsdGeom

    path = os.path.join(os.path.dirname(wp.__file__), "examples", "assets", "bunny.usd")
    if not os.path.isfile(path):  # a trimmed Warp install (the GPU machine's bundle) ships no examples
        import pytest

        pytest.skip(f"Warp's example bunny is not installed (looked at {path})")
    stage = Usd.Stage.Open(path)  # kept while the prim is read
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/root/bunny"))
    return (np.array(mesh.GetPointsAttr().Get(), np.float64), np.array(mesh.GetFaceVertexCountsAttr().Get()),
            np.array(mesh.GetFaceVertexIndicesAttr().Get()))


def rotated_corners(counts, indices, seed=0):
    """Every face's corner list started from a random corner (the same winding, the same surface)."""
    rng = np.random.default_rng(seed)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    shift = rng.integers(0, np.asarray(counts))
    local = np.arange(len(indices)) - np.repeat(starts, counts)
    return np.asarray(indices)[np.repeat(starts, counts) + (local + np.repeat(shift, counts)) % np.repeat(counts, counts)]


def reversed_winding(counts, indices):
    """Every face's winding reversed, keeping its first corner (how a leftHanded mesh lists the
    faces of its right-handed twin)."""
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    local = np.arange(len(indices)) - np.repeat(starts, counts)
    return np.asarray(indices)[np.repeat(starts, counts) + (-local) % np.repeat(counts, counts)]


def joint_bend(points, angle=0.8):
    """The half of the mesh beyond the middle of x turned about z, blended in over a quarter of its
    length like a skinned joint."""
    x = points[:, 0]
    lo, hi = x.min(), x.max()
    blend = np.clip((x - 0.5 * (lo + hi)) / (0.5 * (hi - lo)), 0.0, 1.0)
    theta = angle * blend * blend * (3.0 - 2.0 * blend)
    c, s = np.cos(theta), np.sin(theta)
    out = points.copy()
    out[:, 0] = c * points[:, 0] - s * points[:, 1]
    out[:, 1] = s * points[:, 0] + c * points[:, 1]
    return out
