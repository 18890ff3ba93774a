"""Small stages built with the composition and schema features productions use (issue 12):
a UsdSkel-skinned collider, instances, variants, sub-frame samples, a character far from the origin.
Each writes a .usda and returns its path; nothing here uses pyramid_warp."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from collision_scenes import box
from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt


def new_stage(start: float, end: float) -> Usd.Stage:
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    stage.SetTimeCodesPerSecond(24)
    stage.SetStartTimeCode(start)
    stage.SetEndTimeCode(end)
    return stage


def sheet_topology(nx: int, nz: int, size: float = 2.0):
    """An (nx x nz)-point quad sheet in the plane y = 0, centred on the origin."""
    x = np.linspace(-0.5 * size, 0.5 * size, nx)
    z = np.linspace(-0.5 * size, 0.5 * size, nz)
    gx, gz = np.meshgrid(x, z, indexing="ij")
    points = np.stack([gx, np.zeros_like(gx), gz], -1).reshape(-1, 3)
    a = (np.arange(nx - 1)[:, None] * nz + np.arange(nz - 1)[None, :]).ravel()
    indices = np.stack([a, a + 1, a + nz + 1, a + nz], 1).ravel()
    return points, np.full(len(a), 4, np.int32), indices.astype(np.int32)


def define_mesh(stage, path, points, counts, indices, role: str | None = None) -> UsdGeom.Mesh:
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.asarray(counts, np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.asarray(indices, np.int32)))
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(points, np.float32)))
    if role:
        mesh.GetPrim().CreateAttribute("pyramid:role", Sdf.ValueTypeNames.String, custom=True).Set(role)
    return mesh


def set_points(mesh: UsdGeom.Mesh, samples: dict) -> None:
    attr = mesh.GetPointsAttr()
    attr.Clear()
    for t, p in samples.items():
        attr.Set(Vt.Vec3fArray.FromNumpy(np.asarray(p, np.float32)), t)


def wavy(points: np.ndarray, t: float, amplitude: float = 0.15) -> np.ndarray:
    """A travelling wave over the sheet: smooth, non-linear in time (sub-frames matter)."""
    out = np.array(points, np.float64)
    out[:, 1] += amplitude * np.sin(2.0 * out[:, 0] + 1.3 * t) + 0.05 * t
    return out


def export(stage: Usd.Stage, path) -> Path:
    path = Path(path)
    stage.GetRootLayer().Export(str(path))
    return path


def write_skinned_collider_scene(path, frames: int = 6) -> Path:
    """A flat sheet ``/World/Sheet`` (points held by two equal samples) and a box ``/World/Rig/Hand``
    skinned to one joint of ``/World/Rig/Skel``.  The box's bind pose sits 5 units above the sheet;
    the skeleton's own transform (-3 in y) and the joint's animation bring it down through the sheet:
    centre y = 0.9 at frame 1 to -0.2 at the last frame (half size 0.5)."""
    stage = new_stage(1, frames)
    UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(stage.GetPrimAtPath("/World"))
    points, counts, indices = sheet_topology(15, 15, 2.4)
    sheet = define_mesh(stage, "/World/Sheet", points, counts, indices, role="skin")
    set_points(sheet, {1: points, frames: points})

    root = UsdSkel.Root.Define(stage, "/World/Rig")
    skel = UsdSkel.Skeleton.Define(stage, "/World/Rig/Skel")
    skel.AddTranslateOp().Set(Gf.Vec3d(0.0, -3.0, 0.0))
    bind = Gf.Matrix4d().SetTranslate(Gf.Vec3d(0.0, 5.0, 0.0))
    skel.CreateJointsAttr(["hand"])
    skel.CreateBindTransformsAttr(Vt.Matrix4dArray([bind]))
    skel.CreateRestTransformsAttr(Vt.Matrix4dArray([bind]))
    anim = UsdSkel.Animation.Define(stage, "/World/Rig/Skel/Anim")
    anim.CreateJointsAttr(["hand"])
    anim.CreateRotationsAttr(Vt.QuatfArray([Gf.Quatf(1.0)]))
    anim.CreateScalesAttr(Vt.Vec3hArray([Gf.Vec3h(1.0, 1.0, 1.0)]))
    translations = anim.CreateTranslationsAttr()
    for f in range(1, frames + 1):
        centre = 0.9 - 1.1 * (f - 1) / (frames - 1)
        translations.Set(Vt.Vec3fArray([Gf.Vec3f(0.0, 5.0 + centre - 2.0, 0.0)]), f)
    UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets([anim.GetPath()])

    vertices, faces = box([-0.5, 4.5, -0.5], [0.5, 5.5, 0.5])
    hand = define_mesh(stage, "/World/Rig/Hand", vertices, np.full(len(faces), 3), faces.ravel(), role="collider")
    binding = UsdSkel.BindingAPI.Apply(hand.GetPrim())
    binding.CreateSkeletonRel().SetTargets([skel.GetPath()])
    binding.CreateJointIndicesPrimvar(True, 1).Set(Vt.IntArray([0]))
    binding.CreateJointWeightsPrimvar(True, 1).Set(Vt.FloatArray([1.0]))
    binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))
    assert root
    return export(stage, path)


def write_instanced_scene(path) -> Path:
    """Two instances of ``/Asset`` (a sheet with time-sampled points and a skin role): every mesh
    of the stage lives inside an instance."""
    stage = new_stage(1, 4)
    points, counts, indices = sheet_topology(5, 5)
    asset = stage.DefinePrim("/Asset")
    stage.GetRootLayer().GetPrimAtPath("/Asset").specifier = Sdf.SpecifierClass
    sheet = define_mesh(stage, "/Asset/Sheet", points, counts, indices, role="skin")
    set_points(sheet, {t: wavy(points, t) for t in (1, 2, 3, 4)})
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    for name in ("A", "B"):
        instance = stage.DefinePrim(f"/World/{name}")
        instance.GetInherits().AddInherit(asset.GetPath())
        instance.SetInstanceable(True)
    return export(stage, path)


LOD_SIZES = {"high": (11, 10), "low": (7, 6)}  # 110 and 42 points


def write_variant_scene(path) -> Path:
    """``/Char`` with a ``lod`` variant set: ``high`` (110 points) and ``low`` (42 points), each
    defining ``/Char/Body`` with its own animated points; ``high`` is selected.  A ``look`` variant
    set gives the body a colour (the delta must not depend on it)."""
    stage = new_stage(1, 4)
    char = UsdGeom.Xform.Define(stage, "/Char").GetPrim()
    stage.SetDefaultPrim(char)
    lod = char.GetVariantSets().AddVariantSet("lod")
    for name, (nx, nz) in LOD_SIZES.items():
        lod.AddVariant(name)
        lod.SetVariantSelection(name)
        with lod.GetVariantEditContext():
            points, counts, indices = sheet_topology(nx, nz)
            body = define_mesh(stage, "/Char/Body", points, counts, indices, role="skin")
            set_points(body, {t: wavy(points, t) for t in (1, 2, 3, 4)})
    lod.SetVariantSelection("high")
    look = char.GetVariantSets().AddVariantSet("look")
    for name in ("plain", "fancy"):
        look.AddVariant(name)
        look.SetVariantSelection(name)
        with look.GetVariantEditContext():
            stage.DefinePrim("/Char/Looks").CreateAttribute("flavour", Sdf.ValueTypeNames.String).Set(name)
            colour = (0.8, 0.7, 0.6) if name == "plain" else (0.9, 0.1, 0.5)
            body = stage.OverridePrim("/Char/Body")
            body.CreateAttribute("primvars:displayColor", Sdf.ValueTypeNames.Color3fArray).Set(Vt.Vec3fArray([colour]))
    look.SetVariantSelection("plain")
    return export(stage, path)


def write_subframe_scene(path, start: int = 1, end: int = 8, step: float = 0.25) -> Path:
    """A sheet whose points are sampled every ``step`` frames (motion blur) from start to end."""
    stage = new_stage(start, end)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    points, counts, indices = sheet_topology(7, 7)
    sheet = define_mesh(stage, "/World/Sheet", points, counts, indices, role="skin")
    times = np.arange(start, end + 1e-9, step)
    set_points(sheet, {float(t): wavy(points, float(t), amplitude=0.6) for t in times})
    return export(stage, path)


def write_far_sheet_scene(path, origin=(1.0e5, 300.0, -45000.0), travel=(0.0, 0.0, 0.0), animate_points: bool = True,
                          frames: int = 5) -> Path:
    """A sheet under ``/World/Far`` translated to ``origin`` and moving by ``travel`` per frame;
    its own points wave (or stay static with ``animate_points=False``)."""
    stage = new_stage(1, frames)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    far = UsdGeom.Xform.Define(stage, "/World/Far")
    op = far.AddTranslateOp()
    for f in range(1, frames + 1):
        op.Set(Gf.Vec3d(*(np.asarray(origin, float) + (f - 1) * np.asarray(travel, float))), f)
    points, counts, indices = sheet_topology(9, 9, 3.0)
    sheet = define_mesh(stage, "/World/Far/Sheet", points, counts, indices, role="skin")
    if animate_points:
        set_points(sheet, {f: wavy(points, f) for f in range(1, frames + 1)})
    return export(stage, path)


def move_far(scene, origin=(1.0e5, 300.0, -45000.0)) -> Path:
    """Move the arm scene's SkelRoot ``/Arm`` (skeleton and skin with it) far from the origin, in place."""
    stage = Usd.Stage.Open(str(scene))
    UsdGeom.Xformable(stage.GetPrimAtPath("/Arm")).AddTranslateOp(opSuffix="far").Set(Gf.Vec3d(*origin))
    stage.GetRootLayer().Save()
    return Path(scene)
