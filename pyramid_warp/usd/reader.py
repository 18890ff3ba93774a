"""Each skin's points per frame, in world space: time-sampled points or UsdSkel linear blend skinning
run in a Warp kernel, and its rest (bind) pose.

Matrices read from USD are row-vector (``p' = [p, 1] M``, translation in row 3), kept in float64."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp
from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt

from ..core.validation import report_non_finite
from ..errors import InputError
from ..kernels import skinning
from .schema import REST_POINTS_ATTR
from .stage import format_time


@dataclass
class SkelBinding:
    skeleton_query: UsdSkel.SkeletonQuery
    skinning_query: UsdSkel.SkinningQuery


def find_skel_bindings(stage: Usd.Stage) -> dict[Sdf.Path, SkelBinding]:
    """Skinned prim path -> its skeleton and skinning queries, for every SkelRoot of the stage."""
    cache = UsdSkel.Cache()
    bindings = {}
    for prim in stage.Traverse():
        if not prim.IsA(UsdSkel.Root):
            continue
        root = UsdSkel.Root(prim)
        cache.Populate(root, Usd.PrimDefaultPredicate)
        for binding in cache.ComputeSkelBindings(root, Usd.PrimDefaultPredicate):
            skel_query = cache.GetSkelQuery(binding.GetSkeleton())
            for target in binding.GetSkinningTargets():
                if target.HasJointInfluences():
                    bindings[target.GetPrim().GetPath()] = SkelBinding(skel_query, target)
    return bindings


def local_to_world(prim: Usd.Prim, t: float) -> np.ndarray:
    """The prim's local-to-world matrix at ``t`` (row-vector, float64)."""
    return np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode(t)), dtype=np.float64)


def apply_row_transform(points: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    return np.asarray(points, np.float64) @ matrix[:3, :3] + matrix[3, :3]


def world_to_local(world_points: np.ndarray, local_to_world_matrix: np.ndarray) -> np.ndarray:
    """Invert the prim transform: local = (world - T) @ inv(R), as float32 for ``point3f[]``."""
    inverse = np.linalg.inv(local_to_world_matrix)
    return apply_row_transform(world_points, inverse).astype(np.float32)





class SkinSource:
    """One deformable mesh of the input stage: fixed topology, and its world-space points per frame.

    ``kind`` is ``"skel"`` (UsdSkel linear blend skinning, run in a Warp kernel on ``device``),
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
            self._skin = _LinearBlendSkinner(self, skel_binding, reference_time)
        elif self.points_query.ValueMightBeTimeVarying():
            self.kind = "points"
        elif _world_transform_might_vary(prim):
            self.kind = "xform"
        else:
            raise InputError(
                f"prim {self.path}: its points have no time samples, it is not skinned (UsdSkel) and its "
                "transform is not animated; there is no animation to deform"
            )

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
        holes = self.mesh.GetHoleIndicesAttr().Get(Usd.TimeCode(t))
        if holes is not None and len(holes):
            counts, indices = _drop_faces(counts, indices, np.asarray(holes, np.int64))
        return counts, indices

    # --- per frame ----------------------------------------------------------------------------

    def local_to_world(self, t: float) -> np.ndarray:
        """The mesh's own local-to-world at ``t``: the space its written points live in (the output
        blocks skinning, so the mesh's transform applies there even for skinned inputs)."""
        return local_to_world(self.prim, t)

    def world_points(self, t: float) -> wp.array:
        """World-space input points at ``t`` as a new ``wp.array(dtype=wp.vec3)`` on the device."""
        if self.kind == "skel":
            return self._skin.skin(t)
        local = self.authored_points(t)
        out = wp.empty(self.num_points, dtype=wp.vec3, device=self.device)
        wp.launch(skinning.transform_points, dim=self.num_points,
                  inputs=[wp.array(local, dtype=wp.vec3, device=self.device),
                          wp.mat44(self.local_to_world(t).T.astype(np.float32))],
                  outputs=[out], device=self.device)
        return out

    def input_local_points(self, t: float) -> np.ndarray:
        """The input's points at ``t`` in the mesh's local space (what the output shows unsolved)."""
        if self.kind == "skel":
            return world_to_local(self._skin.skin(t).numpy(), self.local_to_world(t))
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

    def rest_points(self, rest_frame: float | None, first_time: float) -> tuple[np.ndarray, str]:
        """World-space rest (bind) points and where they came from.

        Order: ``rest_frame`` (the input at that frame) if given; else the ``pyramid:restPoints``
        attribute (mesh-local, placed like the input at ``first_time``); else the UsdSkel bind pose
        (unskinned points through geomBindTransform and the skeleton's transform at ``first_time``);
        else the input at ``first_time``."""
        if rest_frame is not None:
            return self.world_points(rest_frame).numpy().astype(np.float64), f"frame {format_time(rest_frame)} (--rest-frame)"
        attr = self.prim.GetAttribute(REST_POINTS_ATTR)
        if attr and attr.HasValue():
            local = attr.Get(Usd.TimeCode(first_time))
            if local is None or len(local) != self.num_points:
                raise InputError(f"prim {self.path}: {REST_POINTS_ATTR} has {0 if local is None else len(local)} points, "
                                 f"the mesh has {self.num_points}")
            local = np.asarray(local, np.float64)
            report_non_finite(local, f"prim {self.path}: {REST_POINTS_ATTR}")
            return self._place_like_input(local, first_time), REST_POINTS_ATTR
        if self.kind == "skel":
            local = self.authored_points(first_time)
            return self._place_like_input(local, first_time), "UsdSkel bind pose"
        return self.world_points(first_time).numpy().astype(np.float64), f"first frame ({format_time(first_time)})"

    def _place_like_input(self, local: np.ndarray, t: float) -> np.ndarray:
        if self.kind == "skel":
            return apply_row_transform(apply_row_transform(local, self._skin.geom_bind(t)), self._skin.skeleton_to_world(t))
        return apply_row_transform(local, self.local_to_world(t))

    # --- facts for inspect and the writer -----------------------------------------------------

    @property
    def skinned(self) -> bool:
        return self.kind == "skel"

    def time_sample_range(self) -> tuple[float, float] | None:
        """First and last authored sample of what animates this skin (for stages without a range)."""
        if self.kind == "skel":
            times = self._skin.animation_times()
        elif self.kind == "points":
            times = self.mesh.GetPointsAttr().GetTimeSamples()
        else:
            times = UsdGeom.Xformable(self.prim).GetTimeSamples()
        return (float(min(times)), float(max(times))) if times else None


def _world_transform_might_vary(prim: Usd.Prim) -> bool:
    """Whether the prim's local-to-world may change over time (its own ops or an ancestor's)."""
    while prim and not prim.IsPseudoRoot():
        xformable = UsdGeom.Xformable(prim)
        if xformable and xformable.TransformMightBeTimeVarying():
            return True
        if xformable and xformable.GetResetXformStack():
            return False
        prim = prim.GetParent()
    return False


def _drop_faces(counts: np.ndarray, indices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    keep = np.ones(len(counts), bool)
    keep[faces[(faces >= 0) & (faces < len(counts))]] = False
    return counts[keep], indices[np.repeat(keep, counts)]


class _LinearBlendSkinner:
    """UsdSkel LBS on the device: static influences uploaded once, one matrix per joint per frame
    (geomBind x skinning transform x skeleton-to-world, chained on the host in float64)."""

    def __init__(self, skin: SkinSource, binding: SkelBinding, t: float):
        self._skin_source = skin
        self._skel_query = binding.skeleton_query
        self._query = binding.skinning_query
        self._skeleton_prim = self._skel_query.GetSkeleton().GetPrim()
        path = skin.path
        if self._query.HasBlendShapes():
            skin.warnings.append(f"prim {path}: blend shapes are not applied (UsdSkel skinning only)")
        self._linear = self._query.GetSkinningMethod() == UsdSkel.Tokens.classicLinear
        if not self._linear:
            skin.warnings.append(f"prim {path}: {self._query.GetSkinningMethod()} skinning runs on the CPU (UsdSkel)")
        mapper = self._query.GetJointMapper()
        self._mapper = mapper if mapper is not None and not mapper.IsNull() else None
        if self._mapper is not None:
            self._identity_targets = Vt.Matrix4dArray([Gf.Matrix4d(1.0)] * len(self._query.GetJointOrder()))
        device = skin.device
        indices, weights = self._query.ComputeVaryingJointInfluences(skin.num_points, Usd.TimeCode(t))
        per_point = self._query.GetNumInfluencesPerComponent()
        indices = np.asarray(indices, np.int32).reshape(skin.num_points, per_point)
        weights = np.asarray(weights, np.float32).reshape(skin.num_points, per_point)
        self._joint_indices = wp.array(indices, dtype=wp.int32, device=device)
        self._joint_weights = wp.array(weights, dtype=wp.float32, device=device)
        self._rest_time_varying = skin.points_query.ValueMightBeTimeVarying()
        self._rest = None if self._rest_time_varying else self._upload_rest(t)

    def _upload_rest(self, t: float) -> wp.array:
        points = self._skin_source.authored_points(t)
        return wp.array(points, dtype=wp.vec3, device=self._skin_source.device)

    def geom_bind(self, t: float) -> np.ndarray:
        return np.array(self._query.GetGeomBindTransform(Usd.TimeCode(t)), dtype=np.float64)

    def skeleton_to_world(self, t: float) -> np.ndarray:
        return local_to_world(self._skeleton_prim, t)

    def animation_times(self) -> list[float]:
        anim = self._skel_query.GetAnimQuery()
        return list(anim.GetJointTransformTimeSamples()) if anim else []

    def _skinning_transforms(self, t: float):
        transforms = self._skel_query.ComputeSkinningTransforms(Usd.TimeCode(t))
        if transforms is None:
            raise InputError(f"skeleton {self._skeleton_prim.GetPath()}, frame {format_time(t)}: cannot compute skinning transforms")
        return transforms

    def skin(self, t: float) -> wp.array:
        source = self._skin_source
        transforms = self._skinning_transforms(t)
        skel_to_world = self.skeleton_to_world(t)
        if not self._linear:
            points = source.authored_points(t)
            vt_points = Vt.Vec3fArray.FromNumpy(points)
            if not self._query.ComputeSkinnedPoints(transforms, vt_points, Usd.TimeCode(t)):
                raise InputError(f"prim {source.path}, frame {format_time(t)}: UsdSkel could not skin the points")
            world = apply_row_transform(np.asarray(vt_points), skel_to_world)
            return wp.array(world.astype(np.float32), dtype=wp.vec3, device=source.device)
        if self._mapper is not None:
            transforms = self._mapper.RemapTransforms(transforms, self._identity_targets)
        joints = np.array(transforms, dtype=np.float64).reshape(-1, 4, 4)
        chained = self.geom_bind(t) @ joints @ skel_to_world
        if not np.isfinite(chained).all():
            raise InputError(f"prim {source.path}, frame {format_time(t)}: the skinning transforms are not finite")
        matrices = wp.array(np.ascontiguousarray(chained.transpose(0, 2, 1)).astype(np.float32), dtype=wp.mat44,
                            device=source.device)
        rest = self._upload_rest(t) if self._rest_time_varying else self._rest
        out = wp.empty(source.num_points, dtype=wp.vec3, device=source.device)
        wp.launch(skinning.skin_points_lbs, dim=source.num_points,
                  inputs=[rest, self._joint_indices, self._joint_weights, matrices], outputs=[out],
                  device=source.device)
        return out


def load_skins(stage: Usd.Stage, prims, device, reference_time: float) -> list[SkinSource]:
    bindings = find_skel_bindings(stage)
    return [SkinSource(prim, bindings.get(prim.GetPath()), device, reference_time) for prim in prims]
