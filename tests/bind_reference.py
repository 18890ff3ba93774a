"""The bind in NumPy, every vertex and hinge at once (float64): the reference the bind kernels
(``kernels/bind.py``) are tested against, in the kernels' order of operations: the pyramid
coordinates with :func:`reconstruct` (Algorithm 1 for every vertex), and the bending hinges
(:func:`host_hinges`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pyramid_warp.core.bind import MAX_ABS_WEIGHT_SUM, FreezeReason, PyramidCoordinates
from pyramid_warp.core.hinges import Hinges
# Which corners form hinges is the product's (the reference pairs and merges them on its own).
from pyramid_warp.core.hinges import _diagonal_hinges as diagonal_hinges
from pyramid_warp.core.hinges import _hinges_across as hinges_across
from pyramid_warp.core.topology import Topology, corners_along_faces
from pyramid_warp.kernels import bind as KBIND


@dataclass(frozen=True)
class RingGeometry:
    """Per-slot and per-vertex ring quantities of a pose, relative to each vertex (exact for the
    cyclic sums, and far-from-origin scenes at scale 1e5 keep their digits).

    Attributes:
        owner: (E,) the vertex of each ring slot.
        rel: (E, 3) neighbour minus vertex.
        area_vector: (N, 3) the cyclic sum of ``u_j x u_{j+1}`` (zero below valence 3).
        centroid: (N, 3) ring centroid (relative to the vertex).
    """

    owner: np.ndarray
    rel: np.ndarray
    area_vector: np.ndarray
    centroid: np.ndarray


def ring_geometry(topology: Topology, points) -> RingGeometry:
    """Ring vectors, area vectors and centroids of every vertex of ``points`` (float64)."""
    x = np.asarray(points, dtype=np.float64)
    n_pts = topology.num_points
    offsets = topology.ring_offsets.astype(np.int64)
    valence = np.diff(offsets)
    owner = np.repeat(np.arange(n_pts), valence)
    local = np.arange(owner.size) - offsets[owner]
    next_slot = offsets[owner] + (local + 1) % np.maximum(valence[owner], 1)
    rel = x[topology.ring_neighbors.astype(np.int64)] - x[owner]
    area = _segment_sum3(_cross(rel, rel[next_slot]), owner, n_pts)
    area[valence < 3] = 0.0
    centroid = _segment_sum3(rel, owner, n_pts) / np.maximum(valence, 1)[:, None]
    return RingGeometry(owner=owner, rel=rel, area_vector=area, centroid=centroid)


def host_pyramid_coordinates(topology: Topology, rest_points, tolerance: float = 1e-6) -> PyramidCoordinates:
    """:func:`compute_pyramid_coordinates` in NumPy, all vertices at once: the float64 reference the
    kernel is tested against, with :func:`reconstruct` (the same order of operations; the two agree
    to round-off)."""
    rest = np.asarray(rest_points, dtype=np.float64)
    n_pts = topology.num_points
    offsets = topology.ring_offsets.astype(np.int64)
    valence = np.diff(offsets)

    degeneracy = np.zeros(n_pts, dtype=np.int32)
    degeneracy[valence < 3] |= FreezeReason.LOW_VALENCE
    # Not "valence below 3": its ring was dropped on purpose.
    degeneracy[topology.non_manifold] = FreezeReason.NON_MANIFOLD
    safe_valence = np.maximum(valence, 1)

    geometry = ring_geometry(topology, rest)
    owner, rel, centroid, area_vector = geometry.owner, geometry.rel, geometry.centroid, geometry.area_vector
    edge_length = _segment_sum(np.linalg.norm(rel, axis=1), owner, n_pts) / safe_valence
    area_norm = np.linalg.norm(area_vector, axis=1)
    scale2 = np.maximum(edge_length, np.finfo(np.float64).tiny) ** 2
    collinear = (area_norm <= tolerance * scale2 * safe_valence) | ~(edge_length > 0)
    degeneracy[collinear & (valence >= 3)] |= FreezeReason.COLLINEAR_RING
    normal = area_vector / np.where(area_norm > 0, area_norm, 1.0)[:, None]

    # Heights above the plane through the centroid, and projections onto it.
    height_v = -np.einsum("ij,ij->i", centroid, normal)  # v sits at the origin of its own frame
    height_u = np.einsum("ij,ij->i", rel - centroid[owner], normal[owner])
    proj_v = -height_v[:, None] * normal  # = origin - b n
    proj_u = rel - height_u[:, None] * normal[owner]
    offset = proj_u - proj_v[owner]
    radius = np.linalg.norm(offset, axis=1)
    degeneracy[np.bincount(owner[radius <= tolerance * edge_length[owner]], minlength=n_pts) > 0] |= FreezeReason.COINCIDENT_NEIGHBOURS

    weights, straight = _mean_value_weights(offset, radius, normal, owner, offsets, valence, tolerance)
    slopes = (height_v[owner] - height_u) / np.where(radius > 0, radius, 1.0)

    abs_sum = _segment_sum(np.abs(weights), owner, n_pts)
    finite = np.bincount(owner[~(np.isfinite(weights) & np.isfinite(slopes))], minlength=n_pts) == 0
    degeneracy[(abs_sum > MAX_ABS_WEIGHT_SUM) | ~finite] |= FreezeReason.ILL_CONDITIONED

    coords = PyramidCoordinates(
        weights=weights, slopes=slopes, heights=height_v, degeneracy=degeneracy,
        straight_wedge=straight & (degeneracy == 0), edge_length=edge_length,
    )
    error = np.maximum(
        np.linalg.norm(reconstruct(topology, coords, rest, "absolute", geometry) - rest, axis=1),
        np.linalg.norm(reconstruct(topology, coords, rest, "scale_safe", geometry) - rest, axis=1),
    )
    budget = (float(KBIND.REPRODUCTION_EPSILONS) * (1.0 + _magnitude(rest))
              + tolerance * float(KBIND.REPRODUCTION_TOLERANCE) * edge_length)
    # The straight-wedge limit puts the vertex on the line of the two neighbours bounding that
    # wedge, which is straight only within ``tolerance``: the vertex may sit off that line by about
    # tolerance x its ring's size.  A straight border nudged by float32 round-off (1e-7 of an edge)
    # does that; freezing it for the limit's own error froze a random third of such a border.
    budget = np.where(straight, budget + tolerance * edge_length, budget)
    degeneracy[(degeneracy == 0) & ~(error <= budget)] |= FreezeReason.NOT_REPRODUCED
    return _zero_frozen(coords, owner)


def reconstruct(topology: Topology, coords: PyramidCoordinates, points, height_mode: str,
                geometry: RingGeometry | None = None) -> np.ndarray:
    """Algorithm 1 in float64 for every vertex: the pyramid-coordinate position of each vertex given
    its neighbours in ``points`` (frozen vertices return their own position).  The reference the
    bind uses to check itself; the Warp kernel computes the same thing per thread.  ``geometry``:
    ``ring_geometry(topology, points)`` when the caller has it."""
    x = np.asarray(points, dtype=np.float64)
    n_pts = topology.num_points
    if geometry is None:
        geometry = ring_geometry(topology, x)
    owner, rel, centroid = geometry.owner, geometry.rel, geometry.centroid
    norm = np.linalg.norm(geometry.area_vector, axis=1)
    normal = geometry.area_vector / np.where(norm > 0, norm, 1.0)[:, None]
    h_u = np.einsum("ij,ij->i", rel - centroid[owner], normal[owner])
    p_u = rel - h_u[:, None] * normal[owner]
    y = _segment_sum3(coords.weights[:, None] * p_u, owner, n_pts)
    if height_mode == "absolute":
        h = coords.heights
    else:
        dist = np.linalg.norm(y[owner] - p_u, axis=1)
        h = _segment_sum(coords.weights * (dist * coords.slopes + h_u), owner, n_pts)
    z = x + y + h[:, None] * normal
    frozen = (coords.degeneracy != 0) | (norm <= 0)
    z[frozen] = x[frozen]
    return z


def _mean_value_weights(offset, radius, normal, owner, offsets, valence, tolerance):
    """Floater mean-value weights of the origin (the projected vertex) w.r.t. the projected ring,
    in polar order with StretchMesh's tolerance (the first neighbour is exactly at angle 0), returned
    per cyclic slot.  A wedge within ``tolerance`` of pi makes tan(alpha/2) blow up; there the
    weights take their exact limit, the 1-D blend of the two neighbours bounding that wedge."""
    n_pts = valence.size
    first = offsets[:-1][owner]
    e1 = offset[first] / np.where(radius[first] > 0, radius[first], 1.0)[:, None]
    e2 = _cross(normal[owner], e1)
    angle = np.arctan2(np.einsum("ij,ij->i", offset, e2), np.einsum("ij,ij->i", offset, e1))
    angle = np.mod(angle, 2.0 * np.pi)
    angle[np.arange(owner.size) == first] = 0.0

    order = _segment_order(angle, offsets, valence)  # polar order within each vertex's segment
    sorted_angle = angle[order]
    pos = np.arange(owner.size) - offsets[:-1][owner]  # owner is sorted, so segments line up
    prev = np.where(pos == 0, offsets[1:][owner] - 1, np.arange(owner.size) - 1)
    wedge = sorted_angle - sorted_angle[prev]  # wedge before each sorted neighbour
    wedge[pos == 0] += 2.0 * np.pi
    nxt = np.where(pos == valence[owner] - 1, offsets[:-1][owner], np.arange(owner.size) + 1)
    half_tan = np.tan(0.5 * wedge)
    sorted_radius = radius[order]
    with np.errstate(divide="ignore", invalid="ignore"):
        raw = (half_tan + half_tan[nxt]) / sorted_radius
        sorted_w = raw / _segment_sum(raw, owner, n_pts)[owner]

    # Straight-wedge limit: neighbours a (before) and b (after) bound a wedge of ~pi.
    straight_slot = np.abs(wedge - np.pi) <= tolerance
    straight = np.bincount(owner[straight_slot], minlength=n_pts) > 0
    if straight.any():
        limit = np.zeros_like(sorted_w)
        after = np.flatnonzero(straight_slot)
        before = prev[after]
        total = sorted_radius[after] + sorted_radius[before]
        limit[after] = sorted_radius[before] / total
        limit[before] = sorted_radius[after] / total
        in_straight = straight[owner]
        sorted_w = np.where(in_straight, limit, sorted_w)

    weights = np.empty_like(sorted_w)
    weights[order] = sorted_w
    return weights, straight


def _segment_order(values, offsets, valence):
    """Slot indices sorting ``values`` within each vertex's contiguous ring segment, ties in slot
    order (``np.lexsort((values, owner))``), by one row-wise sort per distinct valence."""
    order = np.arange(values.size)
    for v in np.flatnonzero(np.bincount(valence)):
        if v < 2:
            continue
        slots = offsets[:-1][valence == v][:, None] + np.arange(v)
        order[slots] = np.take_along_axis(slots, np.argsort(values[slots], axis=1, kind="stable"), axis=1)
    return order


def _zero_frozen(coords: PyramidCoordinates, owner: np.ndarray) -> PyramidCoordinates:
    frozen_slot = coords.degeneracy[owner] != 0
    weights = np.where(frozen_slot, 0.0, coords.weights)
    slopes = np.where(frozen_slot, 0.0, coords.slopes)
    heights = np.where(coords.degeneracy != 0, 0.0, coords.heights)
    return PyramidCoordinates(weights, slopes, heights, coords.degeneracy,
                              coords.straight_wedge & (coords.degeneracy == 0), coords.edge_length)


def _segment_sum(values, owner, n):
    return np.bincount(owner, weights=values, minlength=n)


def _segment_sum3(vectors, owner, n):
    return np.stack([_segment_sum(vectors[:, d], owner, n) for d in range(3)], axis=1)


def _cross(a, b):
    """Row-wise cross product (np.cross is several times slower on (E, 3) arrays)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def _magnitude(points):
    return np.abs(points).max(axis=1)


def host_hinges(face_vertex_counts, face_vertex_indices, rest_points: np.ndarray) -> Hinges:
    """:func:`pyramid_warp.core.hinges.build_hinges` in NumPy: the edges paired by a stable argsort,
    the copies of a hinge merged by a lexsort, the angles and sensitivities of
    :func:`host_hinge_measures`, the slots by a stable argsort."""
    rest = np.asarray(rest_points, dtype=np.float64)
    n = len(rest)
    counts = np.asarray(face_vertex_counts, dtype=np.int64).ravel()
    indices = np.asarray(face_vertex_indices, dtype=np.int64).ravel()
    corner, _ = corners_along_faces(counts, indices)
    edge_hinges = _host_edge_hinges(n, corner(0), corner(1), corner(2), corner(-1))
    inner_hinges = diagonal_hinges(counts, indices)
    vertices, share = _host_merge(np.concatenate([edge_hinges[0], inner_hinges[0]]),
                                  np.concatenate([edge_hinges[1], inner_hinges[1]]))
    angle, grad2, valid = host_hinge_measures(rest, vertices)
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


def _host_edge_hinges(n: int, start, end, after, before):
    """The product's hinges across edges (``_hinges_across``), its half-edges paired by a stable
    argsort of the edge keys."""
    key = np.minimum(start, end) * (n + 1) + np.maximum(start, end)
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    pair = np.flatnonzero(sorted_key[1:] == sorted_key[:-1])
    # An edge used by three or more faces has runs longer than two: not a hinge.
    pair = pair[~np.isin(pair - 1, pair) & ~np.isin(pair + 1, pair)]
    first, second = order[pair], order[pair + 1]
    consistent = start[first] == end[second]
    return hinges_across(start, end, after, before, first[consistent], second[consistent])


def _host_merge(vertices: np.ndarray, share: np.ndarray):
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


def host_hinge_measures(points: np.ndarray, vertices: np.ndarray):
    """Each hinge's angle, |d angle / d corners|^2 (of ``hinge_angle_gradients``) and validity (no
    collapsed edge or triangle) in NumPy: the reference ``kernels.bind.hinge_measures`` is tested
    against, in its order of operations."""
    a = points[vertices[:, 0]]
    edge, wing_c, wing_d = (points[vertices[:, m]] - a for m in (1, 2, 3))
    n1, n2 = _cross(edge, wing_c), _cross(wing_d, edge)
    length2 = _dot(edge, edge)
    q1, q2 = _dot(n1, n1), _dot(n2, n2)
    threshold = float(KBIND.COLLAPSED_HINGE) * length2 * length2
    valid = (length2 > 0.0) & (q1 > threshold) & (q2 > threshold)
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


def _dot(a, b):
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]
