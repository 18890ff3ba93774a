"""The collider model on the device: what is built once for a set of colliders and a shot.

Per mesh collider its triangle BVH (one tree, built once: a deforming mesh's points are refitted
per frame, its topology never changes), the second and swept-face BVHs a moving mesh needs (built
on its first move), its local bounds and convexity edges; and every collider's contact settings as
device arrays.  What changes per frame lives in ``state.CollisionState``."""

from __future__ import annotations

from typing import Sequence

import numpy as np
import warp as wp

from ..kernels import collision_frame
from ..launch import launch
from .colliders import CapsuleCollider, Collider, MeshCollider, float_array, vec3_array


class CollisionModel:
    """Static collider data on the device: triangle BVHs (``wp.Mesh``) and settings.

    A rigid mesh collider (moved by its transform) has one BVH of its local points, built once and
    never refitted.  Any other mesh collider has a BVH built once at its reference pose; per frame
    only its points are rewritten and the BVH refitted (the tree topology never changes), and one
    that moves gets a second BVH on its first move, for the pose at the start of each pass-1 substep."""

    def __init__(self, colliders: Sequence[Collider], device):
        self.device = wp.get_device(device)
        self.meshes = [c for c in colliders if isinstance(c, MeshCollider)]
        self.capsules = [c for c in colliders if isinstance(c, CapsuleCollider)]
        unknown = [c for c in colliders if not isinstance(c, (MeshCollider, CapsuleCollider))]
        if unknown:
            raise TypeError(f"unsupported collider object {unknown[0]!r}; use MeshCollider, SphereCollider or CapsuleCollider")
        self._indices = [wp.array(c.triangles.reshape(-1), dtype=wp.int32, device=self.device) for c in self.meshes]
        self.bvh = [self._build(k) for k in range(len(self.meshes))]
        self.bvh_start: list[wp.Mesh | None] = [None] * len(self.meshes)
        # Per mesh collider moved by its points, from its first move: a BVH over its faces' boxes
        # swept over a pass-1 substep and those boxes (lower, upper), the broad phase of its
        # continuous test (built over the frame of its first move; refitted per substep).
        self.swept: list[tuple | None] = [None] * len(self.meshes)
        self.rigid = [c.rigid for c in self.meshes]
        local = [c.local_points if c.rigid else c.reference_points for c in self.meshes]
        self.local_lower = vec3_array([p.min(axis=0) for p in local], self.device)
        self.local_upper = vec3_array([p.max(axis=0) for p in local], self.device)
        self.local_radius = float_array([np.linalg.norm(p, axis=1).max() for p in local], self.device)
        # Edges to test for convexity per pose; None for meshes that cannot be convex.
        self.convexity_edges = [
            None if c.convexity_edges is None else wp.array(c.convexity_edges, dtype=wp.vec4i, device=self.device)
            for c in self.meshes
        ]

    def _build(self, k: int) -> wp.Mesh:
        collider = self.meshes[k]
        points = vec3_array(collider.local_points if collider.rigid else collider.reference_points, self.device)
        return wp.Mesh(points=points, indices=self._indices[k])

    def start_bvh(self, k: int) -> wp.Mesh:
        """The second BVH of mesh collider k, built on first use."""
        if self.bvh_start[k] is None:
            self.bvh_start[k] = self._build(k)
        return self.bvh_start[k]

    def swept_bvh(self, k: int, points_prev: wp.array, points_curr: wp.array) -> wp.Bvh:
        """The swept-face BVH of mesh collider k, built on first use over the move from
        ``points_prev`` to ``points_curr``."""
        if self.swept[k] is None:
            n = len(self.meshes[k].triangles)
            boxes = (wp.zeros(n, dtype=wp.vec3, device=self.device), wp.zeros(n, dtype=wp.vec3, device=self.device))
            launch(collision_frame.face_swept_bounds, dim=n, inputs=[points_prev, points_curr, self._indices[k]],
                   outputs=boxes, device=self.device)
            self.swept[k] = (wp.Bvh(*boxes), *boxes)
        return self.swept[k][0]

    def sweep(self, k: int, points_start: wp.array, points_end: wp.array) -> None:
        """Refit the swept-face BVH of mesh collider k to the step from ``points_start`` to
        ``points_end``."""
        bvh, lower, upper = self.swept[k]
        launch(collision_frame.face_swept_bounds, dim=len(lower),
               inputs=[points_start, points_end, self._indices[k]], outputs=[lower, upper], device=self.device)
        bvh.refit()

    def settings_arrays(self, colliders) -> tuple[wp.array, wp.array, wp.array]:
        s = [c.settings for c in colliders]
        return (
            float_array([x.thickness for x in s], self.device),
            float_array([x.friction_static for x in s], self.device),
            float_array([x.friction_kinetic for x in s], self.device),
        )
