"""Hinges of a mesh (interior edges with a face on each side) for the bending constraint,
computed once at bind from the rest pose (float64).

A polygon's bend does not depend on where its corner list starts.  Across an edge (a, b) shared by
two faces, each face's wing is the midpoint of its corners next to the edge: the one after b and
the one before a (the far edge of a quad, the same corner twice on a triangle).  Both follow the
winding, never the first corner, and reversing the winding swaps them, so one hinge an edge
measures the bend whatever the listing; a triangle mesh has exactly the hinges of its edges with
its own corners as wings.  A polygon's own fold (a quad's twist about a diagonal) is left to the
pyramid coordinates, which hold each vertex's height over its ring.

A wing's two corners share its move: the projection's Gauss-Newton step is the least displacement
of the mesh's own vertices (``kernels/bending.py``), each wing corner taking half the wing's
gradient.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: A hinge's corners: the edge a, b, then each wing as two corners (its midpoint is the wing).
CORNERS = 6


@dataclass(frozen=True)
class Hinges:
    """The hinges of a mesh, each an edge with two consistently wound wings.

    Attributes:
        vertices: (H, 6) int32: edge a, b (a < b), then wing c as (c, c2) of triangle (a, b, c) and
            wing d as (d, d2) of triangle (b, a, d); a wing is the midpoint of its two corners, one
            vertex given twice where the wing is a corner of its own (a triangle's), in an order
            that does not depend on the listing.
        rest_angle: (H,) signed bend angle at rest (:func:`hinge_angles`).
        sensitivity: (H,) |d angle / d vertices|^2 at rest over its median on the mesh: how much a
            hinge's angle moves per unit of displacement (thin triangles turn fast), relative to a
            typical hinge of the same mesh.
        offsets, hinge, role: per vertex (CSR over ``offsets``), the hinges it belongs to and which
            of the six corners it is there (a wing vertex given twice has one slot, at the first).
        corner_slot: (6 H,) the slot of corner m of hinge h at 6 h + m, -1 for the repeat of a wing
            vertex given twice (the inverse of hinge, role).
    """

    vertices: np.ndarray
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
    starts = np.concatenate(([0], np.cumsum(counts)[:-1]))
    face = np.repeat(np.arange(len(counts)), counts)
    local = np.arange(len(indices)) - starts[face]
    size = counts[face]

    def corner(offset):
        """The vertex ``offset`` corners along each corner's face."""
        return indices[starts[face] + (local + offset) % size]

    vertices = _edge_hinges(n, corner(0), corner(1), corner(2), corner(-1))
    angle, gradients, valid = _angles_and_gradients(rest, vertices)
    vertices, angle, gradients = vertices[valid], angle[valid], gradients[valid]
    grad2 = np.einsum("hmk,hmk->h", gradients, gradients)
    sensitivity = grad2 / np.median(grad2) if grad2.size else grad2

    repeat = np.zeros(vertices.shape, dtype=bool)
    repeat[:, 3] = vertices[:, 3] == vertices[:, 2]
    repeat[:, 5] = vertices[:, 5] == vertices[:, 4]
    flat = vertices.ravel()
    present = np.flatnonzero(~repeat.ravel())
    slots = present[np.argsort(flat[present], kind="stable")]
    offsets = np.concatenate([[0], np.cumsum(np.bincount(flat[present], minlength=n))])
    corner_slot = np.full(flat.size, -1, dtype=np.int32)
    corner_slot[slots] = np.arange(slots.size)
    return Hinges(vertices=vertices.astype(np.int32), rest_angle=angle, sensitivity=sensitivity,
                  offsets=offsets.astype(np.int32), hinge=(slots // CORNERS).astype(np.int32),
                  role=(slots % CORNERS).astype(np.int32), corner_slot=corner_slot)


def _edge_hinges(n: int, start, end, after, before) -> np.ndarray:
    """One hinge across each edge shared by two faces wound against each other: per half-edge
    (start -> end) its face's wing is the midpoint of ``after`` (the corner after end) and
    ``before`` (the one before start), the pair written smaller vertex first; each hinge written
    with a < b, the hinges sorted (neither depends on the listing)."""
    key = np.minimum(start, end) * (n + 1) + np.maximum(start, end)
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    pair = np.flatnonzero(sorted_key[1:] == sorted_key[:-1])
    # An edge used by three or more faces has runs longer than two: not a hinge.
    pair = pair[~np.isin(pair - 1, pair) & ~np.isin(pair + 1, pair)]
    first, second = order[pair], order[pair + 1]
    consistent = start[first] == end[second]
    first, second = first[consistent], second[consistent]
    # The face whose half-edge runs a -> b (a < b) holds wing c, the other wing d.
    swap = start[first] > end[first]
    first, second = np.where(swap, second, first), np.where(swap, first, second)

    def wing(corners):
        return np.minimum(after[corners], before[corners]), np.maximum(after[corners], before[corners])

    hinges = np.stack([start[first], end[first], *wing(first), *wing(second)], axis=1)
    return np.unique(hinges, axis=0).reshape(-1, CORNERS)


def hinge_angles(points, vertices: np.ndarray) -> np.ndarray:
    """Signed bend angle of each hinge (the convention of ``kernels/bending.py``): 0 when flat."""
    return _angles_and_gradients(np.asarray(points, dtype=np.float64), np.asarray(vertices))[0]


def hinge_angle_gradients(points, vertices: np.ndarray) -> np.ndarray:
    """(H, 6, 3) derivative of each hinge's angle with respect to the vertex at each of its six
    corners (a wing vertex given twice has all of it at its first corner, zero at the repeat)."""
    return _angles_and_gradients(np.asarray(points, dtype=np.float64), np.asarray(vertices))[1]


def _angles_and_gradients(points: np.ndarray, vertices: np.ndarray):
    a, b = points[vertices[:, 0]], points[vertices[:, 1]]
    c = 0.5 * (points[vertices[:, 2]] + points[vertices[:, 3]])
    d = 0.5 * (points[vertices[:, 4]] + points[vertices[:, 5]])
    edge = b - a
    length = np.linalg.norm(edge, axis=1)
    n1, n2 = np.cross(edge, c - a), np.cross(d - a, edge)
    q1, q2 = np.einsum("ij,ij->i", n1, n1), np.einsum("ij,ij->i", n2, n2)
    valid = (length > 0.0) & (q1 > 1e-24 * length ** 4) & (q2 > 1e-24 * length ** 4)
    length, q1, q2 = (np.where(valid, v, 1.0) for v in (length, q1, q2))
    unit = edge / length[:, None]
    m1, m2 = n1 / np.sqrt(q1)[:, None], n2 / np.sqrt(q2)[:, None]
    angle = np.arctan2(np.einsum("ij,ij->i", np.cross(m2, m1), unit), np.einsum("ij,ij->i", m1, m2))
    along = lambda p, q: np.einsum("ij,ij->i", p - q, unit)[:, None]
    gc = 0.5 * n1 * (length / q1)[:, None]  # per wing corner: half the wing's derivative
    gd = 0.5 * n2 * (length / q2)[:, None]
    ga = n1 * along(c, b) / q1[:, None] + n2 * along(d, b) / q2[:, None]
    gb = -(n1 * along(c, a) / q1[:, None] + n2 * along(d, a) / q2[:, None])
    single_c = (vertices[:, 3] == vertices[:, 2])[:, None]
    single_d = (vertices[:, 5] == vertices[:, 4])[:, None]
    gradients = [ga, gb, np.where(single_c, 2.0 * gc, gc), np.where(single_c, 0.0, gc),
                 np.where(single_d, 2.0 * gd, gd), np.where(single_d, 0.0, gd)]
    return np.where(valid, angle, 0.0), np.stack(gradients, axis=1), valid
