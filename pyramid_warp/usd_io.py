"""USD stage in, USD delta layer out.

Reading: stage metrics, the frame grid, which meshes deform and which prims collide, each skin's
world-space points per frame (time-sampled points, or UsdSkel linear blend skinning run in a Warp
kernel), its rest pose, painted weight primvars and ``pyramid:<setting>`` attributes.

Writing: a usdc layer holding only ``over`` specs for the deformed meshes (points in each mesh's local
space, extent, recomputed velocities, stale normals blocked, ``skel:skeleton`` blocked on skinned
inputs), the input's stage metadata, and a small preview stage that sublayers it over the input.
Both files are written under temporary names and renamed, so a failed run leaves nothing behind.

Matrices read from USD are row-vector (``p' = [p, 1] M``, translation in row 3), kept in float64.
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import warp as wp
from pxr import Gf, Sdf, Tf, Usd, UsdGeom, UsdSkel, UsdUtils, Vt

from pyramid_warp.kernels import skinning

ROLE_ATTR = "pyramid:role"
SKIN_ROLE = "skin"
COLLIDER_ROLE = "collider"
REST_POINTS_ATTR = "pyramid:restPoints"
SETTING_PREFIX = "pyramid:"
# pyramid:* attributes on a skin prim that are not SolverConfig fields.
NON_SETTING_ATTRS = (ROLE_ATTR, REST_POINTS_ATTR)

# Painted per-vertex maps: primvar name (under primvars:pyramid:) -> keyword of the consumer
# (Deformer.solve for all but collisionWeight, which goes to CollisionPipeline.resolve_input).
WEIGHT_PRIMVARS = {
    "attract": "attract",
    "stiffness": "stiffness",
    "edgeStrain": "edge_strain",
    "mass": "mass",
    "pinned": "pinned",
    "collisionWeight": "collision_weight",
}

# Times closer than this (in time codes) are the same frame: exporters write 1.0000000521 for 1.
TIME_EPSILON = 1e-6


class InputError(ValueError):
    """Bad input (file, prim, frame, vertex or flag value); the message names the culprit."""


# ------------------------------------------------------------------------------------------------
# Stage, metrics and frames


def open_stage(path: str | os.PathLike) -> Usd.Stage:
    """Open ``path`` read-only in spirit: nothing here ever edits or saves its layers."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"input file not found: {path}")
    try:
        stage = Usd.Stage.Open(str(path))
    except Tf.ErrorException as exc:
        raise InputError(f"cannot open {path} as a USD stage: {_tf_message(exc)}") from None
    if stage is None:
        raise InputError(f"cannot open {path} as a USD stage")
    return stage


@dataclass(frozen=True)
class StageMetrics:
    """Stage-level metadata, as the input's root layer supplies it (USD falls back otherwise)."""

    up_axis: str
    meters_per_unit: float
    time_codes_per_second: float
    start: float
    end: float
    has_authored_range: bool
    warnings: tuple[str, ...] = ()


def read_stage_metrics(stage: Usd.Stage) -> StageMetrics:
    warnings = []
    if not UsdGeom.StageHasAuthoredMetersPerUnit(stage):
        warnings.append("the input does not author metersPerUnit (USD falls back to 0.01)")
    if not stage.GetRootLayer().pseudoRoot.HasInfo("upAxis"):
        warnings.append("the input does not author upAxis (USD falls back to Y)")
    return StageMetrics(
        up_axis=str(UsdGeom.GetStageUpAxis(stage)),
        meters_per_unit=float(UsdGeom.GetStageMetersPerUnit(stage)),
        time_codes_per_second=float(stage.GetTimeCodesPerSecond()),
        start=snap_time(stage.GetStartTimeCode()),
        end=snap_time(stage.GetEndTimeCode()),
        has_authored_range=bool(stage.HasAuthoredTimeCodeRange()),
        warnings=tuple(warnings),
    )


def snap_time(t: float) -> float:
    """Round float noise away: times within TIME_EPSILON of a multiple of 1e-6 frames snap to it."""
    return float(round(float(t) * 1e6) / 1e6)


@dataclass(frozen=True)
class FrameGrid:
    """The times to solve, increasing, plus the spacing that sets the dynamics time step."""

    times: np.ndarray
    stride: float
    spec: str

    def __len__(self) -> int:
        return len(self.times)


def make_frame_grid(spec: str | None, start: float, end: float) -> FrameGrid:
    """Expand a USD FrameSpec (``1001:1100``, ``1:48x0.5``, ``12``; inclusive) over [start, end].

    Without ``spec`` the grid is every frame from ``start`` to ``end``.  Raises InputError for a
    spec USD cannot parse, a backward stride, or times outside the stage's range."""
    if spec is None or str(spec).strip() == "":
        spec = f"{_fmt_time(start)}:{_fmt_time(end)}"
    spec = str(spec).strip()
    try:
        time_range = UsdUtils.TimeCodeRange.CreateFromFrameSpec(spec)
    except Tf.ErrorException:
        time_range = None
    if time_range is None or not time_range.IsValid():
        raise InputError(f"--frames {spec!r}: not a frame spec (examples: 1001:1100, 1:48x0.5, 12)")
    if time_range.stride <= 0.0:
        raise InputError(f"--frames {spec!r}: the stride must be positive (frames are solved forward in time)")
    times = np.array(sorted({snap_time(tc.GetValue()) for tc in time_range}), dtype=np.float64)
    if len(times) == 0:
        raise InputError(f"--frames {spec!r}: selects no frame")
    if times[0] < start - TIME_EPSILON or times[-1] > end + TIME_EPSILON:
        raise InputError(
            f"--frames {spec!r} ({_fmt_time(times[0])} to {_fmt_time(times[-1])}) is outside the stage's "
            f"frame range {_fmt_time(start)} to {_fmt_time(end)}"
        )
    return FrameGrid(times=times, stride=float(time_range.stride), spec=spec)


def stage_frames(start: float, end: float) -> np.ndarray:
    """The stage's whole frames from start to end (and start/end themselves when fractional)."""
    frames = set(float(f) for f in range(math.ceil(start - TIME_EPSILON), math.floor(end + TIME_EPSILON) + 1))
    frames.update((snap_time(start), snap_time(end)))
    return np.array(sorted(frames), dtype=np.float64)


def output_times(grid: FrameGrid, start: float, end: float) -> tuple[np.ndarray, np.ndarray]:
    """All times the delta layer writes, increasing, and a mask of those that are solved.

    The strongest layer with any time sample for an attribute supplies all of them (usd.md §2.1), so
    a partial solved range would hide the input's animation elsewhere: stage frames outside the
    solved range get the input's own points."""
    frames = stage_frames(start, end)
    outside = frames[(frames < grid.times[0] - TIME_EPSILON) | (frames > grid.times[-1] + TIME_EPSILON)]
    times = np.concatenate([outside, grid.times])
    solved = np.concatenate([np.zeros(len(outside), bool), np.ones(len(grid.times), bool)])
    order = np.argsort(times, kind="stable")
    return times[order], solved[order]


def _fmt_time(t: float) -> str:
    return f"{t:g}"


# ------------------------------------------------------------------------------------------------
# Selection


def mesh_paths(stage: Usd.Stage) -> list[str]:
    """Every Mesh prim of the stage (the candidates listed when nothing is selected)."""
    return [str(p.GetPath()) for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)]


def prims_with_role(stage: Usd.Stage, role: str) -> list[Usd.Prim]:
    found = []
    for prim in stage.Traverse():
        attr = prim.GetAttribute(ROLE_ATTR)
        if attr and attr.HasValue() and str(attr.Get()) == role:
            found.append(prim)
    return found


def select_skin_prims(stage: Usd.Stage, paths=()) -> list[Usd.Prim]:
    """The meshes to deform: ``paths`` (``--mesh``), else prims with ``pyramid:role = "skin"``."""
    if paths:
        prims = [_prim_at(stage, p, "--mesh") for p in paths]
    else:
        prims = prims_with_role(stage, SKIN_ROLE)
    for prim in prims:
        if not prim.IsA(UsdGeom.Mesh):
            raise InputError(f"prim {prim.GetPath()} is a {prim.GetTypeName() or 'typeless prim'}, not a Mesh; only meshes deform")
        if prim.IsInstanceProxy():
            raise InputError(f"prim {prim.GetPath()} is inside an instance, where overrides do not apply; "
                             "make its instance editable (instanceable = false)")
    if not prims:
        candidates = mesh_paths(stage)
        listing = "\n  ".join(candidates) if candidates else "(the stage has no Mesh prim)"
        raise InputError(
            f"no mesh selected: pass --mesh PRIM or author {ROLE_ATTR} = \"{SKIN_ROLE}\" on a mesh; "
            f"meshes in the stage:\n  {listing}"
        )
    _reject_duplicates(prims, "--mesh")
    return prims


def select_collider_prims(stage: Usd.Stage, paths=()) -> list[Usd.Prim]:
    """The colliders: ``paths`` (``--collider``), else prims with ``pyramid:role = "collider"``.
    Their type is checked by the collision pipeline (Mesh, Sphere and Capsule are supported)."""
    prims = [_prim_at(stage, p, "--collider") for p in paths] if paths else prims_with_role(stage, COLLIDER_ROLE)
    _reject_duplicates(prims, "--collider")
    return prims


def _prim_at(stage: Usd.Stage, path: str, flag: str) -> Usd.Prim:
    if not Sdf.Path.IsValidPathString(path) or not Sdf.Path(path).IsAbsolutePath():
        raise InputError(f"{flag} {path!r}: not an absolute prim path (like /Char/Body)")
    prim = stage.GetPrimAtPath(path)
    if not prim or not prim.IsValid():
        raise InputError(f"{flag} {path}: no prim at that path in the input stage")
    return prim


def _reject_duplicates(prims, flag: str) -> None:
    seen = set()
    for prim in prims:
        if prim.GetPath() in seen:
            raise InputError(f"{flag} {prim.GetPath()}: selected twice")
        seen.add(prim.GetPath())


# ------------------------------------------------------------------------------------------------
# UsdSkel bindings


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


# ------------------------------------------------------------------------------------------------
# Skin input


def local_to_world(prim: Usd.Prim, t: float) -> np.ndarray:
    """The prim's local-to-world matrix at ``t`` (row-vector, float64)."""
    return np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode(t)), dtype=np.float64)


def apply_row_transform(points: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    return np.asarray(points, np.float64) @ matrix[:3, :3] + matrix[3, :3]


def world_to_local(world_points: np.ndarray, local_to_world_matrix: np.ndarray) -> np.ndarray:
    """Invert the prim transform: local = (world - T) @ inv(R), as float32 for ``point3f[]``."""
    inverse = np.linalg.inv(local_to_world_matrix)
    return apply_row_transform(world_points, inverse).astype(np.float32)


def _finite_or_raise(points: np.ndarray, what: str) -> None:
    bad = ~np.isfinite(points).reshape(len(points), -1).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise InputError(f"{what}: point {i} is not finite ({', '.join(f'{v:g}' for v in np.ravel(points[i]))})"
                         f"{f' (and {int(bad.sum()) - 1} more)' if bad.sum() > 1 else ''}")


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
                        f"prim {self.path}: {attr.GetName()} changes at frame {_fmt_time(sample_time)}; the topology "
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
            raise InputError(f"prim {self.path}, frame {_fmt_time(t)}: no points")
        points = np.asarray(points, dtype=np.float32)
        if len(points) != self.num_points:
            raise InputError(
                f"prim {self.path}, frame {_fmt_time(t)}: {len(points)} points instead of {self.num_points}; the "
                "topology must stay the same over the whole animation"
            )
        _finite_or_raise(points, f"prim {self.path}, frame {_fmt_time(t)}")
        return points

    # --- rest pose ----------------------------------------------------------------------------

    def rest_points(self, rest_frame: float | None, first_time: float) -> tuple[np.ndarray, str]:
        """World-space rest (bind) points and where they came from.

        Order: ``rest_frame`` (the input at that frame) if given; else the ``pyramid:restPoints``
        attribute (mesh-local, placed like the input at ``first_time``); else the UsdSkel bind pose
        (unskinned points through geomBindTransform and the skeleton's transform at ``first_time``);
        else the input at ``first_time``."""
        if rest_frame is not None:
            return self.world_points(rest_frame).numpy().astype(np.float64), f"frame {_fmt_time(rest_frame)} (--rest-frame)"
        attr = self.prim.GetAttribute(REST_POINTS_ATTR)
        if attr and attr.HasValue():
            local = attr.Get(Usd.TimeCode(first_time))
            if local is None or len(local) != self.num_points:
                raise InputError(f"prim {self.path}: {REST_POINTS_ATTR} has {0 if local is None else len(local)} points, "
                                 f"the mesh has {self.num_points}")
            local = np.asarray(local, np.float64)
            _finite_or_raise(local, f"prim {self.path}: {REST_POINTS_ATTR}")
            return self._place_like_input(local, first_time), REST_POINTS_ATTR
        if self.kind == "skel":
            local = self.authored_points(first_time)
            return self._place_like_input(local, first_time), "UsdSkel bind pose"
        return self.world_points(first_time).numpy().astype(np.float64), f"first frame ({_fmt_time(first_time)})"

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
            raise InputError(f"skeleton {self._skeleton_prim.GetPath()}, frame {_fmt_time(t)}: cannot compute skinning transforms")
        return transforms

    def skin(self, t: float) -> wp.array:
        source = self._skin_source
        transforms = self._skinning_transforms(t)
        skel_to_world = self.skeleton_to_world(t)
        if not self._linear:
            points = source.authored_points(t)
            vt_points = Vt.Vec3fArray.FromNumpy(points)
            if not self._query.ComputeSkinnedPoints(transforms, vt_points, Usd.TimeCode(t)):
                raise InputError(f"prim {source.path}, frame {_fmt_time(t)}: UsdSkel could not skin the points")
            world = apply_row_transform(np.asarray(vt_points), skel_to_world)
            return wp.array(world.astype(np.float32), dtype=wp.vec3, device=source.device)
        if self._mapper is not None:
            transforms = self._mapper.RemapTransforms(transforms, self._identity_targets)
        joints = np.array(transforms, dtype=np.float64).reshape(-1, 4, 4)
        chained = self.geom_bind(t) @ joints @ skel_to_world
        if not np.isfinite(chained).all():
            raise InputError(f"prim {source.path}, frame {_fmt_time(t)}: the skinning transforms are not finite")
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


# ------------------------------------------------------------------------------------------------
# Painted weights and settings


def read_painted_weights(prim: Usd.Prim, num_points: int, t: float) -> dict[str, np.ndarray]:
    """Painted maps found on ``prim`` as ``primvars:pyramid:<name>``, keyed by the consumer's keyword.

    ``vertex`` and ``varying`` interpolation give one value per point; ``constant`` is broadcast.
    Values must be finite and >= 0 (stiffness <= 1, mass > 0); ``pinned`` is read as bool."""
    primvars = UsdGeom.PrimvarsAPI(prim)
    weights = {}
    for name, keyword in WEIGHT_PRIMVARS.items():
        primvar = primvars.GetPrimvar(f"pyramid:{name}")
        if not primvar or not primvar.HasValue():
            continue
        what = f"prim {prim.GetPath()}: primvars:pyramid:{name}"
        interpolation = primvar.GetInterpolation()
        if interpolation not in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying, UsdGeom.Tokens.constant):
            raise InputError(f"{what} has {interpolation} interpolation; use vertex (one value per point) or constant")
        if primvar.GetElementSize() != 1:
            raise InputError(f"{what} has elementSize {primvar.GetElementSize()}; a weight map has one value per point")
        raw = primvar.ComputeFlattened(Usd.TimeCode(t))
        values = np.atleast_1d(np.asarray(raw if raw is not None else [], dtype=np.float64)).ravel()
        if interpolation == UsdGeom.Tokens.constant:
            if len(values) != 1:
                raise InputError(f"{what} is constant but has {len(values)} values; expected 1")
            values = np.full(num_points, values[0])
        elif len(values) != num_points:
            raise InputError(f"{what} has {len(values)} values but the mesh has {num_points} points")
        _check_weight_range(values, name, what)
        weights[keyword] = values.astype(bool) if name == "pinned" else values
    return weights


def _check_weight_range(values: np.ndarray, name: str, what: str) -> None:
    lower, upper, allow_lower = 0.0, math.inf, True
    if name in ("stiffness", "collisionWeight"):
        upper = 1.0
    if name == "mass":
        allow_lower = False
    bad = ~np.isfinite(values) | (values < lower) | (values > upper) | (~allow_lower & (values == lower))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        rule = {"stiffness": "in [0, 1]", "collisionWeight": "in [0, 1]", "mass": "> 0"}.get(name, ">= 0")
        raise InputError(f"{what}: vertex {i} has {values[i]:g}; values must be finite and {rule}")


def read_prim_settings(prim: Usd.Prim) -> dict[str, object]:
    """``pyramid:<SolverConfig field>`` custom attributes of ``prim`` as field name -> value
    (validated later by ``SolverConfig.from_mapping``, which names the prim)."""
    settings = {}
    for attr in prim.GetAttributes():
        name = attr.GetName()
        if not name.startswith(SETTING_PREFIX) or name in NON_SETTING_ATTRS or not attr.HasValue():
            continue
        value = attr.Get()
        if value is None:  # time samples only: settings are not animated; take the first sample
            value = attr.Get(attr.GetTimeSamples()[0])
        settings[name[len(SETTING_PREFIX):]] = value.item() if isinstance(value, np.generic) else value
    return settings


# ------------------------------------------------------------------------------------------------
# Writing


@dataclass
class MeshOutput:
    """What the delta layer overrides on one mesh."""

    path: Sdf.Path
    skinned: bool
    stale_attributes: tuple[str, ...] = ()  # authored attributes that no longer match (blocked)

    @classmethod
    def for_skin(cls, skin: SkinSource) -> "MeshOutput":
        stale = []
        for name in ("normals", "primvars:normals", "accelerations"):
            attr = skin.prim.GetAttribute(name)
            if attr and attr.HasAuthoredValue():
                stale.append(name)
        return cls(path=skin.path, skinned=skin.skinned, stale_attributes=tuple(stale))


_STALE_TYPES = {"normals": Sdf.ValueTypeNames.Normal3fArray, "primvars:normals": Sdf.ValueTypeNames.Normal3fArray,
                "accelerations": Sdf.ValueTypeNames.Vector3fArray}


class DeltaLayerWriter:
    """Writes the deformed points of every frame into a new usdc layer of ``over`` specs.

    Per frame and mesh: points (mesh-local, float32), extent, and velocities in units per second
    (central differences over the written times; each frame's velocity is written once the next
    frame is known).  The layer is saved every ``save_every`` frames so that memory stays bounded,
    under a temporary name; :meth:`commit` renames it into place and writes the preview stage, and
    :meth:`abort` removes everything.
    """

    def __init__(self, output_path, input_path, input_stage: Usd.Stage, metrics: StageMetrics,
                 meshes: list[MeshOutput], save_every: int = 25):
        self.output_path = Path(output_path).resolve()
        self.input_path = Path(input_path).resolve()
        self.preview_path = preview_path_for(self.output_path)
        self._metrics = metrics
        self._save_every = max(1, int(save_every))
        self._tmp_path = _temp_sibling(self.output_path)
        self._layer = Sdf.Layer.CreateNew(str(self._tmp_path))
        if self._layer is None:
            raise OSError(f"cannot create {self._tmp_path}")
        self._copy_metadata(input_stage.GetRootLayer(), self._layer, default_prim=meshes[0].path)
        self._attrs = {}
        self._history: dict[Sdf.Path, list[tuple[float, np.ndarray]]] = {}
        for mesh in meshes:
            self._attrs[mesh.path] = self._author_mesh(mesh)
            self._history[mesh.path] = []
        self._frames_since_save = 0
        self.times: list[float] = []

    def _copy_metadata(self, source: Sdf.Layer, target: Sdf.Layer, default_prim: Sdf.Path) -> None:
        UsdUtils.CopyLayerMetadata(source, target)
        # Author the effective values even where the input relied on fallbacks, so the output's
        # root layer is complete (validators flag missing metrics).
        target.pseudoRoot.SetInfo("upAxis", self._metrics.up_axis)
        target.pseudoRoot.SetInfo("metersPerUnit", self._metrics.meters_per_unit)
        target.timeCodesPerSecond = self._metrics.time_codes_per_second
        if not target.defaultPrim:
            target.defaultPrim = default_prim.GetPrefixes()[0].name

    def _author_mesh(self, mesh: MeshOutput) -> dict[str, Sdf.AttributeSpec]:
        spec = Sdf.CreatePrimInLayer(self._layer, mesh.path)
        attrs = {
            "points": Sdf.AttributeSpec(spec, "points", Sdf.ValueTypeNames.Point3fArray),
            "extent": Sdf.AttributeSpec(spec, "extent", Sdf.ValueTypeNames.Float3Array),
            "velocities": Sdf.AttributeSpec(spec, "velocities", Sdf.ValueTypeNames.Vector3fArray),
        }
        for name in mesh.stale_attributes:
            Sdf.AttributeSpec(spec, name, _STALE_TYPES[name]).default = Sdf.ValueBlock()
        if mesh.skinned:
            # An explicit empty target list also overrides a binding inherited from an ancestor.
            relationship = Sdf.RelationshipSpec(spec, UsdSkel.Tokens.skelSkeleton, custom=False)
            relationship.targetPathList.ClearEditsAndMakeExplicit()
        return attrs

    def write(self, path: Sdf.Path, t: float, local_points: np.ndarray) -> None:
        """Author ``local_points`` (N,3, mesh-local) for mesh ``path`` at time ``t``; times must
        increase per mesh."""
        points = np.ascontiguousarray(local_points, dtype=np.float32)
        attrs = self._attrs[path]
        vt_points = Vt.Vec3fArray.FromNumpy(points)
        self._layer.SetTimeSample(attrs["points"].path, t, vt_points)
        self._layer.SetTimeSample(attrs["extent"].path, t, UsdGeom.PointBased.ComputeExtent(vt_points))
        history = self._history[path]
        if history and t <= history[-1][0]:
            raise ValueError(f"{path}: time {t} written after {history[-1][0]}")
        history.append((t, points))
        if len(history) >= 2:
            self._write_velocity(path, history[-2], history[-3] if len(history) >= 3 else history[-2], history[-1])
        if len(history) > 2:
            history.pop(0)

    def end_frame(self, t: float) -> None:
        """Call after every mesh of frame ``t`` is written; saves periodically."""
        self.times.append(float(t))
        self._frames_since_save += 1
        if self._frames_since_save >= self._save_every:
            self._layer.Save()
            self._frames_since_save = 0

    def _write_velocity(self, path, current, before, after) -> None:
        dt = after[0] - before[0]
        velocity = (after[1].astype(np.float64) - before[1]) * (self._metrics.time_codes_per_second / dt)
        self._layer.SetTimeSample(self._attrs[path]["velocities"].path, current[0],
                                  Vt.Vec3fArray.FromNumpy(velocity.astype(np.float32)))

    def commit(self) -> tuple[Path, Path]:
        """Finish velocities and metadata, save, rename into place, write the preview stage."""
        for path, history in self._history.items():
            if len(history) == 1:  # a single frame does not move
                self._layer.SetTimeSample(self._attrs[path]["velocities"].path, history[0][0],
                                          Vt.Vec3fArray.FromNumpy(np.zeros_like(history[0][1])))
            elif history:
                self._write_velocity(path, history[-1], history[-2], history[-1])
        if self.times:
            self._layer.startTimeCode, self._layer.endTimeCode = self.times[0], self.times[-1]
        self._layer.Save()
        preview = self._build_preview()
        self._layer = None
        os.replace(self._tmp_path, self.output_path)
        _reload_if_open(self.output_path)
        preview_tmp = _temp_sibling(self.preview_path)
        try:
            preview.Export(str(preview_tmp))
            os.replace(preview_tmp, self.preview_path)
        except BaseException:
            _remove(preview_tmp)
            raise
        _reload_if_open(self.preview_path)
        return self.output_path, self.preview_path

    def _build_preview(self) -> Sdf.Layer:
        preview = Sdf.Layer.CreateAnonymous("preview.usda")
        UsdUtils.CopyLayerMetadata(self._layer, preview)
        folder = self.preview_path.parent
        preview.subLayerPaths.append(_relative_asset_path(self.output_path, folder))
        preview.subLayerPaths.append(_relative_asset_path(self.input_path, folder))
        return preview

    def abort(self) -> None:
        """Drop the layer and remove the temporary file (the output path is never touched)."""
        self._layer = None
        _remove(self._tmp_path)

    def __enter__(self) -> "DeltaLayerWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()


def preview_path_for(output_path: Path) -> Path:
    """``shot_deform.usdc`` -> ``shot_deform.preview.usda`` beside it."""
    return output_path.with_name(output_path.stem + ".preview.usda")


def _temp_sibling(path: Path) -> Path:
    """A unique hidden name in the same folder (so the final rename is atomic), same extension
    (USD picks the file format from it)."""
    handle, name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".partial{path.suffix}", dir=path.parent)
    os.close(handle)
    os.unlink(name)  # Sdf.Layer.CreateNew refuses an existing file
    return Path(name)


def _relative_asset_path(target: Path, folder: Path) -> str:
    try:
        return Path(os.path.relpath(target, folder)).as_posix()
    except ValueError:  # another drive on Windows
        return target.as_posix()


def _reload_if_open(path: Path) -> None:
    layer = Sdf.Layer.Find(str(path))
    if layer is not None:
        layer.Reload(force=True)


def _remove(path: Path) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _tf_message(exc: Exception) -> str:
    text = str(exc).strip()
    return text.rsplit(" : ", 1)[-1].strip("'") if " : " in text else text


def write_file_atomically(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary sibling and a rename."""
    path = Path(path)
    handle, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent)
    try:
        with os.fdopen(handle, "wb") as stream:
            stream.write(data)
        os.chmod(name, 0o666 & ~_umask())  # mkstemp makes files private; give the usual permissions
        os.replace(name, path)
    except BaseException:
        _remove(Path(name))
        raise


__all__ = [
    "DeltaLayerWriter", "FrameGrid", "InputError", "MeshOutput", "SkelBinding", "SkinSource", "StageMetrics",
    "find_skel_bindings", "load_skins", "make_frame_grid", "mesh_paths", "open_stage", "output_times",
    "preview_path_for", "read_painted_weights", "read_prim_settings", "read_stage_metrics",
    "select_collider_prims", "select_skin_prims", "stage_frames", "write_file_atomically",
]
