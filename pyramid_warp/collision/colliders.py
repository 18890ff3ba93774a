"""Collider descriptions (meshes, capsules, spheres) with their thickness and friction, and the
mesh helpers they need (closed-surface orientation, convexity).  Plain data: no device state."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Callable, Sequence, Union

import numpy as np
import warp as wp

from ..core.validation import bbox_diagonal, check_finite_points

logger = logging.getLogger(__name__)
#: Concavity of a mesh that is never treated as convex (open, or several pieces).
CONCAVITY_UNKNOWN = 1.0e30
#: Relative default thickness: this fraction of the collider's bounding-box diagonal.
DEFAULT_THICKNESS_FRACTION = 0.01
PointsSource = Union[np.ndarray, Sequence, Callable[[float], np.ndarray]]


@dataclass(frozen=True)
class ColliderSettings:
    """Contact settings of one collider.

    thickness: contact offset in scene units; resolved vertices stay at least this far from the
        surface (outside a closed collider, on their own side of an open one).
    friction_static: mu_s; a vertex pressed into the collider sticks to its surface while its
        tangential move relative to the surface is below mu_s times the penetration depth.
    friction_kinetic: mu_k; otherwise the tangential move is shortened by mu_k times the depth.
    """

    thickness: float
    friction_static: float = 0.0
    friction_kinetic: float = 0.0

    def validated(self, name: str) -> "ColliderSettings":
        for field, value, ok, what in (
            ("thickness", self.thickness, self.thickness > 0.0, "must be > 0"),
            ("friction_static", self.friction_static, self.friction_static >= 0.0, "must be >= 0"),
            ("friction_kinetic", self.friction_kinetic, self.friction_kinetic >= 0.0, "must be >= 0"),
        ):
            if not (math.isfinite(value) and ok):
                raise ValueError(f"collider {name}: {field} = {value!r} {what} and finite")
        return self


def _settings(name: str, thickness, friction_static, friction_kinetic, diagonal: float) -> ColliderSettings:
    if thickness is None:
        thickness = DEFAULT_THICKNESS_FRACTION * diagonal
    return ColliderSettings(float(thickness), float(friction_static), float(friction_kinetic)).validated(name)


def _source(value) -> Callable:
    """A time -> value callable; a constant for static data."""
    if callable(value):
        return value
    constant = np.array(value, dtype=np.float64)
    return lambda time: constant








class MeshCollider:
    """A triangle-mesh collider, closed or open.

    triangles: (T, 3) vertex indices.
    points: (M, 3) world-space points (a static collider) or a callable ``time -> (M, 3)``; with a
        ``transform``, points in the collider's local space.
    transform: None, or a 4x4 matrix or callable ``time -> 4x4`` in USD's row-vector convention
        (world = [local, 1] @ matrix) taking the points to world space.  With static points and a
        transform that is a similarity at every time (rotation, translation, uniform scale), the
        collider is *rigid*: its BVH is built once in its local space and never refitted, and every
        vertex step is tested in that space, exactly for the interpolated motion however fast.
    thickness: contact offset; default ``0.01 x`` the bounding-box diagonal at ``reference_time``.
    friction_static, friction_kinetic: Coulomb coefficients (default 0: frictionless sliding).

    A mesh whose every edge is shared by exactly two triangles traversing it in opposite directions
    is *closed*: its components are oriented outward and vertices are kept outside.  Any other mesh
    is *open*: a vertex is kept on the side it comes from.
    """

    def __init__(
        self,
        triangles,
        points: PointsSource,
        *,
        thickness: float | None = None,
        friction_static: float = 0.0,
        friction_kinetic: float = 0.0,
        name: str = "mesh",
        reference_time: float = 0.0,
        transform=None,
    ):
        self.name = name
        tris = np.asarray(triangles)
        if tris.ndim != 2 or tris.shape[1] != 3 or len(tris) == 0 or not np.issubdtype(tris.dtype, np.integer):
            raise ValueError(f"collider {name}: triangles must be a non-empty (T, 3) integer array, got {tris.shape}")
        self.rigid = transform is not None and not callable(points)
        self._transform = None if transform is None else _source(transform)
        self.local_points = None
        if self.rigid:
            self.local_points = check_finite_points(points, f"collider {name}: local points")
            self._points = self._rigid_points
        elif transform is not None:
            local_at = _source(points)
            self._points = lambda time: _apply_row_matrix(np.asarray(local_at(time), np.float64), self.matrix_at(time))
        else:
            self._points = _source(points)
        self.num_points = -1
        reference = self.points_at(reference_time)
        self.num_points = len(reference)
        if tris.min() < 0 or tris.max() >= self.num_points:
            bad = int(np.flatnonzero((tris < 0).any(axis=1) | (tris >= self.num_points).any(axis=1))[0])
            raise ValueError(f"collider {name}: triangle {bad} indexes a point outside 0..{self.num_points - 1}")
        self.closed, self.triangles = orient_closed_mesh(tris.astype(np.int64), reference)
        self.convexity_edges = self.face_neighbors = None
        if self.closed:
            self.convexity_edges, self.face_neighbors = convexity_topology(self.triangles.astype(np.int64),
                                                                           self.num_points)
        if not self.closed:
            logger.info("collider %s is open (not a closed, consistently wound surface): no inside", name)
        self.reference_points = reference
        self.settings = _settings(name, thickness, friction_static, friction_kinetic, bbox_diagonal(reference))

    def points_at(self, time) -> np.ndarray:
        """World-space points at ``time`` as (M, 3) float64."""
        pts = np.asarray(self._points(time), dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or (self.num_points >= 0 and len(pts) != self.num_points):
            raise ValueError(
                f"collider {self.name}: points at time {time} have shape {pts.shape}, "
                f"expected ({self.num_points if self.num_points >= 0 else 'M'}, 3)"
            )
        return check_finite_points(pts, f"collider {self.name}: points at time {time}")

    def matrix_at(self, time) -> np.ndarray:
        """The transform at ``time`` (4x4, row-vector convention)."""
        m = np.asarray(self._transform(time), dtype=np.float64)
        if m.shape != (4, 4) or not np.isfinite(m).all():
            raise ValueError(f"collider {self.name}: transform at time {time} must be a finite 4x4 matrix, got {m!r}")
        return m

    def pose_at(self, time) -> tuple[np.ndarray, np.ndarray, float]:
        """A rigid collider's pose at ``time``: (position, rotation quaternion x y z w, scale)."""
        return similarity_pose(self.matrix_at(time), self.name, time)

    def _rigid_points(self, time) -> np.ndarray:
        position, quaternion, scale = self.pose_at(time)
        return scale * (self.local_points @ quaternion_matrix(quaternion).T) + position


def _apply_row_matrix(points: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    return points @ matrix[:3, :3] + matrix[3, :3]


def quaternion_matrix(q) -> np.ndarray:
    """The rotation matrix (column-vector convention) of the unit quaternion (x, y, z, w)."""
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def is_similarity(linear: np.ndarray) -> bool:
    """Whether a 3x3 linear map is a rotation times a positive uniform scale."""
    det = float(np.linalg.det(linear))
    if not det > 0.0:
        return False
    scale2 = det ** (2.0 / 3.0)
    return bool(np.allclose(linear.T @ linear, scale2 * np.eye(3), rtol=0.0, atol=1e-5 * scale2))


def similarity_pose(matrix: np.ndarray, name: str, time) -> tuple[np.ndarray, np.ndarray, float]:
    """(position, unit quaternion x y z w, scale) of a 4x4 row-vector similarity transform."""
    linear = matrix[:3, :3].T  # column-vector convention
    if not is_similarity(linear):
        raise ValueError(
            f"collider {name}: transform at time {time} is not a rotation with uniform scale (shear, "
            "non-uniform scale or a mirror); a rigid collider needs one (give it animated points instead)"
        )
    scale = float(np.linalg.det(linear)) ** (1.0 / 3.0)
    r = linear / scale
    # Shepperd's method: the largest of the four squared components first, for accuracy.
    trace = np.trace(r)
    candidates = [trace, r[0, 0], r[1, 1], r[2, 2]]
    k = int(np.argmax(candidates))
    if k == 0:
        w = 0.5 * math.sqrt(1.0 + trace)
        q = [(r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w), (r[1, 0] - r[0, 1]) / (4 * w), w]
    else:
        i, j, m = k - 1, k % 3, (k + 1) % 3
        v = 0.5 * math.sqrt(max(1.0 + r[i, i] - r[j, j] - r[m, m], 0.0))
        q = [0.0, 0.0, 0.0, (r[m, j] - r[j, m]) / (4 * v)]
        q[i] = v
        q[j] = (r[j, i] + r[i, j]) / (4 * v)
        q[m] = (r[m, i] + r[i, m]) / (4 * v)
    q = np.asarray(q) / np.linalg.norm(q)
    return matrix[3, :3].copy(), q, scale


class CapsuleCollider:
    """An analytic capsule: the points within ``radius`` of the segment between two end points.

    end_points: (2, 3) world-space end points or a callable ``time -> (2, 3)``.
    radius: a float or a callable ``time -> float``.
    thickness, friction_static, friction_kinetic: as for :class:`MeshCollider`.
    """

    def __init__(
        self,
        end_points: PointsSource,
        radius,
        *,
        thickness: float | None = None,
        friction_static: float = 0.0,
        friction_kinetic: float = 0.0,
        name: str = "capsule",
        reference_time: float = 0.0,
    ):
        self.name = name
        self._end_points = _source(end_points)
        self._radius = _source(radius)
        a, b, r = self.pose(reference_time)
        extent = np.abs(b - a) + 2.0 * r
        self.settings = _settings(name, thickness, friction_static, friction_kinetic, float(np.linalg.norm(extent)))

    def pose(self, time) -> tuple[np.ndarray, np.ndarray, float]:
        """End points a, b and radius at ``time``."""
        ends = np.asarray(self._end_points(time), dtype=np.float64)
        if ends.shape != (2, 3):
            raise ValueError(f"collider {self.name}: end points at time {time} have shape {ends.shape}, expected (2, 3)")
        check_finite_points(ends, f"collider {self.name}: end points at time {time}")
        r = float(np.asarray(self._radius(time)))
        if not (math.isfinite(r) and r > 0.0):
            raise ValueError(f"collider {self.name}: radius at time {time} is {r!r}, must be > 0 and finite")
        return ends[0], ends[1], r


class SphereCollider(CapsuleCollider):
    """An analytic sphere (a capsule whose end points coincide).

    center: (3,) world-space center or a callable ``time -> (3,)``; radius: float or callable.
    """

    def __init__(self, center: PointsSource, radius, **kwargs):
        kwargs.setdefault("name", "sphere")
        center_at = _source(center)
        super().__init__(lambda time: np.stack([center_at(time)] * 2), radius, **kwargs)


Collider = Union[MeshCollider, CapsuleCollider]


def _reverse_edges(triangles: np.ndarray, m: int):
    """For a closed mesh (every directed edge once, its reverse once): for each directed edge
    3 t + k (from corner k of triangle t to the next), the index of its reverse; else None."""
    directed = triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    key = directed[:, 0] * m + directed[:, 1]
    reverse = directed[:, 1] * m + directed[:, 0]
    order = np.argsort(key, kind="stable")
    sorted_keys = key[order]
    if np.any(sorted_keys[1:] == sorted_keys[:-1]):
        return None
    slot = np.minimum(np.searchsorted(sorted_keys, reverse), len(key) - 1)
    if not np.array_equal(sorted_keys[slot], reverse):
        return None
    return order[slot]


def _components(num_triangles: int, reverse: np.ndarray) -> np.ndarray:
    """Connected component (smallest triangle index) of each triangle over shared edges
    (vectorised union-find with pointer jumping)."""
    tri_a = np.arange(3 * num_triangles) // 3
    tri_b = reverse // 3
    parent = np.arange(num_triangles)
    while True:
        pa, pb = parent[tri_a], parent[tri_b]
        if np.array_equal(pa, pb):
            return parent
        low = np.minimum(pa, pb)
        np.minimum.at(parent, pa, low)
        np.minimum.at(parent, pb, low)
        while True:
            jumped = parent[parent]
            if np.array_equal(jumped, parent):
                break
            parent = jumped


def orient_closed_mesh(triangles: np.ndarray, points: np.ndarray) -> tuple[bool, np.ndarray]:
    """(closed, triangles): a mesh is closed when every directed edge appears once and its reverse
    once (watertight, manifold, consistently wound).  Closed components of negative signed volume
    are flipped so that face normals point outward.  Open meshes come back unchanged."""
    reverse = _reverse_edges(triangles, int(points.shape[0]))
    if reverse is None:
        return False, triangles.astype(np.int32)
    t = len(triangles)
    parent = _components(t, reverse)
    v0, v1, v2 = (points[triangles[:, k]] for k in range(3))
    volume = np.einsum("ij,ij->i", v0, np.cross(v1, v2))
    component_volume = np.bincount(parent, weights=volume, minlength=t)
    oriented = triangles.copy()
    flip = component_volume[parent] < 0.0
    oriented[flip] = oriented[flip][:, ::-1]
    return True, oriented.astype(np.int32)


def convexity_topology(triangles: np.ndarray, num_points: int) -> tuple[np.ndarray | None, np.ndarray | None]:
    """For a closed mesh of one piece, from one table of its edges' reverses:

    * (E, 4) int32 rows (a, b, c, d), one per edge: triangle a, b, c and the corner d of the
      neighbour across its edge a-b.  The mesh is convex exactly when no d rises above the plane of
      its a, b, c (``kernels.collider_setup.mesh_concavity`` tests that per pose);
    * (T, 3) int32, the triangle across each edge of each triangle (edge k from corner k to corner
      k + 1).  A convex collider's contact may be decided by any face near the cached one
      (``kernels.narrow_phase.convex_face_contact``): these are the ones tried next.

    (None, None) for any other mesh (open, or several pieces), which is never treated as convex."""
    reverse = _reverse_edges(triangles, num_points)
    if reverse is None or np.any(_components(len(triangles), reverse) != 0):
        return None, None
    edge = np.arange(3 * len(triangles))
    own = edge < reverse  # each undirected edge once
    t, k = edge[own] // 3, edge[own] % 3
    a, b, c = triangles[t, k], triangles[t, (k + 1) % 3], triangles[t, (k + 2) % 3]
    rt, rk = reverse[own] // 3, reverse[own] % 3
    d = triangles[rt, (rk + 2) % 3]
    return np.stack([a, b, c, d], axis=1).astype(np.int32), (reverse // 3).reshape(-1, 3).astype(np.int32)


def vec3_array(values, device) -> wp.array:
    return wp.array(np.asarray(values, np.float32).reshape(-1, 3), dtype=wp.vec3, device=device)


def float_array(values, device) -> wp.array:
    return wp.array(np.asarray(values, np.float32).reshape(-1), dtype=float, device=device)
