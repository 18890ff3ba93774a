"""The two collision passes on the device: the collider model and per-frame state, pass 1 on the
input (substepped, swept, with friction) and pass 2 after every solver iteration."""

from __future__ import annotations

import logging
from typing import Sequence

import numpy as np
import warp as wp

from ..core.validation import check_finite_points, check_map
from ..kernels import collision as kc
from ..kernels import collision_frame
from ..kernels.collision_types import CapsuleColliders, ColliderFrames, MeshColliders
from ..launch import launch
from .colliders import CONCAVITY_UNKNOWN, Collider
from .model import CollisionModel
from .state import CollisionState, Upload

logger = logging.getLogger(__name__)


class CollisionPipeline:
    """Two-pass collision handling of one skin against a set of colliders.

    Per frame::

        cp.begin_frame(time_prev, time)                  # poses at both times, upload, refit
        resolved = cp.resolve_input(previous, target)    # pass 1 (wp.array vec3, owned by cp)
        out = deformer.solve(resolved, contacts=cp)      # pass 2 inside the solve
        cp.frame_report()

    A dynamic solve steps the frame in substeps, each against the colliders at its own time: after
    ``begin_frame`` and ``set_weight``, substep j of S calls ``resolve_window(previous, target, j,
    S)`` (pass 1 over the substep's share of the pass-1 steps) and its solve's pass 2 meets the
    colliders at the substep's end.

    Build one only when the scene has colliders (an empty collider list is an error).
    """

    def __init__(self, colliders: Sequence[Collider], num_skin_points: int, device="cpu", substeps: int = 4):
        colliders = list(colliders)
        if not colliders:
            raise ValueError("CollisionPipeline needs at least one collider (build none for a scene without colliders)")
        if int(substeps) != substeps or substeps < 1:
            raise ValueError(f"collision substeps = {substeps!r}: must be an integer >= 1")
        if int(num_skin_points) != num_skin_points or num_skin_points < 1:
            raise ValueError(f"num_skin_points = {num_skin_points!r}: must be an integer >= 1")
        self.substeps = int(substeps)
        self.num_skin_points = int(num_skin_points)
        self.model = CollisionModel(colliders, device)
        self.device = self.model.device
        # Loaded now, so that the first resolve_iterate never compiles or loads inside a graph capture.
        wp.load_module(kc, device=self.device)
        self.state = CollisionState(self.model, self.num_skin_points, self.substeps)
        self._mesh_views, self._capsules, self._frames = self._collider_structs()
        self._bvh_pose: dict[int, tuple] = {}  # id(wp.Mesh) -> pose tag of the points it holds
        self._versions = iter(range(1 << 62))  # pose content versions (see _MeshPoses)
        # Per mesh collider: (previous, current) pose versions its frame data was computed for.
        self._mesh_frame_key: list[tuple | None] = [None] * len(self.model.meshes)
        self._other_ids = [m.id for m in self.model.bvh]  # what state.mesh_other_ids holds
        self._swept_ids = [0] * len(self.model.meshes)  # what state.mesh_swept_ids holds
        self._poses: dict[int, tuple] = {}  # capsule index -> (time, pose), reused when time_prev repeats
        self._rigid_poses: dict[int, tuple] = {}  # rigid mesh index -> (time, pose row), likewise
        self._measure_rigid_convexity()
        self._weight_is_one = True  # state.weight holds 1 everywhere
        self._pass2_launches: dict = {}  # vec3 dtype -> recorded pass2_resolve launch
        self._time = None
        self._frame_started = False

    def _collider_structs(self):
        """Kernel views of the colliders.  Pass-1 substeps alternate two BVHs per moving mesh, so
        there are two mesh views: ``[0]`` ends a step on the main BVHs (what pass 2 uses), ``[1]``
        on the second ones."""
        model, state = self.model, self.state
        views = []
        rigid = wp.array([int(r) for r in model.rigid], dtype=wp.int32, device=self.device)
        for ids, prev_ids in ((state.mesh_ids, state.mesh_other_ids), (state.mesh_other_ids, state.mesh_ids)):
            meshes = MeshColliders()
            meshes.count = len(model.meshes)
            meshes.ids, meshes.prev_ids = ids, prev_ids
            meshes.swept_ids = state.mesh_swept_ids
            meshes.closed = wp.array([int(c.closed) for c in model.meshes], dtype=wp.int32, device=self.device)
            meshes.thickness, meshes.friction_static, meshes.friction_kinetic = model.settings_arrays(model.meshes)
            meshes.motion = state.mesh_motion
            meshes.depth_reach = state.mesh_depth_reach
            meshes.swept_lower, meshes.swept_upper, meshes.lower, meshes.upper = state.mesh_bounds
            meshes.concavity = state.mesh_concavity
            meshes.translation = state.mesh_translation
            meshes.slots = self.substeps
            views.append(meshes)

        capsules = CapsuleColliders()
        capsules.count = len(model.capsules)
        frames = ColliderFrames()
        frames.mesh_rigid = rigid
        frames.mesh_frame0, frames.mesh_frame1, frames.mesh_scale = state.rigid_pose
        frames.capsule_frame0, frames.capsule_frame1, frames.capsule_shape = state.capsule_pose
        capsules.thickness, capsules.friction_static, capsules.friction_kinetic = model.settings_arrays(model.capsules)
        capsules.swept_lower, capsules.swept_upper, capsules.lower, capsules.upper = state.capsule_bounds
        return views, capsules, frames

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
        launch(collision_frame.interpolate_points, dim=len(mesh.points),
                  inputs=[state.mesh_prev[k], state.mesh_curr[k], s], outputs=[mesh.points], device=self.device)
        mesh.refit()
        self._bvh_pose[id(mesh)] = tag

    # -- per frame --------------------------------------------------------------------------------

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
            other_ids[k] = model.start_bvh(k).id if moving else model.bvh[k].id
            if key != self._mesh_frame_key[k]:
                self._mesh_frame_key[k] = key
                self._measure_mesh(k)
            if moving:
                swept_ids[k] = model.swept_bvh(k, state.mesh_prev[k], state.mesh_curr[k]).id
            # The main BVH holds the current pose before any pass: pass 2 may run without pass 1,
            # and its launch (inside a captured graph) must find nothing to pose.  Pass 1 alternates
            # it with the second BVH and ends with it at the current pose again.
            self._pose_bvh(model.bvh[k], k, 1.0)
        if other_ids != self._other_ids:
            state.mesh_other_ids_upload.host[:] = other_ids
            state.mesh_other_ids_upload.send()
            self._other_ids = other_ids
        if swept_ids != self._swept_ids:
            state.mesh_swept_ids_upload.host[:] = swept_ids
            state.mesh_swept_ids_upload.send()
            self._swept_ids = swept_ids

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
            launch(collision_frame.capsule_frame, dim=nc,
                      inputs=[state.capsule_upload.target, self._capsules.thickness],
                      outputs=[*state.capsule_pose, *state.capsule_bounds], device=dev)

        launch(collision_frame.begin_frame_reset, dim=self.num_skin_points, inputs=[],
                  outputs=[state.flags, state.penetration, state.queries, state.candidate_count], device=dev)
        launch(kc.set_pass2_pose, dim=1, inputs=[1.0, self.substeps], outputs=[state.pass2_pose], device=dev)
        self._time = time
        self._frame_started = True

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
        views = self._mesh_views[0]
        launch(collision_frame.rigid_mesh_frame, dim=len(model.meshes),
                  inputs=[state.rigid_upload.target, self._frames.mesh_rigid, model.local_lower, model.local_upper,
                          model.local_radius, views.thickness],
                  outputs=[*state.rigid_pose, state.mesh_motion, state.mesh_depth_reach, *state.mesh_bounds],
                  device=self.device)

    def _rigid_pose(self, k: int, collider, time):
        cached = self._rigid_poses.get(k)
        if cached is not None and cached[0] == time:
            row = np.asarray(cached[1])
            return row[:3], row[3:7], row[7]
        return collider.pose_at(time)

    def _measure_rigid_convexity(self) -> None:
        """A rigid mesh collider's convexity does not change: measured once, in its own frame, for
        every pose slot."""
        state, model = self.state, self.model
        for k, collider in enumerate(model.meshes):
            edges = model.convexity_edges[k]
            if not collider.rigid or edges is None:
                continue
            local = model.bvh[k].points
            launch(collision_frame.mesh_frame_reset, dim=1, inputs=[k, self.substeps, -CONCAVITY_UNKNOWN],
                      outputs=[state.mesh_motion, *state.mesh_bounds, *state.mesh_step_bounds, state.mesh_concavity],
                      device=self.device)
            launch(collision_frame.mesh_concavity, dim=len(edges), inputs=[local, local, edges, self.substeps, k],
                      outputs=[state.mesh_concavity], device=self.device)

    def _measure_mesh(self, k: int) -> None:
        """Frame data of mesh collider k on the device: the points' largest displacement (motion),
        whether they all moved by one translation, bounds over the frame and at the current pose,
        and, for a closed one-piece mesh, its concavity at each substep pose."""
        state, model, dev = self.state, self.model, self.device
        edges = model.convexity_edges[k]
        init = CONCAVITY_UNKNOWN if edges is None else -CONCAVITY_UNKNOWN
        lower, upper = state.mesh_bounds[2], state.mesh_bounds[3]
        swept_lower, swept_upper = state.mesh_bounds[0], state.mesh_bounds[1]
        steps = state.mesh_step_bounds
        launch(collision_frame.mesh_frame_reset, dim=1, inputs=[k, self.substeps, init],
                  outputs=[state.mesh_motion, swept_lower, swept_upper, lower, upper, *steps, state.mesh_concavity],
                  device=dev)
        prev, curr = state.mesh_prev[k], state.mesh_curr[k]
        launch(collision_frame.mesh_frame_motion, dim=len(curr), inputs=[prev, curr, k],
                  outputs=[state.mesh_motion, swept_lower, swept_upper, lower, upper, *steps], device=dev)
        launch(collision_frame.mesh_frame_bounds, dim=1, inputs=[k, self._mesh_views[0].thickness],
                  outputs=[state.mesh_motion, state.mesh_depth_reach, swept_lower, swept_upper, lower, upper, *steps,
                           state.mesh_translation], device=dev)
        if edges is not None:
            launch(collision_frame.mesh_concavity, dim=len(edges), inputs=[prev, curr, edges, self.substeps, k],
                      outputs=[state.mesh_concavity], device=dev)

    def _skin_points(self, points, upload: Upload, what: str) -> wp.array:
        """``points`` as a vec3f array on the device: used directly when it already is one, else
        converted into ``upload``'s array."""
        staging = upload.target
        n = self.num_skin_points
        if isinstance(points, wp.array):
            if points.shape != (n,) or points.dtype not in (wp.vec3f, wp.vec3d):
                raise ValueError(f"{what}: expected a wp.array of {n} vec3, got shape {points.shape} dtype {points.dtype}")
            if points.dtype == wp.vec3f and points.device == self.device:
                return points
            if points.device != self.device:
                points = points.to(self.device)
            launch(kc.to_vec3f, dim=n, inputs=[points, staging], device=self.device)
            return staging
        array = np.asarray(points, dtype=np.float64)
        if array.shape != (n, 3):
            raise ValueError(f"{what}: expected shape ({n}, 3), got {array.shape}")
        check_finite_points(array, what)
        np.copyto(upload.host, array, casting="same_kind")
        upload.send()
        return staging

    def set_weight(self, collision_weight) -> None:
        """Scale every vertex's corrections by ``collision_weight`` ((N,) in [0, 1]; None = 1)."""
        n = self.num_skin_points
        if collision_weight is None:
            if not self._weight_is_one:
                self.state.weight.fill_(1.0)
                self._weight_is_one = True
            return
        self._weight_is_one = False
        if isinstance(collision_weight, wp.array):
            if collision_weight.shape != (n,) or collision_weight.dtype != wp.float32:
                raise ValueError(
                    f"collision weight: expected a float32 wp.array of {n} values, got shape "
                    f"{collision_weight.shape} dtype {collision_weight.dtype}"
                )
            wp.copy(self.state.weight, collision_weight)
        else:
            w = check_map(np.asarray(collision_weight, dtype=np.float64).reshape(-1), "collision_weight", n,
                          "collision weight")
            np.copyto(self.state.weight_upload.host, w, casting="same_kind")
            self.state.weight_upload.send()

    def resolve_input(self, previous, target, collision_weight=None) -> wp.array:
        """Pass 1: move every vertex from ``previous`` (this skin's resolved output of the previous
        frame; None on the first frame) to ``target`` (this frame's input, world space) in
        ``substeps`` steps against the colliders moving from their previous to their current pose.

        On the first frame the input is pushed out of the colliders (from any depth for closed
        meshes).  ``collision_weight`` (N,) in [0, 1] scales each vertex's corrections (0 ignores
        collisions).  Returns a wp.array of vec3 owned by the pipeline (overwritten next frame)."""
        if not self._frame_started:
            raise RuntimeError("CollisionPipeline.resolve_input: call begin_frame(time_prev, time) first")
        state = self.state
        target = self._skin_points(target, state.target_upload, "collision target points")
        has_previous = previous is not None
        previous = self._skin_points(previous, state.previous_upload, "collision previous points") if has_previous else target
        self.set_weight(collision_weight)
        return self._pass1(previous, target, has_previous, 1, self.substeps)

    def resolve_window(self, previous, target, window: int, windows: int) -> wp.array:
        """Pass 1 over window ``window`` (1 to ``windows``) of the frame: the pass-1 steps from
        (window - 1) / windows to window / windows of the frame, with the colliders interpolated at
        their times, from ``previous`` (the skin at the window's start; None on a first frame) to
        ``target`` (the input at the window's end), with the weight of the last ``set_weight``.  Pass
        2 then meets the colliders at the window's end.  ``substeps`` must be a multiple of
        ``windows``.  Returns the resolved points (owned by the pipeline)."""
        if not self._frame_started:
            raise RuntimeError("CollisionPipeline.resolve_window: call begin_frame(time_prev, time) first")
        if windows < 1 or self.substeps % windows or not 1 <= window <= windows:
            raise ValueError(f"resolve_window: window {window} of {windows} does not divide the "
                             f"{self.substeps} pass-1 steps of a frame")
        state = self.state
        target = self._skin_points(target, state.target_upload, "collision target points")
        has_previous = previous is not None
        previous = self._skin_points(previous, state.previous_upload, "collision previous points") if has_previous else target
        steps = self.substeps // windows
        resolved = self._pass1(previous, target, has_previous, (window - 1) * steps + 1, window * steps)
        launch(kc.set_pass2_pose, dim=1, inputs=[window * steps / self.substeps, window * steps],
                  outputs=[state.pass2_pose], device=self.device)
        return resolved

    def _pass1(self, previous: wp.array, target: wp.array, has_previous: bool, first: int, last: int) -> wp.array:
        """Pass-1 steps ``first`` to ``last`` (of ``substeps``) from ``previous`` to ``target``."""
        state, n, dev = self.state, self.num_skin_points, self.device
        state.candidate_count.zero_()
        state.captured.fill_(-1)
        launch(
            kc.broad_phase,
            dim=n,
            inputs=[previous, target, int(has_previous), self._mesh_views[0], self._capsules],
            outputs=[state.positions, state.candidates, state.candidate_count],
            device=dev,
        )
        if not has_previous:
            launch(collision_frame.history_reset, dim=len(state.history), inputs=[], outputs=[state.history],
                      device=dev)
            state.capture_direction.zero_()
        substeps = self.substeps
        displacement_scale = 1.0 / substeps if has_previous else 0.0
        moving = [k for k, m in enumerate(state.mesh_moving) if m] if has_previous else []
        # Without a history: one deep step at the end of the steps.
        for k in range(first if has_previous else last, last + 1):
            s = k / substeps
            # Alternate the two BVHs of a moving mesh so that the last step ends on the main one.
            view = (last - k) % 2
            for m in moving:
                end_bvh, start_bvh = (self.model.bvh[m], self.model.bvh_start[m])[:: 1 - 2 * view]
                self._pose_bvh(start_bvh, m, (k - 1) / substeps)
                self._pose_bvh(end_bvh, m, s)
                self.model.sweep(m, start_bvh.points, end_bvh.points)
            launch(
                kc.pass1_substep,
                dim=n,
                inputs=[
                    state.candidates, state.candidate_count, target, state.weight,
                    1.0 / (last - k + 1), s, k, displacement_scale,
                    int(not has_previous), last / substeps, self._mesh_views[view], self._capsules, self._frames,
                ],
                outputs=[state.positions, state.flags, state.penetration, state.cache_collider, state.cache_face,
                         state.queries, state.history, state.captured, state.capture_direction],
                device=dev,
            )
        return state.positions

    def resolve_iterate(self, x_prev: wp.array, x_next: wp.array) -> None:
        """Pass 2: resolve the move ``x_prev -> x_next`` of one solver iteration hard, in place on
        ``x_next`` (vec3f or vec3d arrays of the skin on the pipeline's device).  Only launches a
        kernel (a launch recorded once per dtype): no host synchronisation, no allocation, so it can
        sit inside a captured graph."""
        if x_prev.dtype != x_next.dtype or x_prev.shape != (self.num_skin_points,) or x_next.shape != x_prev.shape:
            raise ValueError(
                f"resolve_iterate: expected two arrays of {self.num_skin_points} vec3 of one dtype, "
                f"got {x_prev.shape} {x_prev.dtype} and {x_next.shape} {x_next.dtype}"
            )
        recorded = self._pass2_launches.get(x_prev.dtype)
        if recorded is None:
            state = self.state
            kernel = wp.overload(kc.pass2_resolve, {"x_prev": wp.array(dtype=x_prev.dtype), "x_next": wp.array(dtype=x_prev.dtype)})
            recorded = wp.launch(
                kernel,
                dim=self.num_skin_points,
                inputs=[x_prev, x_next, state.weight, self._mesh_views[0], self._capsules, self._frames,
                        state.pass2_pose],
                outputs=[state.flags, state.penetration, state.cache_collider, state.cache_face, state.queries,
                         state.history, state.captured, state.capture_direction],
                device=self.device,
                record_cmd=True,
            )
            self._pass2_launches[x_prev.dtype] = recorded
        recorded.set_param_at_index(0, x_prev)
        recorded.set_param_at_index(1, x_next)
        recorded.launch()

    def frame_report(self) -> dict:
        """This frame's collision statistics (reads the device counters back):

        pass1_resolved / pass2_resolved: vertices moved by pass 1 / by pass 2; pinched: vertices no
        sequential resolution could free (placed softly); max_penetration: deepest remaining intrusion
        into a collider's thickness after the last collision pass; candidates: vertices the pass-1
        broad phase sent to the narrow phase; queries: BVH queries of both passes (a vertex whose
        cached face decides its step against a convex collider makes none)."""
        state = self.state
        state.report_counts.zero_()
        state.report_deepest.zero_()
        launch(
            kc.summarize,
            dim=self.num_skin_points,
            inputs=[state.flags, state.penetration, state.queries],
            outputs=[state.report_counts, state.report_deepest],
            device=self.device,
        )
        counts = state.report_counts.numpy()
        report = {
            "pass1_resolved": int(counts[kc.REPORT_PASS1]),
            "pass2_resolved": int(counts[kc.REPORT_PASS2]),
            "pinched": int(counts[kc.REPORT_PINCHED]),
            "max_penetration": float(state.report_deepest.numpy()[0]),
            "candidates": int(state.candidate_count.numpy()[0]),
            "queries": int(counts[kc.REPORT_QUERIES]),
        }
        if report["pinched"]:
            logger.warning(
                "collisions at time %s: %d pinched vertices resolved softly (deepest remaining penetration %.3g)",
                self._time, report["pinched"], report["max_penetration"],
            )
        return report
