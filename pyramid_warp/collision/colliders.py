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
    points: (M, 3) world-space points (a static collider) or a callable ``time -> (M, 3)``.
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
    ):
        self.name = name
        tris = np.asarray(triangles)
        if tris.ndim != 2 or tris.shape[1] != 3 or len(tris) == 0 or not np.issubdtype(tris.dtype, np.integer):
            raise ValueError(f"collider {name}: triangles must be a non-empty (T, 3) integer array, got {tris.shape}")
        self._points = _source(points)
        self.num_points = -1
        reference = self.points_at(reference_time)
        self.num_points = len(reference)
        if tris.min() < 0 or tris.max() >= self.num_points:
            bad = int(np.flatnonzero((tris < 0).any(axis=1) | (tris >= self.num_points).any(axis=1))[0])
            raise ValueError(f"collider {name}: triangle {bad} indexes a point outside 0..{self.num_points - 1}")
        self.closed, self.triangles = orient_closed_mesh(tris.astype(np.int64), reference)
        self.convexity_edges = convexity_edges(self.triangles.astype(np.int64), self.num_points) if self.closed else None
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


def convexity_edges(triangles: np.ndarray, num_points: int) -> np.ndarray | None:
    """For a closed mesh of one piece: (E, 4) int32 rows (a, b, c, d), one per edge: triangle a, b, c
    and the corner d of the neighbour across its edge a-b.  The mesh is convex exactly when no d
    rises above the plane of its a, b, c (``kernels.collision.mesh_concavity`` tests that per pose).
    None for any other mesh (open, or several pieces), which is never treated as convex."""
    reverse = _reverse_edges(triangles, num_points)
    if reverse is None or np.any(_components(len(triangles), reverse) != 0):
        return None
    edge = np.arange(3 * len(triangles))
    own = edge < reverse  # each undirected edge once
    t, k = edge[own] // 3, edge[own] % 3
    a, b, c = triangles[t, k], triangles[t, (k + 1) % 3], triangles[t, (k + 2) % 3]
    rt, rk = reverse[own] // 3, reverse[own] % 3
    d = triangles[rt, (rk + 2) % 3]
    return np.stack([a, b, c, d], axis=1).astype(np.int32)


def vec3_array(values, device) -> wp.array:
    return wp.array(np.asarray(values, np.float32).reshape(-1, 3), dtype=wp.vec3, device=device)


def float_array(values, device) -> wp.array:
    return wp.array(np.asarray(values, np.float32).reshape(-1), dtype=float, device=device)
