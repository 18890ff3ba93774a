"""End to end through the ``pyramid-warp`` command: deform, inspect, demo, report, progress, bad input."""

from __future__ import annotations

import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom
from usd_test_helpers import (
    asset,
    checkout_env,
    composed_world_points,
    diagonal,
    file_hash,
    skinned_prim_paths,
    validation_errors,
    write_sheet_stage,
)

from pyramid_warp import scenes
from pyramid_warp.app.frame_loop import deform
from pyramid_warp.app.options import DeformOptions
from pyramid_warp.app.progress import Progress
from pyramid_warp.cli import main


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("scenes")
    scenes.write_all(folder)
    return folder


def _max_error_over_frames(source_path, preview_path, mesh: str, frames) -> float:
    """Largest distance, relative to the input's diagonal, between the input as a viewer sees it and
    the composed output, over ``frames``."""
    source, preview = Usd.Stage.Open(str(source_path)), Usd.Stage.Open(str(preview_path))
    worst = 0.0
    for t in frames:
        expected = composed_world_points(source, mesh, t)
        worst = max(worst, np.abs(composed_world_points(preview, mesh, t) - expected).max() / diagonal(expected))
    return worst


@pytest.mark.parametrize("scene, mesh", [("arm.usda", "/Arm/Body"), ("rigid.usda", "/Rigid/Body")])
def test_zero_iterations_reproduce_the_input(scene_dir, tmp_path, scene, mesh):
    out, report_path = tmp_path / "out.usdc", tmp_path / "report.json"
    assert main(["deform", str(scene_dir / scene), "-o", str(out), "--iterations", "0", "--quiet", "--device", "cpu",
                 "--report", str(report_path)]) == 0
    preview = out.with_name("out.preview.usda")
    frames = Usd.Stage.Open(str(preview)).GetStartTimeCode(), Usd.Stage.Open(str(preview)).GetEndTimeCode()
    assert _max_error_over_frames(scene_dir / scene, preview, mesh, np.arange(frames[0], frames[1] + 1)) <= 1e-5
    # Nothing was measured: null in the report (docs/pipeline.md, "Progress and report"), not a made-up 0.
    rows = [row["meshes"][mesh] for row in json.loads(report_path.read_text())["per_frame"]]
    assert rows and all(r["residual"] is None and r["remaining_estimate"] is None for r in rows)


@pytest.mark.parametrize("name, frames", [("CesiumMan.usdz", range(1, 49)), ("RiggedSimple.usdz", range(1, 51))])
def test_zero_iterations_reproduce_real_characters(tmp_path, name, frames):
    source = asset(name)
    (mesh,) = skinned_prim_paths(Usd.Stage.Open(str(source)))
    out = tmp_path / "character.usdc"
    before = file_hash(source)
    assert main(["deform", str(source), "-o", str(out), "--mesh", mesh, "--iterations", "0", "--quiet",
                 "--set", "non_manifold=freeze", "--device", "cpu"]) == 0  # CesiumMan has bow-tie vertices
    preview = out.with_name("character.preview.usda")
    assert _max_error_over_frames(source, preview, mesh, frames) <= 1e-5
    assert skinned_prim_paths(Usd.Stage.Open(str(preview))) == []
    # The composed preview adds no validation error to those of the input itself (CesiumMan's
    # material has one), and the delta layer alone has none.
    assert set(validation_errors(Usd.Stage.Open(str(preview)))) <= set(validation_errors(Usd.Stage.Open(str(source))))
    assert validation_errors(Usd.Stage.Open(str(out))) == []
    assert file_hash(source) == before


def test_rigid_motion_is_followed(scene_dir, tmp_path):
    out = tmp_path / "rigid.usdc"
    report_path = tmp_path / "rigid.json"
    assert main(["deform", str(scene_dir / "rigid.usda"), "-o", str(out), "--iterations", "60", "--rest-frame", "4",
                 "--report", str(report_path), "--quiet", "--device", "cpu"]) == 0
    preview = Usd.Stage.Open(str(out.with_name("rigid.preview.usda")))
    source = Usd.Stage.Open(str(scene_dir / "rigid.usda"))
    rest = np.asarray(source.GetPrimAtPath("/Rigid/Body").GetAttribute("points").Get(1), np.float64)  # identity motion
    for t in range(1, 9):
        rotation, translation = scenes.rigid_motion(t)
        expected = rest @ rotation + translation
        got = composed_world_points(preview, "/Rigid/Body", t)
        assert np.abs(got - expected).max() <= 1e-4 * diagonal(expected), t
    report = json.loads(report_path.read_text())
    assert report["meshes"][0]["rest_pose"] == "frame 4 (--rest-frame)"
    # Rigid motion is the solver's fixed point: every frame settles to round-off, with no rollback.
    rows = [row["meshes"]["/Rigid/Body"] for row in report["per_frame"]]
    assert len(rows) == 8 and all(r["residual"] <= 1e-6 and r["rollbacks"] == 0 for r in rows), rows


def test_report_contents(scene_dir, tmp_path):
    out, report_path = tmp_path / "arm.usdc", tmp_path / "arm.json"
    assert main(["deform", str(scene_dir / "arm.usda"), "-o", str(out), "--frames", "2:6x0.5", "--iterations", "5",
                 "--solver", "jacobi", "--report", str(report_path), "--quiet", "--device", "cpu"]) == 0
    report = json.loads(report_path.read_text())
    assert [row["time"] for row in report["per_frame"]] == [2, 2.5, 3, 3.5, 4, 4.5, 5, 5.5, 6]
    row = report["per_frame"][4]
    assert row["seconds"] == pytest.approx(4 / 24) and row["iterations"] == 5
    assert set(row["meshes"]["/Arm/Body"]) >= {"iterations", "residual", "remaining_estimate", "solve_ms", "max_displacement"}
    assert "collisions" not in row["meshes"]["/Arm/Body"]
    summary = report["summary"]
    assert summary["frames"] == 9 and summary["device"] == "cpu"
    assert summary["output_bytes"] == out.stat().st_size
    assert summary["max_displacement"] == pytest.approx(
        max(r["meshes"]["/Arm/Body"]["max_displacement"] for r in report["per_frame"]))
    # The reported displacement is what a viewer sees between the input and the preview.
    source, preview = Usd.Stage.Open(str(scene_dir / "arm.usda")), Usd.Stage.Open(str(out.with_name("arm.preview.usda")))
    for row in report["per_frame"]:
        seen = np.linalg.norm(composed_world_points(preview, "/Arm/Body", row["time"])
                              - composed_world_points(source, "/Arm/Body", row["time"]), axis=1).max()
        assert row["meshes"]["/Arm/Body"]["max_displacement"] == pytest.approx(seen, rel=1e-3, abs=1e-5), row["time"]
    assert summary["max_displacement"] > 1e-3 * diagonal(composed_world_points(source, "/Arm/Body", 1.0))
    assert report["meshes"][0]["settings"]["solver"] == "jacobi"
    assert report["frames"]["written"] == [1.0, 24.0] and report["frames"]["written_count"] == 9 + 19


def test_collider_counts_reach_the_report(scene_dir, tmp_path):
    report = deform(DeformOptions(input=scene_dir / "belly.usda", output=tmp_path / "b.usdc",
                                                    frames="18:24", device="cpu"))
    counts = [row["meshes"]["/Belly/Skin"]["collisions"] for row in report["per_frame"]]
    assert len(counts) == 7 and counts[-1]["pass1_resolved"] > 0
    assert report["meshes"][0]["colliders"] == ["/Belly/Pusher"]
    assert report["meshes"][0]["painted"] == ["pinned"]


@pytest.mark.parametrize("scene, skin, ball", [("belly.usda", "/Belly/Skin", "/Belly/Pusher"),
                                               ("fast_collider.usda", "/Fast/Tube", "/Fast/Ball")])
def test_no_output_vertex_ends_inside_a_sphere_collider(scene_dir, tmp_path, scene, skin, ball):
    report = deform(DeformOptions(input=scene_dir / scene, output=tmp_path / "c.usdc", device="cpu"))
    source, preview = Usd.Stage.Open(str(scene_dir / scene)), Usd.Stage.Open(report["preview"])
    sphere = UsdGeom.Sphere(source.GetPrimAtPath(ball))
    entered = 0
    for t in range(int(source.GetStartTimeCode()), int(source.GetEndTimeCode()) + 1):
        centre = np.array(sphere.ComputeLocalToWorldTransform(t))[3, :3]
        radius = sphere.GetRadiusAttr().Get(t)
        entered += int((np.linalg.norm(composed_world_points(source, skin, t) - centre, axis=1) < radius).sum())
        depth = radius - np.linalg.norm(composed_world_points(preview, skin, t) - centre, axis=1)
        assert depth.max() <= 1e-4 * radius, t
    assert entered > 0  # the input does cross the collider


def test_no_output_vertex_ends_inside_a_mesh_collider(scene_dir, tmp_path):
    report = deform(DeformOptions(input=scene_dir / "belly_mesh_collider.usda",
                                                    output=tmp_path / "m.usdc", device="cpu"))
    source, preview = Usd.Stage.Open(str(scene_dir / "belly_mesh_collider.usda")), Usd.Stage.Open(report["preview"])
    pusher = UsdGeom.Mesh(source.GetPrimAtPath("/Belly/Pusher"))
    triangles = np.asarray(pusher.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)
    entered = 0
    for t in range(1, 25):
        corners = composed_world_points(source, "/Belly/Pusher", t)[triangles]
        entered += int((_convex_depth(composed_world_points(source, "/Belly/Skin", t), corners) > 0).sum())
        assert _convex_depth(composed_world_points(preview, "/Belly/Skin", t), corners).max() <= 1e-4, t
    assert entered > 0


def _convex_depth(points: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Convex-plane inside test: how far each point lies behind every face plane of a convex
    triangle mesh (``corners`` (F, 3, 3)); > 0 means inside."""
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    if np.dot(normals[0], corners[0, 0] - corners.reshape(-1, 3).mean(axis=0)) < 0:
        normals = -normals  # wound inwards
    offsets = np.einsum("fk,fk->f", normals, corners[:, 0])
    return (offsets[None, :] - points @ normals.T).min(axis=1)


def test_without_colliders_the_collision_module_is_never_needed(scene_dir, tmp_path, monkeypatch):
    for module in ("pyramid_warp.collision", "pyramid_warp.collision.pipeline", "pyramid_warp.collision.colliders",
                   "pyramid_warp.collision.model", "pyramid_warp.collision.state", "pyramid_warp.collision.poses"):
        monkeypatch.setitem(sys.modules, module, None)  # any import of it now fails
    report = deform(DeformOptions(input=scene_dir / "rigid.usda", output=tmp_path / "r.usdc",
                                                    frames="1:3", device="cpu"))
    assert report["frames"]["solved_count"] == 3
    with pytest.raises(ImportError):
        deform(DeformOptions(input=scene_dir / "belly.usda", output=tmp_path / "b.usdc",
                                               frames="1:2", device="cpu"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.preview.usda", "r.usdc"]


def test_dynamics_lags_behind_the_static_solve(scene_dir, tmp_path):
    static = deform(DeformOptions(input=scene_dir / "arm.usda", output=tmp_path / "s.usdc",
                                                    device="cpu", frames="1:12"))
    dynamic = deform(DeformOptions(input=scene_dir / "arm.usda", output=tmp_path / "d.usdc",
                                                     device="cpu", frames="1:12", settings={"dynamics": True}))
    assert dynamic["meshes"][0]["settings"]["dynamics"] is True
    a = composed_world_points(Usd.Stage.Open(static["preview"]), "/Arm/Body", 12)
    b = composed_world_points(Usd.Stage.Open(dynamic["preview"]), "/Arm/Body", 12)
    assert np.abs(a - b).max() > 1e-3 * diagonal(a)


def test_two_skins_in_one_stage(tmp_path):
    path = write_sheet_stage(tmp_path / "two.usda")
    layer = Sdf.Layer.FindOrOpen(str(path))
    assert Sdf.CopySpec(layer, "/World/Sheet", layer, "/World/Other")
    layer.Save()
    report = deform(DeformOptions(input=path, output=tmp_path / "two_out.usdc", device="cpu",
                                                    settings={"iterations": 3}))
    assert [m["path"] for m in report["meshes"]] == ["/World/Sheet", "/World/Other"]  # stage order
    assert all(sorted(row["meshes"]) == ["/World/Other", "/World/Sheet"] for row in report["per_frame"])
    out = Sdf.Layer.FindOrOpen(report["output"])
    for mesh in ("/World/Other", "/World/Sheet"):
        assert list(out.ListTimeSamplesForPath(f"{mesh}.points")) == [1.0, 2.0, 3.0, 4.0]


def test_progress_lines_and_alf_progress(scene_dir, tmp_path):
    lines, alf = io.StringIO(), io.StringIO()
    progress = Progress(stream=lines, alf=True, alf_stream=alf, bar=False)
    deform(DeformOptions(input=scene_dir / "rigid.usda", output=tmp_path / "r.usdc", frames="1:4",
                                           device="cpu"), progress=progress)
    rows = lines.getvalue().splitlines()
    assert len(rows) == 4 and rows[0].startswith("frame 1 (1/4)  iterations ") and " ms  ETA " in rows[0]
    assert alf.getvalue().splitlines() == ["ALF_PROGRESS 25%", "ALF_PROGRESS 50%", "ALF_PROGRESS 75%",
                                           "ALF_PROGRESS 100%"]
    terminal = io.StringIO()
    bar = Progress(stream=terminal, bar=True)
    bar.start(2)
    bar.frame(1.0, 20, 1e-3, 5.0)
    bar.frame(2.0, 20, 1e-3, 5.0)
    assert terminal.getvalue().startswith("\r[############------------] frame 1 (1/2)")
    assert terminal.getvalue().endswith("\n") and terminal.getvalue().count("\n") == 1


def test_inspect_lists_what_would_be_deformed(scene_dir, capsys):
    assert main(["inspect", str(scene_dir / "belly.usda")]) == 0
    text = capsys.readouterr().out
    assert "/Belly/Skin: points input, 169 points, 144 faces" in text
    assert "painted maps: primvars:pyramid:pinned" in text and "/Belly/Pusher: Sphere, animated" in text
    assert "frames: 1:24 -> 24 frame(s)" in text
    assert main(["inspect", str(scene_dir / "arm.usda"), "--json", "--frames", "3:9x2"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["skins"][0]["input"] == "skel" and info["skins"][0]["rest_pose"] == "UsdSkel bind pose"
    assert info["frames"]["count"] == 4 and info["colliders"] == []


def test_demo_runs_and_points_at_its_output(tmp_path, capsys):
    folder = tmp_path / "demo"
    assert main(["demo", "-o", str(folder), "--device", "cpu", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert f"view the result: usdview {folder / 'arm_deformed.preview.usda'}" in out
    preview = Usd.Stage.Open(str(folder / "arm_deformed.preview.usda"))
    assert validation_errors(preview) == [] and skinned_prim_paths(preview) == []
    report = json.loads((folder / "arm_report.json").read_text())
    assert report["summary"]["frames"] == 24 and report["summary"]["max_displacement"] > 0.0


def _bad_cases(tmp):
    sheet = write_sheet_stage(tmp / "sheet.usda")
    return {
        "missing file": ([str(tmp / "nope.usda")], "input file not found: "),
        "missing prim": ([str(sheet), "--mesh", "/World/Nope"], "--mesh /World/Nope: no prim at that path"),
        "not a mesh": ([str(sheet), "--mesh", "/World"], "prim /World is a Xform, not a Mesh"),
        "topology change": ([str(write_sheet_stage(tmp / "topo.usda", topology_change_at=3))],
                            "prim /World/Sheet: faceVertexIndices changes at frame 3"),
        "nan points": ([str(write_sheet_stage(tmp / "nan.usda", nan_at=3))],
                       "prim /World/Sheet, frame 3: vertex 7 is not finite (nan, nan, nan)"),
        "nothing animates": ([str(write_sheet_stage(tmp / "static.usda", animate=False))],
                             "prim /World/Sheet: its points have no time samples, it is not skinned"),
        "frames outside": ([str(sheet), "--frames", "3:9"], "outside the stage's frame range 1 to 4"),
        "bad frame spec": ([str(sheet), "--frames", "one:two"], "--frames 'one:two': not a frame spec"),
        "bad device": ([str(sheet), "--device", "tpu:3"], "--device 'tpu:3': no such device"),
        "unknown setting": ([str(sheet), "--set", "stifness=0.5"], "--set stifness=0.5: unknown solver setting; did you mean stiffness?"),
        "bad setting value": ([str(sheet), "--set", "iterations=-3"], "--set iterations=-3: must be an integer from 0 to 100000"),
        "weight length": ([str(write_sheet_stage(tmp / "w.usda", weight_values=[1.0] * 24))],
                          "prim /World/Sheet: primvars:pyramid:attract has 24 values but the mesh has 25"),
    }


@pytest.mark.parametrize("case", ["missing file", "missing prim", "not a mesh", "topology change", "nan points",
                                  "nothing animates", "frames outside", "bad frame spec", "bad device",
                                  "unknown setting", "bad setting value", "weight length"])
def test_bad_input_names_the_culprit_and_writes_nothing(tmp_path, capsys, case):
    inputs = tmp_path / "in"
    inputs.mkdir()
    argv, message = _bad_cases(inputs)[case]
    hashes = {p: file_hash(p) for p in inputs.iterdir()}
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    code = main(["deform", *argv, "-o", str(out_dir / "result.usdc"), "--report", str(out_dir / "r.json"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("pyramid-warp: error: ") and message in err and "Traceback" not in err
    assert list(out_dir.iterdir()) == []  # no output, no preview, no report, no partial file
    assert {p: file_hash(p) for p in inputs.iterdir()} == hashes


def test_unknown_flag_values_are_usage_errors(tmp_path, capsys):
    sheet = write_sheet_stage(tmp_path / "sheet.usda")
    with pytest.raises(SystemExit) as exit_info:
        main(["deform", str(sheet), "-o", str(tmp_path / "o.usdc"), "--solver", "gauss"])
    assert exit_info.value.code == 2
    assert "argument --solver: invalid choice: 'gauss'" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sheet.usda"]


def test_output_must_not_replace_the_input(tmp_path, capsys):
    sheet = write_sheet_stage(tmp_path / "sheet.usda")
    before = file_hash(sheet)
    assert main(["deform", str(sheet), "-o", str(sheet)]) == 2
    assert "is the input" in capsys.readouterr().err
    assert main(["deform", str(sheet), "-o", str(tmp_path / "out.abc")]) == 2
    assert "must end in .usd, .usdc, .usda" in capsys.readouterr().err
    assert file_hash(sheet) == before and sorted(p.name for p in tmp_path.iterdir()) == ["sheet.usda"]


def test_python_dash_m_runs_the_command(scene_dir, tmp_path):
    env = checkout_env()
    ok = subprocess.run([sys.executable, "-m", "pyramid_warp", "inspect", str(scene_dir / "rigid.usda"), "--json"],
                        capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["skins"][0]["points"] == 92
    bad = subprocess.run([sys.executable, "-m", "pyramid_warp", "deform", str(tmp_path / "missing.usd"), "-o",
                          str(tmp_path / "o.usdc")], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    assert bad.returncode == 2 and "pyramid-warp: error: input file not found" in bad.stderr
    assert "Traceback" not in bad.stderr
