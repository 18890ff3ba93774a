"""The collision pipeline: what the frame loop and the solve call, per frame and per iteration.

``CollisionPipeline`` assembles the static ``model`` (frozen), the per-frame ``state`` (which holds
every BVH that is refitted), the kernel views of both and the collider ``poses``.  Per frame it poses the colliders and clears the per-vertex
records, runs pass 1 on the input (substepped, swept, with friction) and, from inside the solver's
loop, pass 2 after every iteration: one recorded launch, no host work, so it can sit in a captured
graph.  Then it reads the frame's report back."""

from __future__ import annotations

import logging
from typing import Sequence

import numpy as np
import warp as wp

from ..core.topology import triangulate, validate_faces
from ..core.validation import check_finite_points, check_map
from ..device import device_or_default
from ..kernels import collision as kc
from ..kernels import collider_setup
from ..kernels.collision_types import CapsuleColliders, ColliderTransforms, MeshColliders
from ..launch import launch
from .colliders import Collider
from .model import build_collision_model
from .poses import ColliderPoses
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

    ``face_vertex_counts`` and ``face_vertex_indices`` (the skin's polygons over its points) let pass 1
    tell a collider that went through the skin from one pressing into it or ploughing along it
    short of its middle: only the first captures (docs/collisions.md).  Without them every collider
    that crossed a vertex's input along its push is taken to have gone through the skin.

    Build one only when the scene has colliders (an empty collider list is an error).  It runs on
    ``device`` (None: ``device.default_device``), the skin's solver's.
    """

    def __init__(self, colliders: Sequence[Collider], num_skin_points: int, device: str | None = None, substeps: int = 4,
                 face_vertex_counts=None, face_vertex_indices=None):
        colliders = list(colliders)
        if not colliders:
            raise ValueError("CollisionPipeline needs at least one collider (build none for a scene without colliders)")
        if int(substeps) != substeps or substeps < 1:
            raise ValueError(f"collision substeps = {substeps!r}: must be an integer >= 1")
        if int(num_skin_points) != num_skin_points or num_skin_points < 1:
            raise ValueError(f"num_skin_points = {num_skin_points!r}: must be an integer >= 1")
        self.substeps = int(substeps)
        self.num_skin_points = int(num_skin_points)
        self.model = build_collision_model(colliders, device_or_default(device))
        self.device = self.model.device
        # Loaded now, so that the first resolve_iterate never compiles or loads inside a graph capture.
        wp.load_module(kc, device=self.device)
        self.state = CollisionState(self.model, self.num_skin_points, self.substeps)
        self._skin_triangles = self._fan_triangles(face_vertex_counts, face_vertex_indices)
        self._mesh_views, self._capsules, self._transforms = self._collider_structs()
        self.poses = ColliderPoses(self.model, self.state, self.substeps, self._mesh_views, self._capsules,
                                   self._transforms)
        self._weight_is_one = True  # state.weight holds 1 everywhere
        self._pass2_launches: dict = {}  # vec3 dtype -> recorded pass2_resolve launch
        self._time = None
        self._frame_started = False
        self._report_host = None  # frame_report's host buffers, made on its first call

    def _fan_triangles(self, face_vertex_counts, face_vertex_indices) -> wp.array | None:
        """The skin's polygons as fan triangles (a flat int32 array on the device), or None."""
        if face_vertex_counts is None and face_vertex_indices is None:
            return None
        if face_vertex_counts is None or face_vertex_indices is None:
            raise ValueError("CollisionPipeline: give both face_vertex_counts and face_vertex_indices, or neither")
        counts = np.asarray(face_vertex_counts, dtype=np.int64).ravel()
        indices = np.asarray(face_vertex_indices, dtype=np.int64).ravel()
        try:
            validate_faces(self.num_skin_points, counts, indices)
        except ValueError as exc:
            raise ValueError(f"CollisionPipeline: the skin's faces: {exc}") from None
        return wp.array(triangulate(counts, indices).ravel(), dtype=wp.int32, device=self.device)

    def _collider_structs(self):
        """Kernel views of the colliders.  Pass-1 substeps alternate two BVHs per moving mesh, so
        there are two mesh views: ``[0]`` ends a step on the main BVHs (what pass 2 uses), ``[1]``
        on the second ones."""
        model, state = self.model, self.state
        views = []
        for ids, prev_ids in ((state.mesh_ids, state.mesh_other_ids), (state.mesh_other_ids, state.mesh_ids)):
            meshes = MeshColliders()
            meshes.count = len(model.meshes)
            meshes.ids, meshes.prev_ids = ids, prev_ids
            meshes.swept_ids = state.mesh_swept_ids
            meshes.closed = model.mesh_closed
            meshes.thickness, meshes.friction_static = model.mesh_thickness, model.mesh_friction_static
            meshes.friction_kinetic = model.mesh_friction_kinetic
            meshes.motion = state.mesh_motion
            meshes.depth_reach = state.mesh_depth_reach
            meshes.swept_lower, meshes.swept_upper, meshes.lower, meshes.upper = state.mesh_bounds
            meshes.concavity = state.mesh_concavity
            meshes.translation = state.mesh_translation
            meshes.slots = self.substeps
            meshes.face_neighbors, meshes.face_first = model.face_neighbors, model.face_first
            views.append(meshes)

        capsules = CapsuleColliders()
        capsules.count = len(model.capsules)
        transforms = ColliderTransforms()
        transforms.mesh_rigid = model.mesh_rigid
        transforms.mesh_transform0, transforms.mesh_transform1, transforms.mesh_scale = state.rigid_pose
        transforms.capsule_transform0, transforms.capsule_transform1, transforms.capsule_shape = state.capsule_pose
        capsules.thickness, capsules.friction_static = model.capsule_thickness, model.capsule_friction_static
        capsules.friction_kinetic = model.capsule_friction_kinetic
        capsules.swept_lower, capsules.swept_upper, capsules.lower, capsules.upper = state.capsule_bounds
        return views, capsules, transforms

    def begin_frame(self, time_prev, time) -> None:
        """Start a frame: pose the colliders at ``time_prev`` (None on the first frame) and ``time``
        (:meth:`ColliderPoses.begin_frame`) and clear the per-vertex records of the frame's passes.
        Call outside any graph capture."""
        state, dev = self.state, self.device
        self.poses.begin_frame(time_prev, time)
        launch(collider_setup.begin_frame_reset, dim=self.num_skin_points, inputs=[],
               outputs=[state.records, state.candidate_count], device=dev)
        launch(kc.set_pass2_pose, dim=1, inputs=[1.0, self.substeps], outputs=[state.pass2_pose], device=dev)
        self._time = time
        self._frame_started = True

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

    def _pass1_points(self, previous, target) -> tuple[wp.array, wp.array, bool]:
        """Pass 1's start and end points on the device, and whether it has a start: with ``previous``
        None (a first frame) it starts at ``target``."""
        state = self.state
        target = self._skin_points(target, state.target_upload, "collision target points")
        has_previous = previous is not None
        previous = self._skin_points(previous, state.previous_upload, "collision previous points") if has_previous else target
        return previous, target, has_previous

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
        previous, target, has_previous = self._pass1_points(previous, target)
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
        previous, target, has_previous = self._pass1_points(previous, target)
        state = self.state
        steps = self.substeps // windows
        resolved = self._pass1(previous, target, has_previous, (window - 1) * steps + 1, window * steps)
        launch(kc.set_pass2_pose, dim=1, inputs=[window * steps / self.substeps, window * steps],
               outputs=[state.pass2_pose], device=self.device)
        return resolved

    def _pass1(self, previous: wp.array, target: wp.array, has_previous: bool, first: int, last: int) -> wp.array:
        """Pass-1 steps ``first`` to ``last`` (of ``substeps``) from ``previous`` to ``target``."""
        state, n, dev = self.state, self.num_skin_points, self.device
        state.candidate_count.zero_()
        state.records.captured.fill_(-1)
        launch(
            kc.broad_phase,
            dim=n,
            inputs=[previous, target, int(has_previous), self._mesh_views[0], self._capsules],
            outputs=[state.positions, state.candidates, state.candidate_count],
            device=dev,
        )
        if not has_previous:
            launch(collider_setup.history_reset, dim=len(state.records.history), inputs=[], outputs=[state.records],
                   device=dev)
            state.records.capture_direction.zero_()
        normals = state.records.input_normal
        normals.zero_()
        if self._skin_triangles is not None:
            launch(kc.accumulate_normals, dim=len(self._skin_triangles) // 3, inputs=[target, self._skin_triangles],
                   outputs=[normals], device=dev)
        substeps = self.substeps
        displacement_scale = 1.0 / substeps if has_previous else 0.0
        moving = [k for k, m in enumerate(state.mesh_moving) if m] if has_previous else []
        # Without a history: one deep step at the end of the steps.
        for k in range(first if has_previous else last, last + 1):
            s = k / substeps
            # Alternate the two BVHs of a moving mesh so that the last step ends on the main one.
            view = (last - k) % 2
            for m in moving:
                self.poses.pose_step(m, k, view)
            launch(
                kc.pass1_substep,
                dim=n,
                inputs=[
                    state.candidates, state.candidate_count, target, state.weight,
                    1.0 / (last - k + 1), s, k, displacement_scale,
                    int(not has_previous), last / substeps, self._mesh_views[view], self._capsules, self._transforms,
                ],
                outputs=[state.positions, state.records],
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
                inputs=[x_prev, x_next, state.weight, self._mesh_views[0], self._capsules, self._transforms,
                        state.pass2_pose],
                outputs=[state.records],
                device=self.device,
                record_cmd=True,
            )
            self._pass2_launches[x_prev.dtype] = recorded
        recorded.set_param_at_index(0, x_prev)
        recorded.set_param_at_index(1, x_next)
        recorded.launch()

    def carried_arrays(self) -> list[wp.array]:
        """The device arrays a frame leaves for the next (kernels.collision_types.CollisionRecords:
        the history, the capture directions and the contact cache): what a caller that solves a
        frame again, after a later one was enqueued, restores first."""
        records = self.state.records
        return [records.history, records.capture_direction, records.cache_collider, records.cache_face]

    def frame_report(self) -> dict:
        """This frame's collision statistics (reads the device counters back):

        pass1_resolved / pass2_resolved: vertices moved by pass 1 / by pass 2; pinched: vertices no
        sequential resolution could free (placed softly); max_penetration: deepest remaining intrusion
        into a collider's thickness after the last collision pass; candidates: vertices the pass-1
        broad phase sent to the narrow phase; queries: BVH queries of both passes (a vertex whose
        cached face decides its step against a convex collider makes none)."""
        if self._report_host is None:
            self._report_host = self.new_report_host()
        self.enqueue_report(self._report_host)
        wp.synchronize_device(self.device)
        return self.read_report(self._report_host)

    def new_report_host(self) -> tuple[wp.array, wp.array, wp.array]:
        """Host buffers for one frame's report (:meth:`enqueue_report`; pinned on CUDA): the counts,
        the deepest penetration and the candidates."""
        state, pinned = self.state, wp.get_device(self.device).is_cuda
        return tuple(wp.zeros(a.shape, dtype=a.dtype, device="cpu", pinned=pinned)
                     for a in (state.report_counts, state.report_deepest, state.candidate_count))

    def enqueue_report(self, host: tuple[wp.array, wp.array, wp.array]) -> None:
        """Enqueue this frame's report, counted on the device and copied into ``host``
        (:meth:`new_report_host`), for :meth:`read_report` once the device has done the frame: the
        next frame may be enqueued before it is read."""
        state = self.state
        state.report_counts.zero_()
        state.report_deepest.zero_()
        launch(
            kc.summarize,
            dim=self.num_skin_points,
            inputs=[state.records],
            outputs=[state.report_counts, state.report_deepest],
            device=self.device,
        )
        for buffer, source in zip(host, (state.report_counts, state.report_deepest, state.candidate_count)):
            wp.copy(buffer, source)

    def read_report(self, host: tuple[wp.array, wp.array, wp.array], time=None) -> dict:
        """The report :meth:`enqueue_report` copied into ``host`` (the figures of :meth:`frame_report`)
        of the frame at ``time`` (default: the frame begun last), once the device has done it."""
        counts, deepest, candidates = (a.numpy() for a in host)
        report = {
            "pass1_resolved": int(counts[kc.REPORT_PASS1]),
            "pass2_resolved": int(counts[kc.REPORT_PASS2]),
            "pinched": int(counts[kc.REPORT_PINCHED]),
            "max_penetration": float(deepest[0]),
            "candidates": int(candidates[0]),
            "queries": int(counts[kc.REPORT_QUERIES]),
        }
        if report["pinched"]:
            logger.warning(
                "collisions at time %s: %d pinched vertices resolved softly (deepest remaining penetration %.3g)",
                self._time if time is None else time, report["pinched"], report["max_penetration"],
            )
        return report
