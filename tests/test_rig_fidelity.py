"""Standard UsdSkel rigs come out as UsdSkel poses them (issue 25): joint weights that do not sum to
1 under a root joint far from the origin, blend shapes (sparse, with inbetweens) on skinned meshes
and on meshes with no joint influences, dual-quaternion skinning with blend shapes, out-of-range
joint indices refused, instanced copies reported, ``leftHanded`` orientation honoured, and a facial
rig as a DCC exports it.  With ``--iterations 0`` the output is the skinned input, compared at
every frame with ``UsdSkel.BakeSkinning`` (and with a float64 skinning of UsdSkel's own skinning
transforms)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import rig_scenes
from pxr import Usd, UsdGeom, UsdSkel, Vt
from usd_test_helpers import composed_world_points, diagonal, file_hash

from pyramid_warp import scenes
from pyramid_warp.cli import main

# UsdSkel poses in float32; BakeSkinning's own round-off at 100-200 units is a few 1e-7 of a limb.
BOUND = 1e-6


def deform(scene, tmp_path, *flags: str) -> tuple[Usd.Stage, dict]:
    """``pyramid-warp deform`` on ``scene`` with ``flags``; the composed preview and the report."""
    out, report = tmp_path / "out.usdc", tmp_path / "report.json"
    assert main(["deform", str(scene), "-o", str(out), "--quiet", "--device", "cpu", "--report", str(report),
                 *flags]) == 0
    return Usd.Stage.Open(str(out.with_name("out.preview.usda"))), json.loads(report.read_text())


def worst_against_bake(scene, preview: Usd.Stage, mesh: str, times) -> float:
    """The largest distance, over ``times``, between the preview's points and BakeSkinning's, as a
    share of the baked mesh's bounding-box diagonal."""
    baked = rig_scenes.baked_world_points(scene, mesh, times)
    return max(np.abs(composed_world_points(preview, mesh, t) - baked[t]).max() / diagonal(baked[t]) for t in times)


def float64_skinned(stage: Usd.Stage, mesh: str, t: float) -> np.ndarray:
    """Linear blend skinning in float64 from UsdSkel's skinning transforms and influences, then
    the skeleton's local-to-world: sum_k w_k [p, 1] geomBind X_k, times the skeleton's transform."""
    prim = stage.GetPrimAtPath(mesh)
    cache = UsdSkel.Cache()
    root = UsdSkel.Root.Find(prim)
    cache.Populate(root, Usd.PrimDefaultPredicate)
    query = cache.GetSkinningQuery(prim)
    skel_query = cache.GetSkelQuery(UsdSkel.BindingAPI(prim).GetInheritedSkeleton())
    points = np.asarray(UsdGeom.Mesh(prim).GetPointsAttr().Get(t), np.float64)
    indices, weights = query.ComputeVaryingJointInfluences(len(points), t)
    per_point = query.GetNumInfluencesPerComponent()
    indices = np.asarray(indices).reshape(-1, per_point)
    weights = np.asarray(weights, np.float64).reshape(-1, per_point)
    transforms = np.array(skel_query.ComputeSkinningTransforms(t)).reshape(-1, 4, 4)
    bound = np.hstack([points, np.ones((len(points), 1))]) @ np.array(query.GetGeomBindTransform(t))
    skinned = sum(weights[:, k, None] * np.einsum("ni,nij->nj", bound, transforms[indices[:, k]])
                  for k in range(per_point))[:, :3]
    skeleton = np.array(UsdGeom.Xformable(skel_query.GetSkeleton().GetPrim()).ComputeLocalToWorldTransform(t))
    return skinned @ skeleton[:3, :3] + skeleton[3, :3]


# ------------------------------------------------------------------------------------------------
# Joint weights that do not sum to 1


@pytest.mark.parametrize("weight_sum", [0.6, 0.98, 1.4, "0.6 to 1.4"])
def test_weights_not_summing_to_one_are_posed_as_usdskel_poses_them(tmp_path, weight_sum):
    points = rig_scenes.tube()[0]
    sums = np.linspace(0.6, 1.4, len(points)) if weight_sum == "0.6 to 1.4" else weight_sum
    scene = rig_scenes.write_weight_sum_rig(tmp_path / "rig.usda", sums, frames=4, travel=120.0)
    preview, _ = deform(scene, tmp_path, "--iterations", "0")
    assert worst_against_bake(scene, preview, "/World/Rig/Body", range(1, 5)) <= BOUND
    source = Usd.Stage.Open(str(scene))
    for t in range(1, 5):
        exact = float64_skinned(source, "/World/Rig/Body", t)
        # the root joint has walked 120 units: within the round-off of the written float32 points
        ulp = float(np.spacing(np.float32(np.abs(exact).max())))
        assert np.abs(composed_world_points(preview, "/World/Rig/Body", t) - exact).max() <= 2 * ulp


# ------------------------------------------------------------------------------------------------
# Blend shapes


@pytest.mark.parametrize("method", [None, "dualQuaternion"])
def test_blend_shapes_are_applied_before_skinning_and_on_meshes_with_no_joints(tmp_path, capsys, method):
    scene = rig_scenes.write_blend_shape_rig(tmp_path / "rig.usda", frames=5, method=method)
    preview, report = deform(scene, tmp_path, "--iterations", "0")
    assert "blend shapes" not in capsys.readouterr().err + json.dumps(report["summary"]["warnings"])
    # The blend-shape weights' own sample (2.5, between the joints' two samples) is solved too.
    times = [1, 2, 2.5, 3, 4, 5]
    assert [row["time"] for row in report["per_frame"]] == times
    for mesh in ("/World/Rig/Body", "/World/Rig/Face"):  # Face: blend shapes, no joint influences
        assert worst_against_bake(scene, preview, mesh, times) <= BOUND, mesh
    # The shapes moved the points (an inbetween-driven sweep), so matching BakeSkinning shows them.
    face = composed_world_points(preview, "/World/Rig/Face", 5)
    source = Usd.Stage.Open(str(scene))
    prim = source.GetPrimAtPath("/World/Rig/Face")
    to_world = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(5))
    rest = np.asarray(UsdGeom.Mesh(prim).GetPointsAttr().Get(5), np.float64) @ to_world[:3, :3] + to_world[3, :3]
    assert np.abs(face - rest).max() > 0.05 * diagonal(rest)


def test_blend_shape_only_mesh_is_chosen_and_listed_as_skinned(tmp_path, capsys):
    scene = rig_scenes.write_blend_shape_rig(tmp_path / "rig.usda", frames=3)
    assert main(["inspect", str(scene), "--json"]) == 0
    rows = {m["path"]: m for m in json.loads(capsys.readouterr().out)["meshes"]}
    assert rows["/World/Rig/Face"]["kind"] == "UsdSkel-bound" and rows["/World/Rig/Face"]["deform_would"] == "deform"


def _retarget_smile(stage):
    UsdSkel.BindingAPI(stage.GetPrimAtPath("/World/Rig/Body")).GetBlendShapeTargetsRel().SetTargets(
        ["/World/Rig/Body/smile"])


def _short_smile(stage):
    shape = UsdSkel.BlendShape(stage.GetPrimAtPath("/World/Rig/Body/smile"))
    shape.GetOffsetsAttr().Set(Vt.Vec3fArray(list(shape.GetOffsetsAttr().Get())[:-1]))


def _smile_past_the_mesh(stage):
    shape = UsdSkel.BlendShape(stage.GetPrimAtPath("/World/Rig/Body/smile"))
    indices = list(shape.GetPointIndicesAttr().Get())
    shape.GetPointIndicesAttr().Set(Vt.IntArray(indices[:-1] + [72]))


@pytest.mark.parametrize("fault, message", [
    (_retarget_smile, "prim /World/Rig/Body: skel:blendShapes names 2 shapes but skel:blendShapeTargets gives 1 "
                      "BlendShape prim; UsdSkel applies none of them"),
    (_short_smile, "blend shape /World/Rig/Body/smile: 23 offsets for 24 pointIndices"),
    (_smile_past_the_mesh, "blend shape /World/Rig/Body/smile: point index 72 is outside the 72 points of "
                           "/World/Rig/Body"),
])
def test_broken_blend_shapes_are_refused_naming_the_prim(tmp_path, capsys, fault, message):
    scene = rig_scenes.write_blend_shape_rig(tmp_path / "rig.usda", frames=3)
    stage = Usd.Stage.Open(str(scene))
    fault(stage)
    stage.GetRootLayer().Save()
    assert main(["inspect", str(scene)]) == 2
    assert message in capsys.readouterr().out
    assert main(["deform", str(scene), "-o", str(tmp_path / "out.usdc"), "--device", "cpu"]) == 2
    assert message in capsys.readouterr().err.strip().splitlines()[-1]


# ------------------------------------------------------------------------------------------------
# Out-of-range joint indices


@pytest.mark.parametrize("bad_index", [3, -1])
def test_an_out_of_range_joint_index_is_refused_by_deform_and_inspect(tmp_path, capsys, bad_index):
    scene = rig_scenes.write_bad_joint_index_rig(tmp_path / "rig.usda", bad_index)
    before = file_hash(scene)
    message = (f"prim /World/Rig/Body: skel:jointIndices holds joint index {bad_index} (point 7), outside the 3 "
               "joints of its skeleton /World/Rig/Skel (0 to 2)")
    assert main(["deform", str(scene), "-o", str(tmp_path / "out.usdc"), "--device", "cpu"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("pyramid-warp: error: prim /World/Rig/Body") and message in err[-1]  # one line
    assert main(["inspect", str(scene)]) == 2
    text = capsys.readouterr().out
    assert f"/World/Rig/Body: UsdSkel-bound, 72 points, 64 faces -> refuse: {message}" in text
    assert "deform would stop: prim /World/Rig/Body would be refused" in text
    assert file_hash(scene) == before and sorted(p.name for p in tmp_path.iterdir()) == ["rig.usda"]


# ------------------------------------------------------------------------------------------------
# Instanced copies beside an editable hero


def test_instanced_copies_are_listed_and_deform_says_it_left_them_alone(tmp_path, capsys):
    scene = rig_scenes.write_instanced_rig(tmp_path / "crowd.usda")
    assert main(["inspect", str(scene)]) == 0
    text = capsys.readouterr().out
    for copy in ("CrowdA", "CrowdB"):
        assert (f"/World/{copy}/Rig/Body: UsdSkel-bound, 72 points, 64 faces -> leave: inside an instance, where a "
                "layer cannot override it; make its instance editable (instanceable = false)") in text
    assert "/World/Hero/Rig/Body: UsdSkel-bound, 72 points, 64 faces -> deform: chosen automatically" in text
    note = ("left alone 2 mesh prims inside instances (/World/CrowdA/Rig/Body, /World/CrowdB/Rig/Body): a layer "
            "cannot override an instance's prims; make an instance editable (instanceable = false)")
    assert note in text
    out = tmp_path / "out.usdc"
    assert main(["deform", str(scene), "-o", str(out), "--iterations", "0", "--device", "cpu"]) == 0
    shown = capsys.readouterr()
    assert (shown.out + shown.err).count(note) == 1
    # The advice helps: with one copy made editable, that copy is deformed and one is left.
    stage = Usd.Stage.Open(str(scene))
    stage.GetPrimAtPath("/World/CrowdA").SetInstanceable(False)
    stage.GetRootLayer().Save()
    assert main(["deform", str(scene), "-o", str(tmp_path / "again.usdc"), "--iterations", "0", "--device", "cpu"]) == 0
    shown = capsys.readouterr()
    assert "/World/CrowdA/Rig/Body (UsdSkel-bound)" in shown.err
    assert "left alone 1 mesh prim inside instances (/World/CrowdB/Rig/Body)" in shown.out + shown.err


def test_instanced_copies_of_a_skin_chosen_by_role_are_counted_too(tmp_path, capsys):
    scene = rig_scenes.write_instanced_rig(tmp_path / "crowd.usda", role=True)
    assert main(["deform", str(scene), "-o", str(tmp_path / "out.usdc"), "--iterations", "0", "--device", "cpu",
                 "--report", str(tmp_path / "report.json")]) == 0
    capsys.readouterr()
    report = json.loads((tmp_path / "report.json").read_text())
    assert [m["path"] for m in report["meshes"]] == ["/World/Hero/Rig/Body"]
    assert any(w.startswith("left alone 2 mesh prims inside instances (/World/CrowdA/Rig/Body, /World/CrowdB/Rig/Body)")
               for w in report["summary"]["warnings"])


# ------------------------------------------------------------------------------------------------
# orientation = "leftHanded"


def _left_handed_twin(source, target, triangles: bool) -> None:
    """``target``: the arm of ``source`` (triangulated when ``triangles``) written leftHanded with
    each face (i0, i_{n-1}, ..., i1); ``source`` is rewritten right-handed with the same faces.
    Both drop the arm's own pyramid:heightMode: the production defaults solve them."""
    stage = Usd.Stage.Open(str(source))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Arm/Body"))
    mesh.GetPrim().RemoveProperty("pyramid:heightMode")
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get())
    indices = np.asarray(mesh.GetFaceVertexIndicesAttr().Get())
    faces = np.split(indices, np.cumsum(counts)[:-1])
    if triangles:
        faces = [f[[0, k, k + 1]] for f in faces for k in range(1, len(f) - 1)]
    mesh.GetFaceVertexCountsAttr().Set(Vt.IntArray([len(f) for f in faces]))
    mesh.GetFaceVertexIndicesAttr().Set(Vt.IntArray.FromNumpy(np.concatenate(faces).astype(np.int32)))
    stage.GetRootLayer().Save()
    mesh.GetFaceVertexIndicesAttr().Set(Vt.IntArray.FromNumpy(
        np.concatenate([np.concatenate([f[:1], f[:0:-1]]) for f in faces]).astype(np.int32)))
    mesh.GetOrientationAttr().Set(UsdGeom.Tokens.leftHanded)
    stage.GetRootLayer().Export(str(target))


@pytest.mark.parametrize("triangles", [False, True], ids=["quads and triangles", "triangles"])
def test_a_left_handed_mesh_deforms_like_its_right_handed_twin(tmp_path, triangles):
    right = scenes.write_arm_scene(tmp_path / "right.usda", frames=4, rings=7, segments=8)
    left = tmp_path / "left.usda"
    _left_handed_twin(right, left, triangles)
    (tmp_path / "r").mkdir()
    (tmp_path / "l").mkdir()
    right_preview, _ = deform(right, tmp_path / "r")  # the defaults: bending and volume on
    left_preview, _ = deform(left, tmp_path / "l")
    assert UsdGeom.Mesh(left_preview.GetPrimAtPath("/Arm/Body")).GetOrientationAttr().Get() == UsdGeom.Tokens.leftHanded
    for t in range(1, 5):
        expected = composed_world_points(right_preview, "/Arm/Body", t)
        assert np.abs(composed_world_points(left_preview, "/Arm/Body", t) - expected).max() <= 1e-6 * diagonal(expected)
    # The written topology is the input's own: only points are overridden.
    delta = Usd.Stage.Open(str(tmp_path / "l" / "out.usdc"))
    assert not delta.GetPrimAtPath("/Arm/Body").GetAttribute("faceVertexIndices").HasAuthoredValue()


# ------------------------------------------------------------------------------------------------
# Used as its users will: a facial rig as a DCC exports it


def test_a_facial_rig_from_a_four_influence_exporter(tmp_path):
    scene = rig_scenes.write_facial_rig(tmp_path / "head.usda", frames=12)
    times = range(1001, 1013)
    source = Usd.Stage.Open(str(scene))
    influences = UsdSkel.BindingAPI(source.GetPrimAtPath("/Head/Geo/Face"))
    sums = np.asarray(influences.GetJointWeightsPrimvar().Get()).reshape(-1, 4).sum(1)
    assert 0.969 < sums.min() < 0.975 and 1.015 < sums.max() < 1.021  # not renormalised
    (tmp_path / "zero").mkdir()
    preview, _ = deform(scene, tmp_path / "zero", "--iterations", "0")
    assert worst_against_bake(scene, preview, "/Head/Geo/Face", times) <= BOUND
    # The defaults solve around that pose: a soft-tissue correction of a few per cent of the diagonal.
    (tmp_path / "defaults").mkdir()
    solved, report = deform(scene, tmp_path / "defaults")
    baked = rig_scenes.baked_world_points(scene, "/Head/Geo/Face", times)
    offsets = [np.abs(composed_world_points(solved, "/Head/Geo/Face", t) - baked[t]).max() / diagonal(baked[t])
               for t in times]
    print(f"facial rig: defaults against BakeSkinning up to {max(offsets):.3g} of the diagonal")
    assert max(offsets) < 0.1 and report["summary"]["frames"] == 12
