"""Which meshes deform without --mesh, and what ``inspect`` says about every mesh (issue 8, item 5).

Runs hash the input before and after and list the output folder after."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, Vt
from usd_test_helpers import asset, file_hash, write_sheet_stage

from pyramid_warp import scenes
from pyramid_warp.cli import main
from pyramid_warp.usd.stage import open_stage, select_skins

CHARACTERS = {
    "CesiumMan.usdz": "/CesiumMan/Geom/Z_UP/Armature/Skeleton_torso_joint_1_3/Cesium_Man_2",
    "RiggedSimple.usdz": "/RiggedSimple/Geom/Z_UP/Armature/Bone_3/Cylinder_2",
    "RiggedFigure.usdz": "/RiggedFigure/Geom/Z_UP/Armature/torso_joint_1_2/Proxy_1",
    "SoC-ElephantWithMonochord.usdc": "/SoC_ElephantWithMonochord/Object/Elefant/Elefant1",
}


def _quad(stage, path, offset, animated_points=False, animated_xform=False, nan_at=None, role=None):
    mesh = UsdGeom.Mesh.Define(stage, path)
    base = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0, 0], [2, 1, 0]], np.float32) + offset
    mesh.CreateFaceVertexCountsAttr([4, 4])
    mesh.CreateFaceVertexIndicesAttr([0, 1, 2, 3, 1, 4, 5, 2])
    points = mesh.CreatePointsAttr()
    if animated_points:
        for f in (1, 2, 3):
            p = base + [0, 0.1 * f, 0]
            if nan_at == f:
                p[2] = np.nan
            points.Set(Vt.Vec3fArray.FromNumpy(p.astype(np.float32)), f)
    else:
        points.Set(Vt.Vec3fArray.FromNumpy(base))
    if animated_xform:
        op = mesh.AddTranslateOp()
        for f in (1, 2, 3):
            op.Set(Gf.Vec3d(0.1 * f, 0, 0), f)
    if role:
        mesh.GetPrim().CreateAttribute("pyramid:role", Sdf.ValueTypeNames.String, custom=True).Set(role)
    return mesh


def _mixed_stage(path: Path, bad: bool = False) -> Path:
    """An animated sheet (no role), a static prop, a rigidly moving mesh, a collider and, with
    ``bad``, a mesh with a NaN point at frame 2 and a non-manifold one (an edge shared by 3 faces)."""
    write_sheet_stage(path, frames=3, role=False)
    stage = Usd.Stage.Open(str(path))
    _quad(stage, "/World/Prop", [10, 0, 0])
    _quad(stage, "/World/Door", [20, 0, 0], animated_xform=True)
    _quad(stage, "/World/Wall", [30, 0, 0], animated_points=True, role="collider")
    if bad:
        _quad(stage, "/World/Broken", [40, 0, 0], animated_points=True, nan_at=2)
        fin = _quad(stage, "/World/Fin", [50, 0, 0], animated_points=True)
        fin.GetFaceVertexCountsAttr().Set([4, 4, 3])
        fin.GetFaceVertexIndicesAttr().Set([0, 1, 2, 3, 1, 4, 5, 2, 1, 2, 4])  # a third face on edge (1, 2)
    stage.GetRootLayer().Save()
    return path


def test_deforming_meshes_are_chosen_without_mesh_or_role(tmp_path, capsys):
    shot = _mixed_stage(tmp_path / "shot.usda")
    before = file_hash(shot)
    selection = select_skins(open_stage(shot))
    assert [str(p.GetPath()) for p in selection.prims] == ["/World/Sheet"]  # not the prop, door or collider
    assert selection.how == "automatic" and selection.kinds == {"/World/Sheet": "animated points"}
    out = tmp_path / "out" / "o.usdc"
    out.parent.mkdir()
    assert main(["deform", str(shot), "-o", str(out), "--report", str(out.with_suffix(".json")), "--device", "cpu"]) == 0
    captured = capsys.readouterr()
    said = ("deforming /World/Sheet (animated points): chosen automatically (no --mesh and no pyramid:role = "
            '"skin" in the stage)')
    err = captured.err.splitlines()
    assert said in err[:next(i for i, line in enumerate(err) if line.startswith("frame "))]  # before the frames
    assert said not in captured.out  # once: a note on stderr, not again among the results
    report = json.loads(out.with_suffix(".json").read_text())
    assert report["selection"] == {"how": "automatic", "kinds": {"/World/Sheet": "animated points"}, "summary": said}
    assert [m["path"] for m in report["meshes"]] == ["/World/Sheet"]
    assert file_hash(shot) == before
    assert sorted(p.name for p in out.parent.iterdir()) == ["o.json", "o.preview.usda", "o.usdc"]


def test_a_role_or_mesh_flag_still_decides(tmp_path):
    shot = _mixed_stage(tmp_path / "shot.usda")
    stage = open_stage(shot)
    assert [str(p.GetPath()) for p in select_skins(stage, ["/World/Door"]).prims] == ["/World/Door"]
    stage.GetPrimAtPath("/World/Prop").CreateAttribute("pyramid:role", Sdf.ValueTypeNames.String).Set("skin")
    chosen = select_skins(stage)
    assert [str(p.GetPath()) for p in chosen.prims] == ["/World/Prop"] and chosen.how == "pyramid:role"


def test_nothing_that_deforms_is_an_error_listing_the_meshes(tmp_path, capsys):
    shot = write_sheet_stage(tmp_path / "static.usda", animate=False, role=False)
    before = file_hash(shot)
    assert main(["deform", str(shot), "-o", str(tmp_path / "o.usdc"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "no mesh selected: the stage has no UsdSkel-bound mesh and no mesh with animated points" in err
    assert "\n  /World/Sheet" in err
    assert file_hash(shot) == before and sorted(p.name for p in tmp_path.iterdir()) == ["static.usda"]


def test_inspect_lists_every_mesh_with_what_deform_would_do(tmp_path, capsys):
    shot = _mixed_stage(tmp_path / "shot.usda", bad=True)
    before = file_hash(shot)
    assert main(["inspect", str(shot), "--json"]) == 2  # deform would refuse: a pre-flight check fails
    info = json.loads(capsys.readouterr().out)
    rows = {m["path"]: m for m in info["meshes"]}
    assert set(rows) == {"/World/Sheet", "/World/Prop", "/World/Door", "/World/Wall", "/World/Broken", "/World/Fin"}
    assert rows["/World/Sheet"]["kind"] == "animated points" and rows["/World/Sheet"]["deform_would"] == "deform"
    assert (rows["/World/Sheet"]["points"], rows["/World/Sheet"]["faces"]) == (25, 16)
    assert rows["/World/Prop"]["kind"] == "static" and rows["/World/Prop"]["deform_would"] == "leave"
    assert rows["/World/Door"]["kind"] == "animated transform" and "moves rigidly" in rows["/World/Door"]["why"]
    assert rows["/World/Wall"]["deform_would"] == "collide" and rows["/World/Wall"]["role"] == "collider"
    assert rows["/World/Broken"]["deform_would"] == "refuse"
    assert "prim /World/Broken, frame 2: vertex 2 is not finite" in rows["/World/Broken"]["why"]
    assert rows["/World/Fin"]["deform_would"] == "refuse" and "non-manifold" in rows["/World/Fin"]["why"]
    assert info["deform_would"] == "stop: prims /World/Broken, /World/Fin would be refused (pass --mesh to deform the others)"
    assert [c["path"] for c in info["colliders"]] == ["/World/Wall"]
    assert info["frames"]["range"] == [1.0, 3.0]
    assert main(["inspect", str(shot)]) == 2
    text = capsys.readouterr().out
    assert "  /World/Prop: static, 6 points, 2 faces -> leave: nothing animates it" in text
    assert "  /World/Fin: animated points, 6 points, 3 faces -> refuse: prim /World/Fin: edge (1, 2) is shared by 3 faces" in text
    assert "deform would stop: prims /World/Broken, /World/Fin would be refused" in text
    # what inspect refuses, deform refuses
    assert main(["deform", str(shot), "-o", str(tmp_path / "o.usdc"), "--quiet", "--device", "cpu"]) == 2
    assert "prim /World/Fin: edge (1, 2) is shared by 3 faces" in capsys.readouterr().err
    assert file_hash(shot) == before and sorted(p.name for p in tmp_path.iterdir()) == ["shot.usda"]


def test_inspect_of_a_clean_stage_exits_zero(tmp_path, capsys):
    shot = scenes.write_arm_scene(tmp_path / "arm.usda")
    assert main(["inspect", str(shot)]) == 0
    text = capsys.readouterr().out
    assert "/Arm/Body: UsdSkel-bound, 158 points, 168 faces -> deform: selected by pyramid:role" in text
    assert "\ndeform would run" in text


@pytest.mark.parametrize("name", sorted(CHARACTERS))
def test_inspect_on_the_characters_finds_the_skinned_mesh(name, capsys):
    path = asset(name)
    before = file_hash(path)
    assert main(["inspect", str(path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    rows = {m["path"]: m for m in info["meshes"]}
    assert rows[CHARACTERS[name]]["kind"] == "UsdSkel-bound"
    assert rows[CHARACTERS[name]]["deform_would"] == "deform" and "automatically" in rows[CHARACTERS[name]]["why"]
    assert info["selection"]["how"] == "automatic" and info["deform_would"] == "run"
    assert all(m["deform_would"] in ("deform", "leave") for m in info["meshes"])
    assert file_hash(path) == before


@pytest.mark.parametrize("name", ["CesiumMan.usdz", "RiggedSimple.usdz", "RiggedFigure.usdz"])
def test_deform_on_the_characters_without_mesh(name, tmp_path, capsys):
    path = asset(name)
    before = file_hash(path)
    out = tmp_path / "o.usdc"
    assert main(["deform", str(path), "-o", str(out), "--frames", "2:4", "--device", "cpu"]) == 0
    printed = capsys.readouterr()
    # Said once, on stderr before the frames (what is being done, not a result).
    said = [line for line in printed.err.splitlines() if line.startswith(f"deforming {CHARACTERS[name]} ")]
    assert len(said) == 1 and said[0].startswith(f"deforming {CHARACTERS[name]} (UsdSkel-bound): chosen automatically")
    assert not [line for line in printed.out.splitlines() if line.startswith("deforming ")]
    composed = Usd.Stage.Open(str(tmp_path / "o.preview.usda"))
    points = np.array(UsdGeom.Mesh(composed.GetPrimAtPath(CHARACTERS[name])).GetPointsAttr().Get(3.0))
    assert np.isfinite(points).all()
    assert file_hash(path) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o.preview.usda", "o.usdc"]
