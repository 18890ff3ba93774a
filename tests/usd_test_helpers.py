"""Independent USD references for the USD/CLI tests: UsdSkel's own skinning, composed world points,
validators, file hashes.  Nothing here uses pyramid_warp's reading code."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom, UsdSkel, UsdValidation

# The usd-wg characters: $PYRAMID_WARP_ASSETS, else ../shared/assets/usd-wg beside the checkout.
ASSETS_ENV = "PYRAMID_WARP_ASSETS"
ASSETS = Path(os.environ.get(ASSETS_ENV) or Path(__file__).resolve().parents[2] / "shared/assets/usd-wg")


def checkout_env(**extra: str) -> dict:
    """The environment for running ``python -m pyramid_warp`` from this checkout in a subprocess: the
    checkout first on ``PYTHONPATH``, keeping what was there (the GPU machine's Warp lives there)."""
    paths = [str(Path(__file__).resolve().parents[1]), os.environ.get("PYTHONPATH", "")]
    return {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in paths if p), **extra}


def asset(name: str) -> Path:
    """The real character ``name``, or a skip that says where it was looked for."""
    path = ASSETS / name
    if not path.is_file():
        how = f"${ASSETS_ENV}" if os.environ.get(ASSETS_ENV) else f"the default; set ${ASSETS_ENV} to the usd-wg folder"
        pytest.skip(f"test asset {name} not found at {path} ({how})")
    return path


def _skinning_queries(stage: Usd.Stage) -> dict:
    cache = UsdSkel.Cache()
    queries = {}
    for prim in stage.Traverse():
        if prim.IsA(UsdSkel.Root):
            root = UsdSkel.Root(prim)
            cache.Populate(root, Usd.PrimDefaultPredicate)
            for binding in cache.ComputeSkelBindings(root, Usd.PrimDefaultPredicate):
                skel_query = cache.GetSkelQuery(binding.GetSkeleton())
                for target in binding.GetSkinningTargets():
                    queries[str(target.GetPrim().GetPath())] = (skel_query, target)
    return queries


def skinned_prim_paths(stage: Usd.Stage) -> list[str]:
    return sorted(_skinning_queries(stage))


def composed_world_points(stage: Usd.Stage, path: str, t: float) -> np.ndarray:
    """World-space points of mesh ``path`` as a viewer shows them: UsdSkel's ComputeSkinnedPoints
    through the skeleton's transform when the mesh is skinned, else points through the mesh's
    local-to-world."""
    prim = stage.GetPrimAtPath(path)
    points = UsdGeom.Mesh(prim).GetPointsAttr().Get(t)
    queries = _skinning_queries(stage)
    if path in queries:
        skel_query, target = queries[path]
        assert target.ComputeSkinnedPoints(skel_query.ComputeSkinningTransforms(t), points, t)
        matrix = np.array(UsdGeom.Xformable(skel_query.GetSkeleton().GetPrim()).ComputeLocalToWorldTransform(t))
    else:
        matrix = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(t))
    return np.asarray(points, np.float64) @ matrix[:3, :3] + matrix[3, :3]


def diagonal(points: np.ndarray) -> float:
    return float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))


def validation_errors(stage: Usd.Stage) -> list[str]:
    """Every UsdValidation validator that usd-core ships, run on ``stage``."""
    registry = UsdValidation.ValidationRegistry()
    names = [m.name for m in registry.GetAllValidatorMetadata()]
    context = UsdValidation.ValidationContext(registry.GetOrLoadValidatorsByName(names))
    return [f"{e.GetType()}: {e.GetMessage()}" for e in context.Validate(stage)]


def file_hash(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def new_stage(frames: int) -> Usd.Stage:
    """An in-memory stage as exporters write them: Y up, centimetres, 24 fps, frames 1 to ``frames``,
    its default prim the Xform ``/World``."""
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    stage.SetTimeCodesPerSecond(24)
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(frames)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    return stage


def write_sheet_stage(path, frames: int = 4, *, animate: bool = True, nan_at: float | None = None,
                      topology_change_at: float | None = None, weight_values=None, parent_matrix=None,
                      role: bool = True) -> Path:
    """A 4 x 4 quad sheet ``/World/Sheet`` (25 points) with time-sampled points rising by 0.1 per
    frame, and optional faults: a NaN point at ``nan_at``, different faceVertexIndices from
    ``topology_change_at``, a ``primvars:pyramid:attract`` of ``weight_values``, no animation."""
    from pxr import Gf, Sdf, Vt

    stage = new_stage(frames)
    world = UsdGeom.Xform(stage.GetPrimAtPath("/World"))
    if parent_matrix is not None:
        world.AddTransformOp().Set(Gf.Matrix4d(*np.asarray(parent_matrix, float).ravel()))
    u = np.linspace(0.0, 4.0, 5)
    gx, gz = np.meshgrid(u, u, indexing="ij")
    rest = np.stack([gx, np.zeros_like(gx), gz], -1).reshape(-1, 3)
    a = (np.arange(4)[:, None] * 5 + np.arange(4)[None, :]).ravel()
    indices = np.stack([a, a + 1, a + 6, a + 5], 1).ravel().astype(np.int32)
    mesh = UsdGeom.Mesh.Define(stage, "/World/Sheet")
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(16, 4, np.int32)))
    index_attr = mesh.CreateFaceVertexIndicesAttr()
    if topology_change_at is None:
        index_attr.Set(Vt.IntArray.FromNumpy(indices))
    else:
        index_attr.Set(Vt.IntArray.FromNumpy(indices), 1)
        index_attr.Set(Vt.IntArray.FromNumpy(np.roll(indices.reshape(16, 4), 1, axis=0).ravel()), topology_change_at)
    if role:
        mesh.GetPrim().CreateAttribute("pyramid:role", Sdf.ValueTypeNames.String, custom=True).Set("skin")
    points = mesh.CreatePointsAttr()
    if animate:
        for f in range(1, frames + 1):
            p = rest + np.array([0.0, 0.1 * (f - 1), 0.0])
            if nan_at is not None and f == nan_at:
                p[7] = np.nan
            points.Set(Vt.Vec3fArray.FromNumpy(p.astype(np.float32)), f)
    else:
        points.Set(Vt.Vec3fArray.FromNumpy(rest.astype(np.float32)))
    if weight_values is not None:
        UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("pyramid:attract", Sdf.ValueTypeNames.FloatArray,
                                                UsdGeom.Tokens.vertex).Set(Vt.FloatArray(list(weight_values)))
    path = Path(path)
    stage.GetRootLayer().Export(str(path))
    return path


def layer_samples(path) -> dict:
    """Every time sample of every attribute of the layer at ``path``: (attribute, time) -> bytes."""
    layer = Sdf.Layer.OpenAsAnonymous(str(path))
    samples = {}

    def visit(spec_path):
        if spec_path.IsPropertyPath():
            for t in layer.ListTimeSamplesForPath(spec_path):
                samples[(str(spec_path), t)] = np.asarray(layer.QueryTimeSample(spec_path, t)).tobytes()

    layer.Traverse(Sdf.Path.absoluteRootPath, visit)
    return samples
