"""The collider model on the device: what is built once for a set of colliders and never changes.

Per mesh collider its triangle indices, its points in its local space (a rigid collider's local
points, any other's reference pose), their bounds, its convexity edges and, for a rigid collider,
its BVH (built once in its local space, never refitted); every collider's contact settings as device
arrays.  Frozen: no attribute is reassigned and no array rewritten after the build.  The BVHs of
colliders moved by their points, refitted per frame, are per-frame data (``state.CollisionState``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import warp as wp

from .colliders import CapsuleCollider, Collider, MeshCollider, float_array, vec3_array


@dataclass(frozen=True, eq=False)
class CollisionModel:
    """Static collider data on the device (build with :func:`build_collision_model`).

    Per mesh collider (tuples, in ``meshes`` order): ``indices`` (its triangles, flat int32),
    ``rest_points`` (vec3: local points of a rigid collider, reference points of any other; the
    pose every BVH of it is built at), ``rigid_bvh`` (a rigid collider's ``wp.Mesh`` over its
    ``rest_points``, queried in its local space; None for the others) and ``convexity_edges`` (vec4i
    edges to test per pose; None for a mesh that cannot be convex).  ``face_neighbors`` (vec3i: the
    faces across each face's edges, of every mesh collider that can be convex, one after the other
    from ``face_first[c]``; rows of -1 for the others).  Arrays over the mesh colliders:
    ``local_lower`` / ``local_upper`` / ``local_radius`` (bounds of ``rest_points``), ``mesh_rigid``
    and ``mesh_closed`` (0/1) and the contact settings ``mesh_thickness``, ``mesh_friction_static``,
    ``mesh_friction_kinetic``; the same settings over the capsules (``capsule_*``)."""

    device: wp.Device
    meshes: tuple[MeshCollider, ...]
    capsules: tuple[CapsuleCollider, ...]
    rigid: tuple[bool, ...]
    indices: tuple[wp.array, ...]
    rest_points: tuple[wp.array, ...]
    rigid_bvh: tuple[wp.Mesh | None, ...]
    convexity_edges: tuple[wp.array | None, ...]
    face_neighbors: wp.array
    face_first: wp.array
    local_lower: wp.array
    local_upper: wp.array
    local_radius: wp.array
    mesh_rigid: wp.array
    mesh_closed: wp.array
    mesh_thickness: wp.array
    mesh_friction_static: wp.array
    mesh_friction_kinetic: wp.array
    capsule_thickness: wp.array
    capsule_friction_static: wp.array
    capsule_friction_kinetic: wp.array


def _settings_arrays(colliders, device) -> tuple[wp.array, wp.array, wp.array]:
    """Thickness, static and kinetic friction of ``colliders`` as three float arrays."""
    s = [c.settings for c in colliders]
    return (float_array([x.thickness for x in s], device), float_array([x.friction_static for x in s], device),
            float_array([x.friction_kinetic for x in s], device))


def build_collision_model(colliders: Sequence[Collider], device) -> CollisionModel:
    """Upload what never changes of ``colliders`` (mesh and capsule colliders; a sphere is a
    capsule) and build the BVHs of the rigid mesh colliders."""
    device = wp.get_device(device)
    meshes = tuple(c for c in colliders if isinstance(c, MeshCollider))
    capsules = tuple(c for c in colliders if isinstance(c, CapsuleCollider))
    unknown = [c for c in colliders if not isinstance(c, (MeshCollider, CapsuleCollider))]
    if unknown:
        raise TypeError(f"unsupported collider object {unknown[0]!r}; use MeshCollider, SphereCollider or CapsuleCollider")
    indices = tuple(wp.array(c.triangles.reshape(-1), dtype=wp.int32, device=device) for c in meshes)
    local = [c.local_points if c.rigid else c.reference_points for c in meshes]
    rest_points = tuple(vec3_array(p, device) for p in local)
    mesh_settings, capsule_settings = _settings_arrays(meshes, device), _settings_arrays(capsules, device)
    neighbors = [c.face_neighbors if c.face_neighbors is not None else np.full((len(c.triangles), 3), -1, np.int32)
                 for c in meshes]
    face_first = np.cumsum([0] + [len(n) for n in neighbors[:-1]]) if meshes else np.zeros(1)
    return CollisionModel(
        device=device,
        meshes=meshes,
        capsules=capsules,
        rigid=tuple(c.rigid for c in meshes),
        indices=indices,
        rest_points=rest_points,
        rigid_bvh=tuple(wp.Mesh(points=p, indices=i) if c.rigid else None
                        for c, p, i in zip(meshes, rest_points, indices)),
        convexity_edges=tuple(
            None if c.convexity_edges is None else wp.array(c.convexity_edges, dtype=wp.vec4i, device=device)
            for c in meshes
        ),
        face_neighbors=wp.array(np.concatenate(neighbors) if meshes else np.full((1, 3), -1, np.int32),
                                dtype=wp.vec3i, device=device),
        face_first=wp.array(np.asarray(face_first, np.int32), dtype=wp.int32, device=device),
        local_lower=vec3_array([p.min(axis=0) for p in local], device),
        local_upper=vec3_array([p.max(axis=0) for p in local], device),
        local_radius=float_array([np.linalg.norm(p, axis=1).max() for p in local], device),
        mesh_rigid=wp.array([int(c.rigid) for c in meshes], dtype=wp.int32, device=device),
        mesh_closed=wp.array([int(c.closed) for c in meshes], dtype=wp.int32, device=device),
        mesh_thickness=mesh_settings[0],
        mesh_friction_static=mesh_settings[1],
        mesh_friction_kinetic=mesh_settings[2],
        capsule_thickness=capsule_settings[0],
        capsule_friction_static=capsule_settings[1],
        capsule_friction_kinetic=capsule_settings[2],
    )
