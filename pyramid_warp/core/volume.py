"""The enclosed volume's gradient terms, per vertex: what the solver's volume term sums at run time
(``kernels.pyramid.volume_gradient``), built once at bind.

A polygon encloses the mean over its n fan triangulations (``core.topology.polygon_triangles``), so
its part of grad_i V at a corner i is a sum of cross products over the fan triangles at i.  A face
of three or four corners has a closed form with one cross product: relative to x_i, with b, c, d
the corners after it, a triangle gives b x c and a quad (b x c + c x d + b x d) / 2 =
(b + c) x (c + d) / 2, the mean of its two diagonals' fans.  Each term is a *wedge* (u, u2, v, v2)
of weight w, adding w (u + u2) x (v + v2) / 6 with -1 for an absent second corner; a polygon of five
corners or more gives one wedge (u, -1, v, -1) per fan triangle at the corner, weighted as the
triangle is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .topology import corners_along_faces, polygon_triangles, triangle_fans


@dataclass(frozen=True)
class VolumeWedges:
    """Per vertex (CSR over ``offsets``, (N + 1,) int32), its wedges: ``corners`` (W, 4) int32 and
    ``weights`` (W,) float64."""

    offsets: np.ndarray
    corners: np.ndarray
    weights: np.ndarray


def volume_wedges(num_points: int, face_vertex_counts, face_vertex_indices) -> VolumeWedges:
    """The wedges of every vertex of a polygon mesh, in the order of its faces."""
    counts = np.asarray(face_vertex_counts, dtype=np.int64).ravel()
    indices = np.asarray(face_vertex_indices).ravel().astype(np.int32)  # vertex ids: int32 like the wedges'
    corner, size = corners_along_faces(counts, indices)
    after, opposite, before = corner(1), corner(2), corner(-1)
    triangle, quad = size == 3, size == 4
    none = np.int32(-1)
    small = np.flatnonzero(triangle | quad)
    quad, after, opposite, before = quad[small], after[small], opposite[small], before[small]
    corners = np.stack([after, np.where(quad, opposite, none), np.where(quad, opposite, before),
                        np.where(quad, before, none)], axis=1)
    weights = np.where(quad, 0.5, 1.0)
    owner = indices[small]

    large = counts >= 5
    if large.any():
        in_large = np.repeat(large, counts)
        triangles, triangle_weights = polygon_triangles(counts[large], indices[in_large])
        fan_offsets, fan_pairs, fan_weights = triangle_fans(num_points, triangles, triangle_weights)
        absent = np.full(len(fan_pairs), none)
        corners = np.concatenate([corners, np.stack([fan_pairs[:, 0], absent, fan_pairs[:, 1], absent], axis=1)])
        weights = np.concatenate([weights, fan_weights])
        owner = np.concatenate([owner, np.repeat(np.arange(num_points, dtype=np.int32), np.diff(fan_offsets))])

    order = np.argsort(owner, kind="stable")
    offsets = np.zeros(num_points + 1, dtype=np.int32)
    offsets[1:] = np.cumsum(np.bincount(owner, minlength=num_points))
    return VolumeWedges(offsets=offsets, corners=corners[order], weights=weights[order])
