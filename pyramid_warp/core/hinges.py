"""Hinges of a mesh (interior edges with their two triangles) for the bending constraint, computed
once at bind from the rest pose (float64)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Hinges:
    """Every edge shared by exactly two consistently wound triangles of the triangulation.

    Attributes:
        vertices: (H, 4) int32: edge a, b, then the wings c (triangle a, b, c) and d (triangle b, a, d).
        rest_angle: (H,) signed bend angle at rest (:func:`hinge_angles`).
        sensitivity: (H,) |d angle / d corners|^2 at rest over its median on the mesh: how much a
            hinge's angle moves per unit of displacement (thin triangles turn fast), relative to a
            typical hinge of the same mesh.
        offsets, hinge, role: per vertex (CSR over ``offsets``), the hinges it belongs to and which
            of the four corners it is there.
        corner_slot: (4 H,) the slot of corner m of hinge h at 4 h + m (the inverse of hinge, role).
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


def build_hinges(triangles: np.ndarray, rest_points: np.ndarray) -> Hinges:
    """The hinges of a triangulation (``Topology.triangles``) at ``rest_points``.  Edges on an open
    boundary, edges of more than two triangles, edges wound the same way by both triangles and
    hinges with a collapsed rest triangle are left out."""
    rest = np.asarray(rest_points, dtype=np.float64)
    n = len(rest)
    tri = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    directed = np.stack([tri, np.roll(tri, -1, axis=1)], axis=2).reshape(-1, 2)
    wing = np.roll(tri, -2, axis=1).reshape(-1)  # the corner opposite each directed edge
    key = np.minimum(directed[:, 0], directed[:, 1]) * (n + 1) + np.maximum(directed[:, 0], directed[:, 1])
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    pair = np.flatnonzero(sorted_key[1:] == sorted_key[:-1])
    # An edge used by three or more triangles has runs longer than two: not a hinge.
    pair = pair[~np.isin(pair - 1, pair) & ~np.isin(pair + 1, pair)]
    first, second = order[pair], order[pair + 1]
    consistent = directed[first, 0] == directed[second, 1]
    first, second = first[consistent], second[consistent]
    vertices = np.stack([directed[first, 0], directed[first, 1], wing[first], wing[second]], axis=1)

    angle, gradients, valid = _angles_and_gradients(rest, vertices)
    vertices, angle, gradients = vertices[valid], angle[valid], gradients[valid]
    grad2 = np.einsum("hmk,hmk->h", gradients, gradients)
    sensitivity = grad2 / np.median(grad2) if grad2.size else grad2

    flat = vertices.ravel()
    slots = np.argsort(flat, kind="stable")
    offsets = np.concatenate([[0], np.cumsum(np.bincount(flat, minlength=n))])
    corner_slot = np.empty(flat.size, dtype=np.int32)
    corner_slot[slots] = np.arange(flat.size)
    return Hinges(vertices=vertices.astype(np.int32), rest_angle=angle, sensitivity=sensitivity,
                  offsets=offsets.astype(np.int32), hinge=(slots // 4).astype(np.int32),
                  role=(slots % 4).astype(np.int32), corner_slot=corner_slot)


def hinge_angles(points, vertices: np.ndarray) -> np.ndarray:
    """Signed bend angle of each hinge (the convention of ``kernels/bending.py``): 0 when flat."""
    return _angles_and_gradients(np.asarray(points, dtype=np.float64), np.asarray(vertices))[0]


def hinge_angle_gradients(points, vertices: np.ndarray) -> np.ndarray:
    """(H, 4, 3) derivative of each hinge's angle with respect to its four corners."""
    return _angles_and_gradients(np.asarray(points, dtype=np.float64), np.asarray(vertices))[1]


def _angles_and_gradients(points: np.ndarray, vertices: np.ndarray):
    a, b, c, d = (points[vertices[:, m]] for m in range(4))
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
    gc = n1 * (length / q1)[:, None]
    gd = n2 * (length / q2)[:, None]
    ga = n1 * along(c, b) / q1[:, None] + n2 * along(d, b) / q2[:, None]
    gb = -(n1 * along(c, a) / q1[:, None] + n2 * along(d, a) / q2[:, None])
    return np.where(valid, angle, 0.0), np.stack([ga, gb, gc, gd], axis=1), valid
