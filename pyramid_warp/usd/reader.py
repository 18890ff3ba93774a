"""Each skin's points per frame: time-sampled points or UsdSkel (blend shapes, then linear blend
skinning) run in Warp kernels, its rest (bind) pose, and the authored sample times of what moves it.

Points are handed to the solver in a *solve frame*: world space translated to a point near the mesh
(:class:`SolveFrame`).  The translation is folded into the float64 matrices before they become float32,
so a character 1e5 units from the origin is solved with the precision it has at the origin, and a
mesh carried rigidly by its parent gives the solver bit-identical input every frame.

Matrices read from USD are row-vector (``p' = [p, 1] M``, translation in row 3), kept in float64."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp
from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt

from ..core.validation import report_non_finite
from ..errors import InputError
from ..kernels import skinning
from ..launch import launch
from .schema import REST_POINTS_ATTR
from .vt import vec3f_array
from .stage import SkelBinding, find_skel_bindings, format_time, snap_time


def local_to_world(prim: Usd.Prim, t: float) -> np.ndarray:
    """The prim's local-to-world matrix at ``t`` (row-vector, float64)."""
    return np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode(t)), dtype=np.float64)


def apply_row_transform(points: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    return np.asarray(points, np.float64) @ matrix[:3, :3] + matrix[3, :3]


def world_to_local(world_points: np.ndarray, local_to_world_matrix: np.ndarray) -> np.ndarray:
    """Invert the prim transform: local = (world - T) @ inv(R), as float32 for ``point3f[]``."""
    inverse = np.linalg.inv(local_to_world_matrix)
    return apply_row_transform(world_points, inverse).astype(np.float32)


@dataclass(frozen=True)
class SolveFrame:
    """World space translated by ``anchor + offset`` (float64): solve = world - anchor - offset.

    ``anchor`` is a translation read from USD as it is (the mesh's or the skeleton's), ``offset`` a
    small vector to the middle of the mesh.  Kept apart, their difference to a transform's own
    translation is exact, so a mesh carried by its parent gets the same matrix every frame."""

    anchor: np.ndarray
    offset: np.ndarray

    @classmethod
    def world(cls) -> "SolveFrame":
        return cls(np.zeros(3), np.zeros(3))

    def shift(self, translation: np.ndarray) -> np.ndarray:
        """A transform's translation in this frame."""
        return (np.asarray(translation, np.float64) - self.anchor) - self.offset

    def into(self, matrix: np.ndarray) -> np.ndarray:
        """A row-vector local-to-world matrix made local-to-solve."""
        out = np.array(matrix, dtype=np.float64)
        out[3, :3] = self.shift(out[3, :3])
        return out


class SkinSource:
    """One deformable mesh of the input stage: fixed topology, and its world-space points per frame.

    ``kind`` is ``"skel"`` (UsdSkel blend shapes and linear blend skinning, run in Warp kernels on
    ``device``),
    ``"points"`` (time-sampled points) or ``"xform"`` (static points under an animated transform).
    A mesh where nothing animates is rejected.
    """

    def __init__(self, prim: Usd.Prim, skel_binding: SkelBinding | None, device, reference_time: float):
        self.prim = prim
        self.path = prim.GetPath()
        self.mesh = UsdGeom.Mesh(prim)
        self.device = wp.get_device(device)
        self.warnings: list[str] = []
        self.points_query = Usd.AttributeQuery(self.mesh.GetPointsAttr())
        points = self.points_query.Get(Usd.TimeCode(reference_time))
        if points is None or len(points) == 0:
            raise InputError(f"prim {self.path}: the mesh has no points")
        self.num_points = len(points)
        self.face_vertex_counts, self.face_vertex_indices = self._read_topology(reference_time)

        self._skin = None
        if skel_binding is not None:
            self.kind = "skel"
            self._skin = _SkelSkinner(self, skel_binding, reference_time)
        elif self.points_query.ValueMightBeTimeVarying():
            self.kind = "points"
        elif world_transform_might_vary(prim):
            self.kind = "xform"
        else:
            samples = self.mesh.GetPointsAttr().GetNumTimeSamples()
            held = (f"its points have {'one time sample' if samples == 1 else f'{samples} time samples'} (held: "
                    "the same at every frame)" if samples else "its points have no time samples")
            raise InputError(
                f"prim {self.path}: {held}, it is not skinned (UsdSkel) and its transform is not animated; "
                "there is no animation to deform"
            )
        reference = np.asarray(points, np.float64)
        self._local_centre = 0.5 * (reference.min(axis=0) + reference.max(axis=0))

    # --- topology -----------------------------------------------------------------------------

    def _read_topology(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        counts_attr = self.mesh.GetFaceVertexCountsAttr()
        indices_attr = self.mesh.GetFaceVertexIndicesAttr()
        counts = counts_attr.Get(Usd.TimeCode(t))
        indices = indices_attr.Get(Usd.TimeCode(t))
        if counts is None or indices is None or len(counts) == 0:
            raise InputError(f"prim {self.path}: the mesh has no faces (faceVertexCounts/faceVertexIndices)")
        counts = np.asarray(counts, np.int32)
        indices = np.asarray(indices, np.int32)
        for attr, reference in ((counts_attr, counts), (indices_attr, indices)):
            for sample_time in attr.GetTimeSamples():
                value = np.asarray(attr.Get(sample_time), np.int32)
                if value.shape != reference.shape or not np.array_equal(value, reference):
                    raise InputError(
                        f"prim {self.path}: {attr.GetName()} changes at frame {format_time(sample_time)}; the topology "
                        "must stay the same over the whole animation"
                    )
        ok, reason = UsdGeom.Mesh.ValidateTopology(Vt.IntArray.FromNumpy(indices), Vt.IntArray.FromNumpy(counts),
                                                   self.num_points)
        if not ok:
            raise InputError(f"prim {self.path}: invalid topology: {reason}")
        if self.mesh.GetOrientationAttr().Get(Usd.TimeCode(t)) == UsdGeom.Tokens.leftHanded:
            indices = _reverse_winding(counts, indices)
        holes = self.mesh.GetHoleIndicesAttr().Get(Usd.TimeCode(t))
        if holes is not None and len(holes):
            counts, indices = _drop_faces(counts, indices, np.asarray(holes, np.int64))
        return counts, indices

    # --- per frame ----------------------------------------------------------------------------

    def local_to_world(self, t: float) -> np.ndarray:
        """The mesh's own local-to-world at ``t``: the space its written points live in (the output
        blocks skinning, so the mesh's transform applies there even for skinned inputs)."""
        return local_to_world(self.prim, t)

    def solve_frame(self, t: float) -> SolveFrame:
        """The frame this skin's input at ``t`` is best solved in: anchored at the mesh's own
        translation (the skeleton's, when skinned), offset to the middle of its points."""
        if self._moves_with_skeleton:
            return self._skin.solve_frame(t)
        matrix = self.local_to_world(t)
        return SolveFrame(matrix[3, :3].copy(), self._local_centre @ matrix[:3, :3])

    def world_points(self, t: float, frame: SolveFrame | None = None) -> wp.array:
        """Input points at ``t`` as a new ``wp.array(dtype=wp.vec3)`` on the device, in ``frame``
        (world space when None)."""
        frame = frame or SolveFrame.world()
        if self.kind == "skel":
            return self._skin.skin(t, frame)
        local = self.authored_points(t)
        out = wp.empty(self.num_points, dtype=wp.vec3, device=self.device)
        launch(skinning.transform_points, dim=self.num_points,
               inputs=[wp.array(local, dtype=wp.vec3, device=self.device),
                       wp.mat44(frame.into(self.local_to_world(t)).T.astype(np.float32))],
               outputs=[out], device=self.device)
        return out

    def to_local(self, points: np.ndarray, t: float, frame: SolveFrame) -> np.ndarray:
        """Points in ``frame`` -> the mesh's local space at ``t`` (float32, what the output writes)."""
        return world_to_local(points, frame.into(self.local_to_world(t)))

    def input_local_points(self, t: float) -> np.ndarray:
        """The input's points at ``t`` in the mesh's local space (what the output shows unsolved)."""
        if self.kind == "skel":
            frame = self.solve_frame(t)
            return self.to_local(self.world_points(t, frame).numpy(), t, frame)
        return self.authored_points(t)

    def authored_points(self, t: float) -> np.ndarray:
        """The mesh's own ``points`` at ``t``, mesh-local (unskinned for skel inputs), checked."""
        points = self.points_query.Get(Usd.TimeCode(t))
        return self._checked_points(points, t)

    def _checked_points(self, points, t: float) -> np.ndarray:
        if points is None:
            raise InputError(f"prim {self.path}, frame {format_time(t)}: no points")
        points = np.asarray(points, dtype=np.float32)
        if len(points) != self.num_points:
            raise InputError(
                f"prim {self.path}, frame {format_time(t)}: {len(points)} points instead of {self.num_points}; the "
                "topology must stay the same over the whole animation"
            )
        report_non_finite(points, f"prim {self.path}, frame {format_time(t)}")
        return points

    # --- rest pose ----------------------------------------------------------------------------

    def rest_points(self, rest_frame: float | None, first_time: float,
                    frame: SolveFrame | None = None) -> tuple[np.ndarray, str]:
        """Rest (bind) points in ``frame`` (world space when None) and where they came from.

        Order: ``rest_frame`` (the input at that frame) if given; else the ``pyramid:restPoints``
        attribute (mesh-local, placed like the input at ``first_time``); else the UsdSkel bind pose
        (the points as UsdSkel skins them with the skeleton in its bind pose, without blend shapes,
        through the skeleton's transform at ``first_time``; a mesh moved by blend shapes only: its
        points through its own transform); else the input at ``first_time``."""
        frame = frame or SolveFrame.world()
        if rest_frame is not None:
            return (self.world_points(rest_frame, frame).numpy().astype(np.float64),
                    f"frame {format_time(rest_frame)} (--rest-frame)")
        attr = self.prim.GetAttribute(REST_POINTS_ATTR)
        if attr and attr.HasValue():
            local = attr.Get(Usd.TimeCode(first_time))
            if local is None or len(local) != self.num_points:
                raise InputError(f"prim {self.path}: {REST_POINTS_ATTR} has {0 if local is None else len(local)} points, "
                                 f"the mesh has {self.num_points}")
            local = np.asarray(local, np.float64)
            report_non_finite(local, f"prim {self.path}: {REST_POINTS_ATTR}")
            return self._place_like_input(local, first_time, frame), REST_POINTS_ATTR
        if self.kind == "skel":
            local = self.authored_points(first_time)
            return self._place_like_input(local, first_time, frame), "UsdSkel bind pose"
        return (self.world_points(first_time, frame).numpy().astype(np.float64),
                f"first frame ({format_time(first_time)})")

    def _place_like_input(self, local: np.ndarray, t: float, frame: SolveFrame) -> np.ndarray:
        if self._moves_with_skeleton:
            return apply_row_transform(self._skin.bind_pose(local, t), frame.into(self._skin.skeleton_to_world(t)))
        return apply_row_transform(local, frame.into(self.local_to_world(t)))

    # --- facts for inspect and the writer -----------------------------------------------------

    @property
    def skinned(self) -> bool:
        return self.kind == "skel"

    @property
    def _moves_with_skeleton(self) -> bool:
        """Skinned by joints: its input lives in the skeleton's space (else in the mesh's own)."""
        return self.kind == "skel" and self._skin.has_joints

    def input_sample_times(self) -> np.ndarray:
        """Authored sample times (snapped, increasing) of what moves this skin's input: its points,
        and what UsdSkel moves it by (skinned: see :func:`skel_binding_sample_times`) or the
        transforms above it."""
        times = set(self.mesh.GetPointsAttr().GetTimeSamples())
        if self.kind == "skel":
            times.update(self._skin.sample_times())
        else:
            times.update(xform_chain_sample_times(self.prim))
        return np.array(sorted({snap_time(t) for t in times}), dtype=np.float64)

    def time_sample_range(self) -> tuple[float, float] | None:
        """First and last authored sample of what moves this skin (for stages without a range)."""
        times = self.input_sample_times()
        return (float(times[0]), float(times[-1])) if len(times) else None

    def check_point_counts(self) -> None:
        """Raise InputError naming the first time sample whose point count differs (``inspect``
        reads every sample; ``deform`` finds it at that frame)."""
        attr = self.mesh.GetPointsAttr()
        for t in attr.GetTimeSamples():
            value = attr.Get(t)
            if value is None or len(value) != self.num_points:
                self._checked_points(value, t)


def xform_chain_sample_times(prim: Usd.Prim) -> set[float]:
    """Authored sample times of the transform ops of ``prim`` and of its ancestors up to the first
    ``!resetXformStack!`` (what its local-to-world depends on)."""
    times: set[float] = set()
    while prim and not prim.IsPseudoRoot():
        xformable = UsdGeom.Xformable(prim)
        if xformable:
            times.update(xformable.GetTimeSamples())
            if xformable.GetResetXformStack():
                break
        prim = prim.GetParent()
    return times


def skeleton_sample_times(skeleton_query: UsdSkel.SkeletonQuery) -> set[float]:
    """Authored sample times of a skeleton's animation and of the transforms placing it."""
    times = xform_chain_sample_times(skeleton_query.GetSkeleton().GetPrim())
    anim = skeleton_query.GetAnimQuery()
    if anim:
        times.update(anim.GetJointTransformTimeSamples())
    return times


def skel_binding_sample_times(binding: SkelBinding) -> set[float]:
    """Authored sample times of what moves a UsdSkel-bound mesh: its skeleton's animation and
    placement when joints influence it, else its own transforms (a mesh moved by blend shapes only
    stays under them); and its animation's blend-shape weights when it has blend shapes."""
    query = binding.skinning_query
    if query.HasJointInfluences():
        times = skeleton_sample_times(binding.skeleton_query)
    else:
        times = xform_chain_sample_times(query.GetPrim())
    anim = binding.skeleton_query.GetAnimQuery()
    if query.HasBlendShapes() and anim:
        times.update(anim.GetBlendShapeWeightTimeSamples())
    return times


def world_transform_might_vary(prim: Usd.Prim) -> bool:
    """Whether the prim's local-to-world may change over time (its own ops or an ancestor's)."""
    while prim and not prim.IsPseudoRoot():
        xformable = UsdGeom.Xformable(prim)
        if xformable and xformable.TransformMightBeTimeVarying():
            return True
        if xformable and xformable.GetResetXformStack():
            return False
        prim = prim.GetParent()
    return False


def _reverse_winding(counts: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """Each face's corners (i0, i_{n-1}, ..., i1): a ``leftHanded`` mesh as the right-handed faces
    the solver reads.  The first corner stays first, so fan triangulation picks the same diagonals."""
    starts = np.concatenate(([0], np.cumsum(counts)[:-1]))
    face = np.repeat(np.arange(len(counts)), counts)
    corner = np.arange(len(indices)) - starts[face]
    return indices[np.where(corner == 0, starts[face], starts[face] + counts[face] - corner)]


def _drop_faces(counts: np.ndarray, indices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    keep = np.ones(len(counts), bool)
    keep[faces[(faces >= 0) & (faces < len(counts))]] = False
    return counts[keep], indices[np.repeat(keep, counts)]


class _SkelSkinner:
    """UsdSkel on the device: the mesh's blend shapes added to its points, then linear blend
    skinning.  Static influences and blend-shape offsets are uploaded once; per frame, one matrix per
    joint (geomBind x skinning transform x skeleton-to-solve, chained on the host in float64) and one
    weight per blend sub-shape.  Dual-quaternion skinning runs on the host (UsdSkel's own), after the
    blend shapes.  A mesh with blend shapes and no joint influences stays in its own space, placed by
    its own transform (as UsdSkel leaves it)."""

    def __init__(self, skin: SkinSource, binding: SkelBinding, t: float):
        self._skin_source = skin
        self._binding = binding
        self._skel_query = binding.skeleton_query
        self._query = binding.skinning_query
        self._skeleton_prim = self._skel_query.GetSkeleton().GetPrim()
        path = skin.path
        #: Whether joints move the points (else only blend shapes do, in the mesh's own space).
        self.has_joints = self._query.HasJointInfluences()
        self._blend_shapes = _BlendShapes(skin, binding) if self._query.HasBlendShapes() else None
        self._linear = self._query.GetSkinningMethod() == UsdSkel.Tokens.classicLinear
        if self.has_joints and not self._linear:
            skin.warnings.append(f"prim {path}: {self._query.GetSkinningMethod()} skinning runs on the CPU (UsdSkel)")
        self._joints_at: tuple[float, np.ndarray] | None = None
        self._rest_time_varying = skin.points_query.ValueMightBeTimeVarying()
        self._rest = None if self._rest_time_varying else self._upload_rest(t)
        if not self.has_joints:
            return
        mapper = self._query.GetJointMapper()
        self._mapper = mapper if mapper is not None and not mapper.IsNull() else None
        local_order = self._query.GetJointOrder()
        num_joints = len(local_order) if local_order else len(self._skel_query.GetJointOrder())
        if self._mapper is not None:
            self._identity_targets = Vt.Matrix4dArray([Gf.Matrix4d(1.0)] * num_joints)
        device = skin.device
        indices, weights = self._query.ComputeVaryingJointInfluences(skin.num_points, Usd.TimeCode(t))
        per_point = self._query.GetNumInfluencesPerComponent()
        indices = np.asarray(indices, np.int32).reshape(skin.num_points, per_point)
        weights = np.asarray(weights, np.float32).reshape(skin.num_points, per_point)
        _check_joint_indices(path, indices, num_joints, "skel:joints" if local_order else
                             f"skeleton {self._skeleton_prim.GetPath()}")
        self._joint_indices = wp.array(indices, dtype=wp.int32, device=device)
        self._joint_weights = wp.array(weights, dtype=wp.float32, device=device)
        # The mean skinned point is linear in the joint matrices: per joint, the mean over the
        # points of w * [p, 1] (through geomBind at skinning), so the solve frame can sit there.
        rest = skin.authored_points(t).astype(np.float64)
        influenced = weights != 0.0
        point_of = np.broadcast_to(np.arange(skin.num_points)[:, None], indices.shape)[influenced]
        moments = np.zeros((num_joints, 4))
        np.add.at(moments, indices[influenced],
                  weights[influenced, None] * np.hstack([rest[point_of], np.ones((len(point_of), 1))]))
        self._joint_moments = moments / skin.num_points
        typical_sum = float(self._joint_moments[:, 3].sum())  # the mean weight sum
        self._typical_weight_sum = typical_sum if typical_sum > 1e-3 else 1.0
        self._weight_sums = weights.astype(np.float64).sum(axis=1)
        shares = 1.0 - self._weight_sums / self._typical_weight_sum
        self._translation_shares = wp.array(shares.astype(np.float32), dtype=wp.float32, device=device)

    def _upload_rest(self, t: float) -> wp.array:
        points = self._skin_source.authored_points(t)
        return wp.array(points, dtype=wp.vec3, device=self._skin_source.device)

    def bind_pose(self, local: np.ndarray, t: float) -> np.ndarray:
        """Mesh-local points as UsdSkel poses them with the skeleton in its bind pose (every skinning
        transform the identity), in skeleton space (float64): through geomBind, and for linear
        skinning scaled by each point's weight sum, which UsdSkel does not renormalise."""
        bound = apply_row_transform(local, self.geom_bind(t))
        if self._linear:
            return self._weight_sums[:, None] * bound
        identity = Vt.Matrix4dArray([Gf.Matrix4d(1.0)] * len(self._skel_query.GetJointOrder()))
        vt_points = vec3f_array(np.asarray(local, np.float32))
        if not self._query.ComputeSkinnedPoints(identity, vt_points, Usd.TimeCode(t)):
            raise InputError(f"prim {self._skin_source.path}: UsdSkel could not skin the bind pose")
        return np.asarray(vt_points, np.float64)

    def geom_bind(self, t: float) -> np.ndarray:
        return np.array(self._query.GetGeomBindTransform(Usd.TimeCode(t)), dtype=np.float64)

    def skeleton_to_world(self, t: float) -> np.ndarray:
        return local_to_world(self._skeleton_prim, t)

    def sample_times(self) -> set[float]:
        return skel_binding_sample_times(self._binding)

    def _joint_matrices(self, t: float) -> np.ndarray:
        """Per joint: geomBind x skinning transform, in skeleton space (float64, the mesh's joint
        order); the last time's are kept (the solve frame and the skinning of a frame both need them)."""
        if self._joints_at is not None and self._joints_at[0] == t:
            return self._joints_at[1]
        transforms = self._skinning_transforms(t)
        if self._mapper is not None:
            transforms = self._mapper.RemapTransforms(transforms, self._identity_targets)
        joints = self.geom_bind(t) @ np.array(transforms, dtype=np.float64).reshape(-1, 4, 4)
        self._joints_at = (t, joints)
        return joints

    def solve_frame(self, t: float) -> SolveFrame:
        """Anchored at the skeleton's translation, offset to the mean of the skinned (unshaped)
        points, which weights that do not sum to 1 pull away from the joints."""
        skel_to_world = self.skeleton_to_world(t)
        if self._linear:
            moments, joints = self._joint_moments, self._joint_matrices(t)
            mean = np.einsum("jc,jcd->d", moments, joints[:, :, :3])
            offset = mean @ skel_to_world[:3, :3]
        else:
            offset = np.zeros(3)
        return SolveFrame(skel_to_world[3, :3].copy(), offset)

    def _skinning_transforms(self, t: float):
        transforms = self._skel_query.ComputeSkinningTransforms(Usd.TimeCode(t))
        if transforms is None:
            raise InputError(f"skeleton {self._skeleton_prim.GetPath()}, frame {format_time(t)}: cannot compute skinning transforms")
        return transforms

    def skin(self, t: float, frame: SolveFrame) -> wp.array:
        """Shaped and skinned points at ``t`` in ``frame``."""
        source = self._skin_source
        points = self._upload_rest(t) if self._rest_time_varying else self._rest
        if self._blend_shapes is not None:
            points = self._blend_shapes.apply(points, t)
        if not self.has_joints:
            out = wp.empty(source.num_points, dtype=wp.vec3, device=source.device)
            launch(skinning.transform_points, dim=source.num_points,
                   inputs=[points, wp.mat44(frame.into(source.local_to_world(t)).T.astype(np.float32))],
                   outputs=[out], device=source.device)
            return out
        skel_to_solve = frame.into(self.skeleton_to_world(t))
        if not self._linear:
            vt_points = vec3f_array(points.numpy())  # skinned in place: a new array of its own
            if not self._query.ComputeSkinnedPoints(self._skinning_transforms(t), vt_points, Usd.TimeCode(t)):
                raise InputError(f"prim {source.path}, frame {format_time(t)}: UsdSkel could not skin the points")
            solve = apply_row_transform(np.asarray(vt_points), skel_to_solve)
            return wp.array(solve.astype(np.float32), dtype=wp.vec3, device=source.device)
        # The skeleton's translation is shared out over the joints by the typical weight sum (see
        # the kernel): the weighted sum of the matrices then lands near the solve frame's origin.
        skel_translation = skel_to_solve[3, :3].copy()
        skel_to_solve[3, :3] = skel_translation / self._typical_weight_sum
        chained = self._joint_matrices(t) @ skel_to_solve
        if not np.isfinite(chained).all():
            raise InputError(f"prim {source.path}, frame {format_time(t)}: the skinning transforms are not finite")
        matrices = wp.array(np.ascontiguousarray(chained.transpose(0, 2, 1)).astype(np.float32), dtype=wp.mat44,
                            device=source.device)
        out = wp.empty(source.num_points, dtype=wp.vec3, device=source.device)
        launch(skinning.skin_points_lbs, dim=source.num_points,
               inputs=[points, self._joint_indices, self._joint_weights, matrices, self._translation_shares,
                       wp.vec3(skel_translation.astype(np.float32))],
               outputs=[out], device=source.device)
        return out


def _check_joint_indices(path: Sdf.Path, indices: np.ndarray, num_joints: int, order: str) -> None:
    """UsdSkel skins nothing of a mesh with a joint index outside its joint order (zero weights
    included): refuse it, naming the first such point."""
    bad = np.argwhere((indices < 0) | (indices >= num_joints))
    if len(bad):
        point, slot = bad[0]
        raise InputError(
            f"prim {path}: skel:jointIndices holds joint index {indices[point, slot]} (point {point}), outside the "
            f"{num_joints} joints of its {order} (0 to {num_joints - 1}); UsdSkel would not skin this mesh"
            + (f" ({len(bad)} such entries)" if len(bad) > 1 else ""))


class _BlendShapes:
    """A mesh's UsdSkel blend shapes on the device: every sub-shape's (point, offset) pairs (the
    shapes and their inbetweens, sparse ones through their pointIndices) as one list per point,
    built once; per frame, the weights of the skeleton's animation in the mesh's blend-shape order
    and UsdSkel's inbetween interpolation give one weight per sub-shape (a small upload)."""

    def __init__(self, skin: SkinSource, binding: SkelBinding):
        self._device = skin.device
        self._num_points = skin.num_points
        self._query = UsdSkel.BlendShapeQuery(UsdSkel.BindingAPI(skin.prim))
        anim = binding.skeleton_query.GetAnimQuery()
        self._anim = anim if anim and anim.GetBlendShapeOrder() else None
        self._mapper = binding.skinning_query.GetBlendShapeMapper()
        num_shapes = self._query.GetNumBlendShapes()
        names = UsdSkel.BindingAPI(skin.prim).GetBlendShapesAttr().Get() or []
        if num_shapes != len(names):
            prims = f"{num_shapes} BlendShape prim{'s' if num_shapes != 1 else ''}"
            raise InputError(f"prim {skin.path}: skel:blendShapes names {len(names)} shapes but skel:blendShapeTargets "
                             f"gives {prims}; UsdSkel applies none of them: give one BlendShape target per name, in "
                             "the same order")
        point_indices = self._query.ComputeBlendShapePointIndices()
        sub_offsets = self._query.ComputeSubShapePointOffsets()
        points, sub_shapes, offsets = [], [], []
        for sub in range(self._query.GetNumSubShapes()):
            values = np.asarray(sub_offsets[sub], np.float32).reshape(-1, 3)
            if len(values) == 0:  # the rest sub-shape between a shape's negative and positive ones
                continue
            shape = self._query.GetBlendShapeIndex(sub)
            where = np.asarray(point_indices[shape], np.int64)
            name = self._query.GetBlendShape(shape).GetPrim().GetPath()
            if len(where) == 0:
                if len(values) != self._num_points:
                    raise InputError(f"blend shape {name}: {len(values)} offsets and no pointIndices for the "
                                     f"{self._num_points} points of {skin.path}")
                where = np.arange(self._num_points)
            elif len(where) != len(values):
                raise InputError(f"blend shape {name}: {len(values)} offsets for {len(where)} pointIndices")
            elif where.min() < 0 or where.max() >= self._num_points:
                bad = where[(where < 0) | (where >= self._num_points)][0]
                raise InputError(f"blend shape {name}: point index {bad} is outside the {self._num_points} "
                                 f"points of {skin.path}")
            report_non_finite(values, f"blend shape {name}")
            points.append(where)
            sub_shapes.append(np.full(len(where), sub, np.int32))
            offsets.append(values)
        points = np.concatenate(points) if points else np.zeros(0, np.int64)
        order = np.argsort(points, kind="stable")  # per point, in sub-shape order
        starts = np.concatenate([[0], np.cumsum(np.bincount(points, minlength=self._num_points))]).astype(np.int32)
        self._starts = wp.array(starts, dtype=wp.int32, device=self._device)
        self._sub_shapes = wp.array(np.concatenate(sub_shapes)[order] if sub_shapes else np.zeros(0, np.int32),
                                    dtype=wp.int32, device=self._device)
        self._offsets = wp.array(np.concatenate(offsets)[order] if offsets else np.zeros((0, 3), np.float32),
                                 dtype=wp.vec3, device=self._device)
        self._anim_path = None if self._anim is None else self._anim.GetPrim().GetPath()

    def sub_shape_weights(self, t: float) -> np.ndarray:
        """One weight per sub-shape at ``t`` (float32), as UsdSkel interpolates between inbetweens."""
        dense = np.zeros(self._query.GetNumSubShapes(), np.float32)
        if self._anim is None:
            return dense
        weights = self._anim.ComputeBlendShapeWeights(Usd.TimeCode(t))
        if weights is None:  # none authored: every shape at 0
            return dense
        weights = self._mapper.Remap(weights)  # the animation's order -> the mesh's (0 where not animated)
        values = np.asarray(weights, np.float32)
        if not np.isfinite(values).all():
            raise InputError(f"animation {self._anim_path}, frame {format_time(t)}: blendShapeWeights are not finite")
        sub_weights, _, sub_indices = self._query.ComputeSubShapeWeights(weights)
        np.add.at(dense, np.asarray(sub_indices, np.int64), np.asarray(sub_weights, np.float32))
        return dense

    def apply(self, points: wp.array, t: float) -> wp.array:
        """``points`` (mesh-local) with the blend shapes at ``t`` added, as a new array."""
        weights = wp.array(self.sub_shape_weights(t), dtype=wp.float32, device=self._device)
        out = wp.empty(self._num_points, dtype=wp.vec3, device=self._device)
        launch(skinning.add_blend_shape_offsets, dim=self._num_points,
               inputs=[points, self._starts, self._sub_shapes, self._offsets, weights], outputs=[out],
               device=self._device)
        return out


def load_skins(stage: Usd.Stage, prims, device, reference_time: float) -> list[SkinSource]:
    bindings = find_skel_bindings(stage)
    return [SkinSource(prim, bindings.get(prim.GetPath()), device, reference_time) for prim in prims]
