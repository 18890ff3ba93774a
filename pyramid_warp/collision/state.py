"""The per-frame collision data on the device: what changes from one frame to the next.

Each mesh collider's two pose buffers; the BVHs of the mesh colliders moved by their points
(refitted to every pose; the second and swept-face BVHs from a collider's first move) and the BVH
ids the kernels read; every collider's poses at the frame's two times, their bounds, motion and
concavity; and the per-vertex records of both passes (resolved positions, flags, penetration, the
contact cache, and the history and capture kept across frames).  Sized once from the static
``model.CollisionModel``, which nothing here writes; the host buffers beside the device arrays fill
them without a per-frame allocation."""

from __future__ import annotations

from typing import Callable

import numpy as np
import warp as wp

from ..kernels import collider_setup
from ..kernels.collision_types import CollisionRecords, History
from ..launch import launch
from .colliders import CONCAVITY_UNKNOWN, MeshCollider
from .model import CollisionModel


class Upload:
    """A device array written from the host without a per-frame allocation: fill ``host``, then
    ``send()``.  On the CPU ``host`` is the array's own memory; on a GPU it is a preallocated
    pageable buffer, whose copy returns only once the buffer has been read (safe to refill)."""

    def __init__(self, target: wp.array):
        self.target = target
        if target.device.is_cpu:
            self.host = target.numpy()
            self._staging = None
        else:
            self.host = np.zeros(target.numpy().shape, dtype=target.numpy().dtype)
            self._staging = wp.array(self.host, dtype=target.dtype, device="cpu", copy=False)

    def send(self) -> None:
        if self._staging is not None:
            wp.copy(self.target, self._staging)


class SweptFaces:
    """A BVH over the faces of one mesh collider moved by its points, each face's box swept over a
    move (the broad phase of its continuous test), and those boxes (``lower``, ``upper``).  Built
    over the move of the collider's first moving frame; refitted to each pass-1 step."""

    def __init__(self, indices: wp.array, points_start: wp.array, points_end: wp.array):
        n = len(indices) // 3
        self._indices = indices
        self.lower = wp.zeros(n, dtype=wp.vec3, device=indices.device)
        self.upper = wp.zeros(n, dtype=wp.vec3, device=indices.device)
        self._fit(points_start, points_end)
        self.bvh = wp.Bvh(self.lower, self.upper)

    def _fit(self, points_start: wp.array, points_end: wp.array) -> None:
        launch(collider_setup.face_swept_bounds, dim=len(self.lower),
               inputs=[points_start, points_end, self._indices], outputs=[self.lower, self.upper],
               device=self._indices.device)

    def refit(self, points_start: wp.array, points_end: wp.array) -> None:
        """Refit to the move from ``points_start`` to ``points_end``."""
        self._fit(points_start, points_end)
        self.bvh.refit()


class _MeshPoses:
    """Two device pose buffers of one mesh collider, each tagged with its time and a content version
    (equal versions: equal points).  The current pose of one frame is the previous pose of the next,
    so a sequential animation evaluates and uploads one pose per frame."""

    def __init__(self, num_points: int, device):
        self.buffers = [Upload(wp.zeros(num_points, dtype=wp.vec3, device=device)) for _ in range(2)]
        self.times = [None, None]
        self.versions = [-1, -1]
        self.last = 1

    def load(self, collider: "MeshCollider", time, keep, new_version: Callable[[], int]) -> int:
        """Index of the buffer holding the pose at ``time``, evaluating and uploading it into the
        buffer other than ``keep`` (or than the last one written) when no buffer holds it."""
        for j in (0, 1):
            if self.times[j] is not None and self.times[j] == time:
                return j
        j = 1 - (self.last if keep is None else keep)
        other = self.buffers[1 - j].host
        host = self.buffers[j].host
        np.copyto(host, collider.points_at(time), casting="same_kind")
        self.buffers[j].send()
        self.times[j] = time
        same = self.times[1 - j] is not None and np.array_equal(host, other)
        self.versions[j] = self.versions[1 - j] if same else new_version()
        self.last = j
        return j

    def device(self, j: int) -> wp.array:
        return self.buffers[j].target


class CollisionState:
    """Per-frame data: collider poses at the previous and current time, the BVHs posed to them,
    their bounds and motion, and per-vertex results (resolved positions, flags, remaining
    penetration)."""

    def __init__(self, model: CollisionModel, num_skin_points: int, substeps: int):
        d = model.device
        nm, nc = len(model.meshes), len(model.capsules)
        self.mesh_poses = [_MeshPoses(c.num_points, d) for c in model.meshes]
        # This frame's previous and current pose buffers of each mesh collider (two of mesh_poses).
        self.mesh_prev = [p.device(0) for p in self.mesh_poses]
        self.mesh_curr = list(self.mesh_prev)
        self.mesh_moving = [False] * nm
        # Per mesh collider moved by its points (None for a rigid one, whose BVH is the model's): its
        # BVH, built here at the reference pose and refitted to the collider's pose per frame and per
        # pass-1 step (the tree topology never changes); from its first move, a second BVH for the
        # pose at the start of each pass-1 step and the swept-face BVH of its continuous test
        # (SweptFaces), both built by ColliderPoses on that move.
        self.mesh_bvh: list[wp.Mesh | None] = [
            None if rigid else wp.Mesh(points=wp.clone(points), indices=indices)
            for rigid, points, indices in zip(model.rigid, model.rest_points, model.indices)
        ]
        self.mesh_bvh_start: list[wp.Mesh | None] = [None] * nm
        self.mesh_swept: list[SweptFaces | None] = [None] * nm
        # The id of the BVH each mesh collider is queried in at a frame's end (the model's if rigid).
        self.mesh_main_ids = [(m if m is not None else r).id for m, r in zip(self.mesh_bvh, model.rigid_bvh)]
        self.mesh_ids = wp.array(self.mesh_main_ids, dtype=wp.uint64, device=d)
        self.mesh_other_ids = wp.array(self.mesh_main_ids, dtype=wp.uint64, device=d)  # start BVH when moving
        self.mesh_other_ids_upload = Upload(self.mesh_other_ids)
        self.mesh_swept_ids = wp.zeros(nm, dtype=wp.uint64, device=d)  # swept-face BVH when moving, else 0
        self.mesh_swept_ids_upload = Upload(self.mesh_swept_ids)
        self.mesh_motion = wp.zeros(nm, dtype=float, device=d)
        self.mesh_depth_reach = wp.zeros(nm, dtype=float, device=d)
        self.mesh_bounds = [wp.zeros(nm, dtype=wp.vec3, device=d) for _ in range(4)]  # swept lo/hi, lo/hi
        self.mesh_step_bounds = [wp.zeros(nm, dtype=wp.vec3, device=d) for _ in range(2)]  # point displacements
        self.mesh_translation = wp.zeros(nm, dtype=wp.vec4, device=d)
        # Largest concavity per mesh and pose s = j / substeps (see kernels.collider_setup.mesh_concavity).
        self.mesh_concavity = wp.full(max(nm, 1) * (substeps + 1), CONCAVITY_UNKNOWN, dtype=float, device=d)
        # transform (center, rotation) at the previous and the current time; half length and radius at both
        self.capsule_pose = [wp.zeros(nc, dtype=t, device=d) for t in (wp.transform, wp.transform, wp.vec4)]
        self.capsule_bounds = [wp.zeros(nc, dtype=wp.vec3, device=d) for _ in range(4)]
        # a, b, r of every capsule at the previous time, then at the current time (one upload per frame)
        self.capsule_upload = Upload(wp.zeros(14 * nc, dtype=float, device=d)) if nc else None
        # Rigid mesh colliders: position, rotation, scale at the previous time, then at the current
        # time (rows of 8 floats per mesh collider, one upload per frame; rows of the others unused).
        self.rigid_pose = [wp.zeros(nm, dtype=t, device=d) for t in (wp.transform, wp.transform, wp.vec2)]
        self.rigid_pose[2].fill_(wp.vec2(1.0, 1.0))
        self.rigid_upload = Upload(wp.zeros(16 * nm, dtype=float, device=d)) if any(model.rigid) else None

        n = num_skin_points
        self.positions = wp.zeros(n, dtype=wp.vec3, device=d)
        self.previous = wp.zeros(n, dtype=wp.vec3, device=d)
        self.target = wp.zeros(n, dtype=wp.vec3, device=d)
        self.previous_upload, self.target_upload = Upload(self.previous), Upload(self.target)
        self.weight = wp.full(n, 1.0, dtype=float, device=d)
        self.weight_upload = Upload(self.weight)
        self.candidates = wp.zeros(n, dtype=wp.int32, device=d)
        self.candidate_count = wp.zeros(1, dtype=wp.int32, device=d)
        # What both passes record per vertex (kernels.collision_types.CollisionRecords): the history
        # and capture direction are kept across frames (reset on a first frame), ``captured`` is
        # undecided at the start of each pass 1.
        rows = n * (nm + nc)
        self.records = CollisionRecords()
        self.records.flags = wp.zeros(n, dtype=wp.int32, device=d)
        self.records.penetration = wp.zeros(n, dtype=float, device=d)
        self.records.queries = wp.zeros(n, dtype=wp.int32, device=d)
        self.records.cache_collider = wp.full(n, -1, dtype=wp.int32, device=d)
        self.records.cache_face = wp.full(n, -1, dtype=wp.int32, device=d)
        self.records.input_normal = wp.zeros(n, dtype=wp.vec3, device=d)
        self.records.history = wp.zeros(rows, dtype=History, device=d)
        self.records.captured = wp.full(rows, -1, dtype=wp.int32, device=d)
        self.records.capture_direction = wp.zeros(rows, dtype=wp.vec3, device=d)
        # Pass 2's collider pose (frame parameter, pose slot): the frame's end but in a dynamics substep.
        self.pass2_pose = wp.array([1.0, float(substeps)], dtype=float, device=d)
        self.report_counts = wp.zeros(4, dtype=wp.int32, device=d)
        self.report_deepest = wp.zeros(1, dtype=float, device=d)
