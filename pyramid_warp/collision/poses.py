"""Posing the colliders for a frame: the host side of the per-frame collider set-up.

Evaluates every collider at the frame's two times, uploads the poses and launches the set-up
kernels of ``kernels.collider_setup`` (motion, bounds, concavity; capsule and rigid-mesh transforms);
between the two poses it refits a mesh collider's BVHs (in ``state.CollisionState``) to the poses of
pass 1's steps, building the second and the swept-face BVH on the collider's first move.  What it
keeps on the host (which pose each buffer and each BVH holds, by content version; the last poses of
capsules and rigid meshes) is what lets a sequential animation evaluate and upload one pose per
collider and frame, and a still collider cost no device work.  It runs outside any graph capture:
the passes only read what it leaves in the state, and it never writes the model."""

from __future__ import annotations

import numpy as np
import warp as wp

from ..kernels import collider_setup
from ..launch import launch
from .colliders import CONCAVITY_UNKNOWN
from .model import CollisionModel
from .state import CollisionState, SweptFaces, Upload


def _send_ids(upload: Upload, ids: list[int], held: list[int]) -> list[int]:
    """Upload a table of BVH ids unless the device array already holds them (``held``); returns
    what it holds now."""
    if ids != held:
        upload.host[:] = ids
        upload.send()
    return ids


class ColliderPoses:
    """The colliders' poses of the frame being solved, on the device, and the host's record of what
    each pose buffer and BVH holds.  ``mesh_views``, ``capsules`` and ``transforms`` are the kernel
    views of the same model and state, through which the set-up kernels fill the tables."""

    def __init__(self, model: CollisionModel, state: CollisionState, substeps: int, mesh_views, capsules, transforms):
        self.model, self.state, self.device, self.substeps = model, state, model.device, substeps
        self._mesh_views, self._capsules, self._transforms = mesh_views, capsules, transforms
        self._bvh_pose: dict[int, tuple] = {}  # id(wp.Mesh) -> pose tag of the points it holds
        self._versions = iter(range(1 << 62))  # pose content versions (see _MeshPoses)
        # Per mesh collider: (previous, current) pose versions its frame data was computed for.
        self._mesh_frame_key: list[tuple | None] = [None] * len(self.model.meshes)
        self._other_ids = list(state.mesh_main_ids)  # what state.mesh_other_ids holds
        self._swept_ids = [0] * len(self.model.meshes)  # what state.mesh_swept_ids holds
        self._poses: dict[int, tuple] = {}  # capsule index -> (time, pose), reused when time_prev repeats
        self._rigid_poses: dict[int, tuple] = {}  # rigid mesh index -> (time, pose row), likewise
        self._measure_rigid_convexity()

    def _pose_tag(self, k: int, s: float) -> tuple:
        """What mesh collider k interpolated at s this frame is, by content: one pose version at
        s = 0 or 1 (or when the collider is still), else both versions and s."""
        previous, current = self._mesh_frame_key[k]
        if previous == current or s == 1.0:
            return (current,)
        if s == 0.0:
            return (previous,)
        return previous, current, s

    def _pose_bvh(self, mesh: wp.Mesh, k: int, s: float) -> None:
        """Refit ``mesh`` to mesh collider k interpolated at frame parameter s (skipped if it is there)."""
        tag = self._pose_tag(k, s)
        if self._bvh_pose.get(id(mesh)) == tag:
            return
        state = self.state
        launch(collider_setup.interpolate_points, dim=len(mesh.points),
               inputs=[state.mesh_prev[k], state.mesh_curr[k], s], outputs=[mesh.points], device=self.device)
        mesh.refit()
        self._bvh_pose[id(mesh)] = tag

    def _start_bvh(self, k: int) -> wp.Mesh:
        """The second BVH of mesh collider k, built at its reference pose on first use."""
        state, model = self.state, self.model
        if state.mesh_bvh_start[k] is None:
            state.mesh_bvh_start[k] = wp.Mesh(points=wp.clone(model.rest_points[k]), indices=model.indices[k])
        return state.mesh_bvh_start[k]

    def _swept(self, k: int) -> SweptFaces:
        """The swept-face BVH of mesh collider k, built on first use over this frame's move."""
        state = self.state
        if state.mesh_swept[k] is None:
            state.mesh_swept[k] = SweptFaces(self.model.indices[k], state.mesh_prev[k], state.mesh_curr[k])
        return state.mesh_swept[k]

    def pose_step(self, k: int, step: int, view: int) -> None:
        """Pose moving mesh collider k for pass-1 step ``step`` (1 to ``substeps``): the BVH that
        mesh view ``view`` queries at the step's end (the main one for view 0, the second for 1) to
        the pose at the step's end, the other to the pose at its start, and the swept-face BVH to the
        step."""
        state = self.state
        end_bvh, start_bvh = (state.mesh_bvh[k], state.mesh_bvh_start[k])[:: 1 - 2 * view]
        self._pose_bvh(start_bvh, k, (step - 1) / self.substeps)
        self._pose_bvh(end_bvh, k, step / self.substeps)
        state.mesh_swept[k].refit(start_bvh.points, end_bvh.points)

    def _capsule_pose(self, index: int, collider, time):
        cached = self._poses.get(index)
        if cached is not None and cached[0] == time:
            return cached[1]
        return collider.pose(time)

    def begin_frame(self, time_prev, time) -> None:
        """Evaluate every collider at ``time_prev`` (None on the first frame) and ``time``, upload the
        poses and compute their bounds and motion on the device.  A sequential animation evaluates
        and uploads one pose per collider and frame; a collider whose pose did not change costs no
        device work.  Call outside any graph capture."""
        state, model, dev = self.state, self.model, self.device
        new_version = lambda: next(self._versions)  # noqa: E731
        other_ids = list(self._other_ids)
        swept_ids = [0] * len(model.meshes)
        if state.rigid_upload is not None:
            self._upload_rigid_poses(time_prev, time)
        for k, collider in enumerate(model.meshes):
            if collider.rigid:
                continue
            poses = state.mesh_poses[k]
            current = poses.load(collider, time, None, new_version)
            previous = current if time_prev is None else poses.load(collider, time_prev, current, new_version)
            state.mesh_prev[k], state.mesh_curr[k] = poses.device(previous), poses.device(current)
            key = (poses.versions[previous], poses.versions[current])
            moving = key[0] != key[1]
            state.mesh_moving[k] = moving
            # The second BVH only while moving: a still collider's substeps all query the main one
            # (the second still holds a pose of the last frame it moved in).
            other_ids[k] = self._start_bvh(k).id if moving else state.mesh_bvh[k].id
            if key != self._mesh_frame_key[k]:
                self._mesh_frame_key[k] = key
                self._measure_mesh(k)
            if moving:
                swept_ids[k] = self._swept(k).bvh.id
            # The main BVH holds the current pose before any pass: pass 2 may run without pass 1,
            # and its launch (inside a captured graph) must find nothing to pose.  Pass 1 alternates
            # it with the second BVH and ends with it at the current pose again.
            self._pose_bvh(state.mesh_bvh[k], k, 1.0)
        self._other_ids = _send_ids(state.mesh_other_ids_upload, other_ids, self._other_ids)
        self._swept_ids = _send_ids(state.mesh_swept_ids_upload, swept_ids, self._swept_ids)

        nc = len(model.capsules)
        if nc:
            curr = [self._capsule_pose(k, c, time) for k, c in enumerate(model.capsules)]
            prev = curr if time_prev is None else [self._capsule_pose(k, c, time_prev) for k, c in enumerate(model.capsules)]
            self._poses = {k: (time, pose) for k, pose in enumerate(curr)}
            rows = state.capsule_upload.host.reshape(2, nc, 7)
            for j, poses in enumerate((prev, curr)):
                for k, (a, b, r) in enumerate(poses):
                    rows[j, k, :3], rows[j, k, 3:6], rows[j, k, 6] = a, b, r
            state.capsule_upload.send()
            launch(collider_setup.capsule_transforms, dim=nc, inputs=[state.capsule_upload.target],
                   outputs=[self._capsules, self._transforms], device=dev)

    def _upload_rigid_poses(self, time_prev, time) -> None:
        """Both poses of every rigid mesh collider in one upload; bounds on the device."""
        state, model = self.state, self.model
        rows = state.rigid_upload.host.reshape(2, len(model.meshes), 8)
        for k, collider in enumerate(model.meshes):
            if not collider.rigid:
                continue
            for j, t in enumerate((time if time_prev is None else time_prev, time)):
                position, quaternion, scale = self._rigid_pose(k, collider, t)
                rows[j, k, :3], rows[j, k, 3:7], rows[j, k, 7] = position, quaternion, scale
        self._rigid_poses = {k: (time, tuple(rows[1, k])) for k, c in enumerate(model.meshes) if c.rigid}
        state.rigid_upload.send()
        launch(collider_setup.rigid_mesh_transforms, dim=len(model.meshes),
               inputs=[state.rigid_upload.target, model.local_lower, model.local_upper, model.local_radius],
               outputs=[self._mesh_views[0], self._transforms], device=self.device)

    def _rigid_pose(self, k: int, collider, time):
        cached = self._rigid_poses.get(k)
        if cached is not None and cached[0] == time:
            row = np.asarray(cached[1])
            return row[:3], row[3:7], row[7]
        return collider.pose_at(time)

    def _measure_rigid_convexity(self) -> None:
        """A rigid mesh collider's convexity does not change: measured once, in its local space, for
        every pose slot."""
        state, model = self.state, self.model
        for k, collider in enumerate(model.meshes):
            edges = model.convexity_edges[k]
            if not collider.rigid or edges is None:
                continue
            local = model.rest_points[k]
            launch(collider_setup.mesh_frame_reset, dim=1, inputs=[self._mesh_views[0], k, -CONCAVITY_UNKNOWN],
                   outputs=[*state.mesh_step_bounds], device=self.device)
            launch(collider_setup.mesh_concavity, dim=len(edges), inputs=[local, local, edges, self._mesh_views[0], k],
                   device=self.device)

    def _measure_mesh(self, k: int) -> None:
        """Frame data of mesh collider k on the device: the points' largest displacement (motion),
        whether they all moved by one translation, bounds over the frame and at the current pose,
        and, for a closed one-piece mesh, its concavity at each substep pose."""
        state, model, dev = self.state, self.model, self.device
        edges = model.convexity_edges[k]
        init = CONCAVITY_UNKNOWN if edges is None else -CONCAVITY_UNKNOWN
        meshes, steps = self._mesh_views[0], state.mesh_step_bounds
        launch(collider_setup.mesh_frame_reset, dim=1, inputs=[meshes, k, init], outputs=[*steps], device=dev)
        prev, curr = state.mesh_prev[k], state.mesh_curr[k]
        launch(collider_setup.mesh_frame_motion, dim=len(curr), inputs=[prev, curr, meshes, k], outputs=[*steps],
               device=dev)
        launch(collider_setup.mesh_frame_bounds, dim=1, inputs=[meshes, k], outputs=[*steps], device=dev)
        if edges is not None:
            launch(collider_setup.mesh_concavity, dim=len(edges), inputs=[prev, curr, edges, meshes, k], device=dev)
