"""UsdSkel rigs as exporters write them (issue 25), built with pxr: joint weights that do not sum to
1 under a root joint that walks far from the origin, blend shapes with sparse point indices and
inbetweens (on a skinned mesh and on a mesh with no joint influences), dual-quaternion skinning,
out-of-range joint indices, instanced copies beside an editable hero, a facial rig from a
4-influence exporter.  Each writes a .usda and returns its path; the reference is UsdSkel's own
``BakeSkinning``.  Nothing here uses pyramid_warp."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt
from usd_test_helpers import new_stage

JOINTS = ["root", "root/elbow", "root/elbow/wrist"]
LENGTH, RADIUS = 20.0, 2.5  # a limb of 20 units: its diagonal is about 21


def tube(rings: int = 9, segments: int = 8, length: float = LENGTH, radius: float = RADIUS):
    """An open quad tube along +X from 0 to ``length``: points (N, 3), counts, indices."""
    x = np.linspace(0.0, length, rings)
    angle = np.linspace(0.0, 2.0 * np.pi, segments, endpoint=False)
    gx, ga = np.meshgrid(x, angle, indexing="ij")
    points = np.stack([gx, radius * np.cos(ga), radius * np.sin(ga)], -1).reshape(-1, 3)
    i, j = (a.ravel() for a in np.meshgrid(np.arange(rings - 1), np.arange(segments), indexing="ij"))
    jn = (j + 1) % segments
    quads = np.stack([i * segments + j, i * segments + jn, (i + 1) * segments + jn, (i + 1) * segments + j], 1)
    return points, np.full(len(quads), 4, np.int32), quads.ravel().astype(np.int32)


def define_mesh(stage, path, points, counts, indices) -> UsdGeom.Mesh:
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.asarray(counts, np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.asarray(indices, np.int32)))
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(points, np.float32)))
    return mesh


def _quat(axis, degrees: float) -> Gf.Quatf:
    return Gf.Quatf(Gf.Rotation(Gf.Vec3d(*axis), degrees).GetQuat())


def define_skeleton(stage, root_path: str, frames: int, travel: float, joint_times=None) -> UsdSkel.Skeleton:
    """``root_path/Skel`` (placed by a translate of its own) with a root joint that walks ``travel``
    units along +X (and rises) over the frames, an elbow bending about Z and a wrist twisting;
    ``root_path/Skel/Anim`` samples the joints at ``joint_times`` (every frame by default)."""
    skeleton = UsdSkel.Skeleton.Define(stage, f"{root_path}/Skel")
    skeleton.AddTranslateOp().Set(Gf.Vec3d(3.0, -1.5, 2.0))
    half = 0.5 * LENGTH
    skeleton.CreateJointsAttr(JOINTS)
    skeleton.CreateBindTransformsAttr(Vt.Matrix4dArray([
        Gf.Matrix4d(1.0), Gf.Matrix4d(1.0).SetTranslate(Gf.Vec3d(half, 0, 0)),
        Gf.Matrix4d(1.0).SetTranslate(Gf.Vec3d(LENGTH, 0, 0))]))
    skeleton.CreateRestTransformsAttr(Vt.Matrix4dArray([
        Gf.Matrix4d(1.0), Gf.Matrix4d(1.0).SetTranslate(Gf.Vec3d(half, 0, 0)),
        Gf.Matrix4d(1.0).SetTranslate(Gf.Vec3d(half, 0, 0))]))
    anim = UsdSkel.Animation.Define(stage, f"{root_path}/Skel/Anim")
    anim.CreateJointsAttr(JOINTS)
    anim.CreateScalesAttr(Vt.Vec3hArray([Gf.Vec3h(1, 1, 1)] * 3))
    translations, rotations = anim.CreateTranslationsAttr(), anim.CreateRotationsAttr()
    for f in joint_times if joint_times is not None else range(1, frames + 1):
        s = (f - 1) / max(frames - 1, 1)
        translations.Set(Vt.Vec3fArray([Gf.Vec3f(travel * s, 4.0 * s, -2.0 * s), Gf.Vec3f(half, 0, 0),
                                        Gf.Vec3f(half, 0, 0)]), f)
        rotations.Set(Vt.QuatfArray([_quat((0, 1, 0), 25.0 * s), _quat((0, 0, 1), 70.0 * s),
                                     _quat((1, 0, 0), 40.0 * s)]), f)
    UsdSkel.BindingAPI.Apply(skeleton.GetPrim()).CreateAnimationSourceRel().SetTargets([anim.GetPath()])
    return skeleton


def limb_weights(points: np.ndarray, weight_sum) -> tuple[np.ndarray, np.ndarray]:
    """Three influences per point (root, elbow, wrist) blending smoothly along X, scaled so that
    each point's weights sum to ``weight_sum`` (a number or one per point)."""
    x = points[:, 0] / LENGTH
    elbow = np.exp(-((x - 0.5) / 0.25) ** 2)
    root = np.clip(1.0 - 2.0 * x, 0.0, None) + 0.05
    wrist = np.clip(2.0 * x - 1.0, 0.0, None) + 0.05
    weights = np.stack([root, elbow, wrist], 1)
    weights *= (np.broadcast_to(np.asarray(weight_sum, np.float64), len(points)) / weights.sum(1))[:, None]
    indices = np.tile(np.arange(3, dtype=np.int32), (len(points), 1))
    return indices, weights.astype(np.float32)


def bind_mesh(mesh: UsdGeom.Mesh, skeleton, indices=None, weights=None, geom_bind=None,
              method: str | None = None) -> UsdSkel.BindingAPI:
    """Bind ``mesh`` to ``skeleton``; with ``indices``/``weights`` (N, k) as vertex influences."""
    binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
    binding.CreateSkeletonRel().SetTargets([skeleton.GetPath()])
    if indices is not None:
        per_point = indices.shape[1]
        binding.CreateJointIndicesPrimvar(False, per_point).Set(Vt.IntArray.FromNumpy(indices.ravel().astype(np.int32)))
        weights = Vt.FloatArray.FromNumpy(weights.ravel().astype(np.float32))
        binding.CreateJointWeightsPrimvar(False, per_point).Set(weights)
    if geom_bind is not None:
        binding.CreateGeomBindTransformAttr(geom_bind)
    if method is not None:
        binding.CreateSkinningMethodAttr(method)
    return binding


# Geometry authored off the skeleton's bind space: the geomBindTransform brings it there.
GEOM_BIND = Gf.Matrix4d(1.0).SetRotate(Gf.Rotation(Gf.Vec3d(0, 0, 1), 12.0)) * \
    Gf.Matrix4d(1.0).SetTranslate(Gf.Vec3d(0.5, 1.0, -0.25))


def unbound_points(skel_points: np.ndarray) -> np.ndarray:
    """Mesh-local points that GEOM_BIND takes to ``skel_points``."""
    inverse = np.array(GEOM_BIND.GetInverse())
    return skel_points @ inverse[:3, :3] + inverse[3, :3]


def write_weight_sum_rig(path, weight_sum, frames: int = 4, travel: float = 150.0) -> Path:
    """``/World/Rig/Body``, a limb skinned to three joints whose weights sum to ``weight_sum`` at
    every point (or per point), under a root joint that walks ``travel`` units; the mesh carries a
    transform of its own (UsdSkel ignores it) and a geomBindTransform."""
    stage = new_stage(frames)
    UsdSkel.Root.Define(stage, "/World/Rig")
    skeleton = define_skeleton(stage, "/World/Rig", frames, travel)
    points, counts, indices = tube()
    mesh = define_mesh(stage, "/World/Rig/Body", unbound_points(points), counts, indices)
    mesh.AddTranslateOp().Set(Gf.Vec3d(-7.0, 0.25, 1.0))
    joint_indices, joint_weights = limb_weights(points, weight_sum)
    bind_mesh(mesh, skeleton, joint_indices, joint_weights, GEOM_BIND)
    return export(stage, path)


def add_blend_shapes(stage, mesh: UsdGeom.Mesh, rest: np.ndarray, scale: float = 1.0) -> list[str]:
    """Two blend shapes under ``mesh``: ``smile`` (sparse: a third of the points, with inbetweens
    at 0.5 and 1.6) and ``brow`` (dense, with an inbetween at -0.4, reached by negative weights).
    Returns their names in the mesh's ``skel:blendShapes`` order."""
    n = len(rest)
    rng = np.random.default_rng(25)
    sparse = np.sort(rng.choice(n, n // 3, replace=False)).astype(np.int32)
    shapes = {
        "smile": (sparse, scale * rng.normal(0.0, 0.4, (len(sparse), 3)),
                  {"half": (0.5, scale * rng.normal(0.0, 0.3, (len(sparse), 3))),
                   "over": (1.6, scale * rng.normal(0.0, 0.5, (len(sparse), 3)))}),
        "brow": (None, scale * np.outer(np.sin(rest[:, 0]), [0.0, 0.6, 0.1]),
                 {"down": (-0.4, scale * rng.normal(0.0, 0.2, (n, 3)))}),
    }
    targets = []
    for name, (point_indices, offsets, inbetweens) in shapes.items():
        shape = UsdSkel.BlendShape.Define(stage, mesh.GetPath().AppendChild(name))
        shape.CreateOffsetsAttr(Vt.Vec3fArray.FromNumpy(offsets.astype(np.float32)))
        if point_indices is not None:
            shape.CreatePointIndicesAttr(Vt.IntArray.FromNumpy(point_indices))
        for inbetween_name, (weight, inbetween_offsets) in inbetweens.items():
            inbetween = shape.CreateInbetween(inbetween_name)
            inbetween.SetWeight(weight)
            inbetween.SetOffsets(Vt.Vec3fArray.FromNumpy(inbetween_offsets.astype(np.float32)))
        targets.append(shape.GetPath())
    binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
    binding.CreateBlendShapesAttr(list(shapes))
    binding.CreateBlendShapeTargetsRel().SetTargets(targets)
    return list(shapes)


def animate_blend_shapes(skeleton: UsdSkel.Skeleton, times) -> None:
    """Blend-shape weights on the skeleton's animation, in an order of its own (``brow`` first, a
    shape no mesh uses between), sampled at ``times``: smile sweeps -0.2 to 2 (past the last
    inbetween), brow 0.8 to -1."""
    anim = UsdSkel.Animation(skeleton.GetPrim().GetStage().GetPrimAtPath(skeleton.GetPath().AppendChild("Anim")))
    anim.CreateBlendShapesAttr(["brow", "unused", "smile"])
    weights = anim.CreateBlendShapeWeightsAttr()
    times = list(times)
    for k, t in enumerate(times):
        s = k / max(len(times) - 1, 1)
        weights.Set(Vt.FloatArray([0.8 - 1.8 * s, 0.3, -0.2 + 2.2 * s]), t)


def write_blend_shape_rig(path, frames: int = 5, method: str | None = None, travel: float = 120.0) -> Path:
    """``/World/Rig/Body``: the limb (weights summing to 1) with blend shapes, skinned with
    ``method`` (UsdSkel's default, linear, when None); ``/World/Rig/Face``: a mesh bound to the same
    skeleton with blend shapes and no joint influences, under a transform of its own.  Joints are
    sampled at the first and last frame only; blend-shape weights at every frame and at 2.5."""
    stage = new_stage(frames)
    UsdSkel.Root.Define(stage, "/World/Rig")
    skeleton = define_skeleton(stage, "/World/Rig", frames, travel, joint_times=[1, frames])
    points, counts, indices = tube()
    body = define_mesh(stage, "/World/Rig/Body", unbound_points(points), counts, indices)
    joint_indices, joint_weights = limb_weights(points, 1.0)
    bind_mesh(body, skeleton, joint_indices, joint_weights, GEOM_BIND, method)
    add_blend_shapes(stage, body, points)
    face_points, face_counts, face_indices = tube(rings=6, segments=6, length=6.0, radius=2.0)
    face = define_mesh(stage, "/World/Rig/Face", face_points, face_counts, face_indices)
    face.AddTranslateOp().Set(Gf.Vec3d(4.0, 12.0, -3.0))
    face.AddRotateYOp().Set(30.0)
    bind_mesh(face, skeleton)
    add_blend_shapes(stage, face, face_points, scale=0.5)
    animate_blend_shapes(skeleton, sorted([*range(1, frames + 1), 2.5]))
    return export(stage, path)


def write_bad_joint_index_rig(path, bad_index: int, frames: int = 3) -> Path:
    """The limb with one point's second influence pointing at joint ``bad_index`` (the skeleton
    has three)."""
    stage = new_stage(frames)
    UsdSkel.Root.Define(stage, "/World/Rig")
    skeleton = define_skeleton(stage, "/World/Rig", frames, 10.0)
    points, counts, indices = tube()
    mesh = define_mesh(stage, "/World/Rig/Body", points, counts, indices)
    joint_indices, joint_weights = limb_weights(points, 1.0)
    joint_indices[7, 1] = bad_index
    bind_mesh(mesh, skeleton, joint_indices, joint_weights)
    return export(stage, path)


def write_instanced_rig(path, frames: int = 3, role: bool = False) -> Path:
    """A skinned character ``/Asset`` (a class prim): ``/World/Hero`` inherits it editably and
    ``/World/CrowdA`` and ``/World/CrowdB`` are instanceable copies of it; with ``role`` its body
    carries ``pyramid:role = "skin"``."""
    stage = new_stage(frames)
    stage.DefinePrim("/Asset")
    stage.GetRootLayer().GetPrimAtPath("/Asset").specifier = Sdf.SpecifierClass
    UsdSkel.Root.Define(stage, "/Asset/Rig")
    skeleton = define_skeleton(stage, "/Asset/Rig", frames, 10.0)
    points, counts, indices = tube()
    mesh = define_mesh(stage, "/Asset/Rig/Body", points, counts, indices)
    bind_mesh(mesh, skeleton, *limb_weights(points, 1.0))
    if role:
        mesh.GetPrim().CreateAttribute("pyramid:role", Sdf.ValueTypeNames.String, custom=True).Set("skin")
    for name, instanceable in (("Hero", False), ("CrowdA", True), ("CrowdB", True)):
        prim = UsdGeom.Xform.Define(stage, f"/World/{name}").GetPrim()
        prim.GetInherits().AddInherit("/Asset")
        prim.SetInstanceable(instanceable)
    return export(stage, path)


def write_facial_rig(path, frames: int = 12) -> Path:
    """A head as a DCC exports a facial rig: ``/Head/Geo/Face`` (a 14 x 12 grid wrapped half round
    a cylinder) skinned to a head, a jaw, two brow joints and a cheek with 4 influences per point,
    weights from an exporter that does not renormalise (sums 0.97 in the blend zones to 1.02), six
    sparse blend shapes (two with inbetweens) driven by the skeleton's animation in an order of its
    own while the head walks 140 units and turns, frames 1001 to 1000 + ``frames``."""
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    stage.SetTimeCodesPerSecond(24)
    stage.SetStartTimeCode(1001)
    stage.SetEndTimeCode(1000 + frames)
    head = UsdSkel.Root.Define(stage, "/Head")
    stage.SetDefaultPrim(head.GetPrim())
    joints = ["head", "head/jaw", "head/brow_L", "head/brow_R", "head/cheek"]
    local = {"head": (0.0, 160.0, 0.0), "head/jaw": (0.0, -4.0, 2.0), "head/brow_L": (3.0, 5.0, 8.0),
             "head/brow_R": (-3.0, 5.0, 8.0), "head/cheek": (0.0, 0.0, 9.0)}
    world = {"head": np.array(local["head"])}
    for joint in joints[1:]:
        world[joint] = world["head"] + local[joint]
    skeleton = UsdSkel.Skeleton.Define(stage, "/Head/Skel")
    skeleton.CreateJointsAttr(joints)
    skeleton.CreateBindTransformsAttr(Vt.Matrix4dArray([Gf.Matrix4d(1.0).SetTranslate(Gf.Vec3d(*world[j]))
                                                        for j in joints]))
    skeleton.CreateRestTransformsAttr(Vt.Matrix4dArray([Gf.Matrix4d(1.0).SetTranslate(Gf.Vec3d(*local[j]))
                                                        for j in joints]))
    anim = UsdSkel.Animation.Define(stage, "/Head/Skel/Anim")
    anim.CreateJointsAttr(joints)
    anim.CreateScalesAttr(Vt.Vec3hArray([Gf.Vec3h(1, 1, 1)] * len(joints)))
    translations, rotations = anim.CreateTranslationsAttr(), anim.CreateRotationsAttr()
    shape_names = ["jawOpen", "smile_L", "smile_R", "browUp_L", "browUp_R", "blink"]
    anim.CreateBlendShapesAttr(shape_names[::-1])
    shape_weights = anim.CreateBlendShapeWeightsAttr()
    for f in range(1001, 1001 + frames):
        s = (f - 1001) / (frames - 1)
        walk = Gf.Vec3f(140.0 * s, 160.0 + 2.0 * math.sin(6.0 * s), 30.0 * s)
        translations.Set(Vt.Vec3fArray([walk] + [Gf.Vec3f(*local[j]) for j in joints[1:]]), f)
        rotations.Set(Vt.QuatfArray([_quat((0, 1, 0), 50.0 * s), _quat((1, 0, 0), 18.0 * math.sin(3.0 * s)),
                                     _quat((0, 0, 1), 8.0 * s), _quat((0, 0, 1), -8.0 * s), Gf.Quatf(1.0)]), f)
        values = [0.5 + 0.5 * math.sin(4.0 * s + k) for k in range(len(shape_names))]
        values[0] = 1.3 * s  # the jaw past 1 (UsdSkel extrapolates from its last two sub-shapes)
        shape_weights.Set(Vt.FloatArray(values[::-1]), f)
    UsdSkel.BindingAPI.Apply(skeleton.GetPrim()).CreateAnimationSourceRel().SetTargets([anim.GetPath()])

    UsdGeom.Xform.Define(stage, "/Head/Geo")
    u, v = np.meshgrid(np.linspace(-0.5 * np.pi, 0.5 * np.pi, 14), np.linspace(-7.0, 9.0, 12), indexing="ij")
    points = np.stack([9.0 * np.sin(u), v, 9.0 * np.cos(u)], -1).reshape(-1, 3) + world["head"]
    nv = 12
    a = (np.arange(13)[:, None] * nv + np.arange(nv - 1)[None, :]).ravel()
    quads = np.stack([a, a + 1, a + nv + 1, a + nv], 1)
    face = define_mesh(stage, "/Head/Geo/Face", points, np.full(len(a), 4), quads.ravel())
    # Influences: each joint by distance, the four strongest kept; a lossy weight transfer leaves
    # sums from 1.02 where one joint dominates to 0.97 in the blend zones, written to 4 decimals and
    # not renormalised.
    centres = np.stack([world[j] for j in joints])
    falloff = np.exp(-np.linalg.norm(points[:, None, :] - centres[None], axis=2) ** 2 / 60.0)
    falloff[:, 0] += 0.2
    nearest = np.argsort(-falloff, axis=1)[:, :4].astype(np.int32)
    weights = np.take_along_axis(falloff, nearest, 1)
    weights /= weights.sum(1, keepdims=True)
    blend = 1.0 - weights.max(axis=1)
    blend = (blend - blend.min()) / (blend.max() - blend.min())
    weights = np.round(weights * (1.02 - 0.05 * blend)[:, None], 4)
    bind_mesh(face, skeleton, nearest, weights, Gf.Matrix4d(1.0))
    rng = np.random.default_rng(7)
    # name: (the joint it sits at, a shift from it, its reach, its direction, an inbetween's weight)
    shape_table = {
        "jawOpen": ("head/jaw", (0, 0, 0), 12.0, (0, -1.5, 0.3), 0.6),
        "smile_L": ("head/cheek", (3, 0, 0), 6.0, (0.6, 0.5, 0.2), None),
        "smile_R": ("head/cheek", (-3, 0, 0), 6.0, (-0.6, 0.5, 0.2), None),
        "browUp_L": ("head/brow_L", (0, 0, 0), 6.0, (0, 0.6, 0), None),
        "browUp_R": ("head/brow_R", (0, 0, 0), 6.0, (0, 0.6, 0), None),
        "blink": ("head/brow_L", (0, -2, 0), 6.0, (0, -0.4, 0.1), 0.4),
    }
    targets = []
    for name in shape_names:
        joint, shift, reach, direction, inbetween_weight = shape_table[name]
        shape = UsdSkel.BlendShape.Define(stage, f"/Head/Geo/Face/{name}")
        near = np.flatnonzero(np.linalg.norm(points - (world[joint] + shift), axis=1) < reach).astype(np.int32)
        offsets = np.asarray(direction) * rng.uniform(0.5, 1.0, (len(near), 1))
        shape.CreateOffsetsAttr(Vt.Vec3fArray.FromNumpy(offsets.astype(np.float32)))
        shape.CreatePointIndicesAttr(Vt.IntArray.FromNumpy(near))
        if inbetween_weight is not None:
            inbetween = shape.CreateInbetween("mid")
            inbetween.SetWeight(inbetween_weight)
            mid = offsets * 0.3 + rng.normal(0.0, 0.1, offsets.shape)
            inbetween.SetOffsets(Vt.Vec3fArray.FromNumpy(mid.astype(np.float32)))
        targets.append(shape.GetPath())
    binding = UsdSkel.BindingAPI(face.GetPrim())
    binding.CreateBlendShapesAttr(shape_names)
    binding.CreateBlendShapeTargetsRel().SetTargets(targets)
    return export(stage, path)


def export(stage: Usd.Stage, path) -> Path:
    path = Path(path)
    stage.GetRootLayer().Export(str(path))
    return path


def baked_world_points(path, mesh: str, times) -> dict[float, np.ndarray]:
    """UsdSkel's own answer: ``UsdSkel.BakeSkinning`` over the stage at ``path`` (in memory, the file
    is not touched), then each time's baked points through the mesh's baked local-to-world."""
    layer = Sdf.Layer.OpenAsAnonymous(str(path))
    stage = Usd.Stage.Open(layer)
    times = [float(t) for t in times]
    assert UsdSkel.BakeSkinning(stage.Traverse(), Gf.Interval(min(times), max(times)))
    prim = stage.GetPrimAtPath(mesh)
    out = {}
    for t in times:
        points = np.asarray(UsdGeom.Mesh(prim).GetPointsAttr().Get(t), np.float64)
        matrix = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(t))
        out[t] = points @ matrix[:3, :3] + matrix[3, :3]
    return out
