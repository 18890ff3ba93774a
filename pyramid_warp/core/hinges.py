"""Hinges of a mesh (interior edges with a triangle on each side) for the bending constraint,
computed once at bind from the rest pose (float64).

A polygon's bend does not depend on where its corner list starts: every fan triangulation of a
polygon is used alike.  Inside a polygon of n corners, the diagonals of the fan from each corner
are hinges with a share of 1/n (a quad's two diagonals, half each).  Across an edge shared by two
faces, each face's wing is the corner after the edge or the one before it (the ears at the edge,
the same corner on a triangle), both alike: the hinge of the two "after" wings and the hinge of
the two "before" wings, half each, one hinge of share 1 between two triangles.  Both choices
follow the winding, never the first corner, so a rotated corner list gives the same hinges; a
triangle mesh has exactly the hinges of its edges.

Cheaper sets (one hinge an edge, with midpoint or corner wings; no diagonals) are as invariant,
but the plain sweep reaches its fixed point at fewer poses with them: a hinge held far outside its
band makes the Gauss-Newton projection push outward, where the rest of the sweep already expands
(docs/invariance.md, "Hinges and convergence").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .topology import corners_along_faces

#: Hinges measured at once at bind (their float64 temporaries, about 1.5 MB each, stay in cache).
MEASURE_BLOCK = 1 << 16


@dataclass(frozen=True)
class Hinges:
    """The hinges of a mesh, each an edge with two consistently wound wings.

    Attributes:
        vertices: (H, 4) int32: edge a, b, then the wings c (triangle a, b, c) and d (triangle b, a, d),
            with a < b.
        share: (H,) the hinge's part of the bend it measures (1 for an edge between two triangles;
            see the module docstring), a factor of its weight.
        rest_angle: (H,) signed bend angle at rest (:func:`hinge_angles`).
        sensitivity: (H,) |d angle / d vertices|^2 at rest over its median on the mesh: how much a
            hinge's angle moves per unit of displacement (thin triangles turn fast), relative to a
            typical hinge of the same mesh.
        offsets, hinge, role: per vertex (CSR over ``offsets``), the hinges it belongs to and which
            of the four corners it is there.
        corner_slot: (4 H,) the slot of corner m of hinge h at 4 h + m (the inverse of hinge, role).
    """

    vertices: np.ndarray
    share: np.ndarray
    rest_angle: np.ndarray
    sensitivity: np.ndarray
    offsets: np.ndarray
    hinge: np.ndarray
    role: np.ndarray
    corner_slot: np.ndarray

    @property
    def count(self) -> int:
        return len(self.vertices)


def build_hinges(face_vertex_counts, face_vertex_indices, rest_points: np.ndarray) -> Hinges:
    """The hinges of a polygon mesh (``Topology.face_vertex_counts`` / ``face_vertex_indices``) at
    ``rest_points``.  Edges on an open boundary, edges of more than two faces, edges wound the same
    way by both faces and hinges with a collapsed rest triangle are left out."""
    rest = np.asarray(rest_points, dtype=np.float64)
    n = len(rest)
    counts = np.asarray(face_vertex_counts, dtype=np.int64).ravel()
    indices = np.asarray(face_vertex_indices, dtype=np.int64).ravel()
    corner, _ = corners_along_faces(counts, indices)
    edge_hinges = _edge_hinges(n, corner(0), corner(1), corner(2), corner(-1))
    inner_hinges = _diagonal_hinges(counts, indices)
    vertices, share = _merge(np.concatenate([edge_hinges[0], inner_hinges[0]]),
                             np.concatenate([edge_hinges[1], inner_hinges[1]]))
    # In blocks that stay in cache: the whole mesh's (H, 3) temporaries make it memory-bound.
    blocks = [_angles_and_sensitivities(rest, vertices[start:start + MEASURE_BLOCK])
              for start in range(0, max(len(vertices), 1), MEASURE_BLOCK)]
    angle, grad2, valid = (np.concatenate(parts) for parts in zip(*blocks))
    vertices, share, angle, grad2 = vertices[valid], share[valid], angle[valid], grad2[valid]
    sensitivity = grad2 / np.median(grad2) if grad2.size else grad2

    flat = vertices.ravel()
    slots = np.argsort(flat, kind="stable")
    offsets = np.concatenate([[0], np.cumsum(np.bincount(flat, minlength=n))])
    corner_slot = np.empty(flat.size, dtype=np.int32)
    corner_slot[slots] = np.arange(flat.size)
    return Hinges(vertices=vertices.astype(np.int32), share=share, rest_angle=angle, sensitivity=sensitivity,
                  offsets=offsets.astype(np.int32), hinge=(slots // 4).astype(np.int32),
                  role=(slots % 4).astype(np.int32), corner_slot=corner_slot)


def _edge_hinges(n: int, start, end, after, before):
    """Hinges (a, b, c, d) across the edges shared by two faces wound against each other: per
    half-edge (start -> end) its face's wings ``after`` (the corner after end) and ``before`` (the
    one before start); the two faces' "after" wings make one hinge, their "before" wings another,
    half each."""
    key = np.minimum(start, end) * (n + 1) + np.maximum(start, end)
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    pair = np.flatnonzero(sorted_key[1:] == sorted_key[:-1])
    # An edge used by three or more faces has runs longer than two: not a hinge.
    pair = pair[~np.isin(pair - 1, pair) & ~np.isin(pair + 1, pair)]
    first, second = order[pair], order[pair + 1]
    consistent = start[first] == end[second]
    first, second = first[consistent], second[consistent]
    a, b = start[first], end[first]
    hinges = np.concatenate([np.stack([a, b, after[first], after[second]], axis=1),
                             np.stack([a, b, before[first], before[second]], axis=1)])
    return hinges, np.full(len(hinges), 0.5)


def _diagonal_hinges(counts, indices):
    """Hinges inside polygons of four corners or more: for the fan from every corner k, each of its
    diagonals (k, k + j) between the triangles (k, k + j - 1, k + j) and (k, k + j, k + j + 1), with
    a share of 1 / n."""
    starts = np.concatenate(([0], np.cumsum(counts)[:-1]))
    per_face = np.where(counts >= 4, counts * (counts - 3), 0)
    if not per_face.any():
        return np.zeros((0, 4), dtype=np.int64), np.zeros(0)
    face = np.repeat(np.arange(len(counts)), per_face)
    m = np.arange(per_face.sum()) - np.repeat(np.cumsum(per_face) - per_face, per_face)
    size = counts[face]
    k, j = m // (size - 3), m % (size - 3) + 2

    def at(offset):
        return indices[starts[face] + (k + offset) % size]

    hinges = np.stack([at(j), at(0), at(j - 1), at(j + 1)], axis=1)
    return hinges, 1.0 / size


def _merge(vertices: np.ndarray, share: np.ndarray):
    """Each hinge written with a < b (its mirror (b, a, d, c) is the same hinge), and the copies of
    one hinge merged into one, their shares summed (a quad's diagonal from either end, the one
    hinge between two triangles); sorted by corners, so the order does not depend on the listing."""
    mirror = vertices[:, 0] > vertices[:, 1]
    vertices = np.where(mirror[:, None], vertices[:, [1, 0, 3, 2]], vertices).astype(np.int64)
    if not len(vertices):
        return vertices.reshape(0, 4), share
    n = int(vertices.max()) + 1  # rows by (a, b), then (c, d): np.unique(axis=0) is far slower
    order = np.lexsort((vertices[:, 2] * n + vertices[:, 3], vertices[:, 0] * n + vertices[:, 1]))
    rows = vertices[order]
    head = np.concatenate([[True], np.any(rows[1:] != rows[:-1], axis=1)])
    group = np.cumsum(head) - 1
    return rows[head], np.bincount(group, weights=share[order], minlength=int(head.sum()))


def hinge_angles(points, vertices: np.ndarray) -> np.ndarray:
    """Signed bend angle of each hinge (the convention of ``kernels/bending.py``): 0 when flat."""
    return _angles_and_sensitivities(np.asarray(points, dtype=np.float64), np.asarray(vertices))[0]


def hinge_angle_gradients(points, vertices: np.ndarray) -> np.ndarray:
    """(H, 4, 3) derivative of each hinge's angle with respect to its four corners (Bridson et al.
    2003; the hinge kernel's)."""
    points = np.asarray(points, dtype=np.float64)
    a, b, c, d = (points[np.asarray(vertices)[:, m]] for m in range(4))
    edge = b - a
    length = np.linalg.norm(edge, axis=1)
    n1, n2 = np.cross(edge, c - a), np.cross(d - a, edge)
    q1, q2 = np.einsum("ij,ij->i", n1, n1), np.einsum("ij,ij->i", n2, n2)
    length, q1, q2 = (np.where(v > 0.0, v, 1.0) for v in (length, q1, q2))
    unit = edge / length[:, None]
    along = lambda p, q: np.einsum("ij,ij->i", p - q, unit)[:, None]
    gc = n1 * (length / q1)[:, None]
    gd = n2 * (length / q2)[:, None]
    ga = n1 * along(c, b) / q1[:, None] + n2 * along(d, b) / q2[:, None]
    gb = -(n1 * along(c, a) / q1[:, None] + n2 * along(d, a) / q2[:, None])
    return np.stack([ga, gb, gc, gd], axis=1)


def _angles_and_sensitivities(points: np.ndarray, vertices: np.ndarray):
    """Each hinge's angle, |d angle / d corners|^2 (of :func:`hinge_angle_gradients`) and validity (no
    collapsed edge or triangle), without the (H, 4, 3) gradients a million-vertex bind cannot afford
    to stack."""
    a = points[vertices[:, 0]]
    edge, wing_c, wing_d = (points[vertices[:, m]] - a for m in (1, 2, 3))
    n1, n2 = _cross(edge, wing_c), _cross(wing_d, edge)
    length2 = _dot(edge, edge)
    q1, q2 = _dot(n1, n1), _dot(n2, n2)
    valid = (length2 > 0.0) & (q1 > 1e-24 * length2 ** 2) & (q2 > 1e-24 * length2 ** 2)
    length2, q1, q2 = (np.where(valid, v, 1.0) for v in (length2, q1, q2))
    length = np.sqrt(length2)
    # atan2 of the angle's sine and cosine, both scaled by |n1| |n2| |e|.
    angle = np.arctan2(_dot(_cross(n2, n1), edge), length * _dot(n1, n2))
    # g_c = n1 |e| / q1 and g_d = n2 |e| / q2; g_a and g_b combine n1 / q1 and n2 / q2 by the wings'
    # positions along e (|n1|^2 = q1, |n2|^2 = q2, their dot product the cross terms').
    c_along, d_along = _dot(wing_c, edge) / length, _dot(wing_d, edge) / length
    coupling = 2.0 * _dot(n1, n2) / (q1 * q2)
    ga2 = (c_along - length) ** 2 / q1 + (d_along - length) ** 2 / q2 + (c_along - length) * (d_along - length) * coupling
    gb2 = c_along ** 2 / q1 + d_along ** 2 / q2 + c_along * d_along * coupling
    grad2 = ga2 + gb2 + length2 / q1 + length2 / q2
    return np.where(valid, angle, 0.0), np.where(valid, grad2, 0.0), valid


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]
