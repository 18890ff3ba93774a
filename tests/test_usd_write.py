"""Writing: the delta layer's content, metadata, skeleton blocking, partial ranges, validators, atomicity."""

from __future__ import annotations

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom
from usd_test_helpers import (
    composed_world_points,
    diagonal,
    skinned_prim_paths,
    validation_errors,
    write_sheet_stage,
)

from pyramid_warp import scenes
from pyramid_warp.app.frame_loop import deform
from pyramid_warp.app.options import DeformOptions
from pyramid_warp.app.outputs import OutputPlan
from pyramid_warp.usd.reader import load_skins
from pyramid_warp.usd.stage import open_stage, read_stage_metrics, select_skin_prims
from pyramid_warp.usd.writer import DeltaLayerWriter, MeshOutput


@pytest.fixture(scope="module")
def arm_run(tmp_path_factory):
    """The arm scene deformed with the default settings over a partial range, frames 5 to 12."""
    folder = tmp_path_factory.mktemp("arm")
    scene = scenes.write_arm_scene(folder / "arm.usda")
    report = deform(DeformOptions(input=scene, output=folder / "arm_out.usdc", frames="5:12",
                                                    device="cpu", save_every=3))
    return scene, report


def test_delta_layer_holds_only_overs_with_points_extent_velocities(arm_run):
    scene, report = arm_run
    layer = Sdf.Layer.FindOrOpen(report["output"])
    specs = []
    layer.Traverse(Sdf.Path.absoluteRootPath, lambda p: specs.append(p) if p.IsPrimPath() else None)
    assert sorted(map(str, specs)) == ["/Arm", "/Arm/Body"]
    assert all(layer.GetPrimAtPath(p).specifier == Sdf.SpecifierOver for p in specs)
    body = layer.GetPrimAtPath("/Arm/Body")
    assert sorted(body.attributes.keys()) == ["extent", "points", "velocities"]
    assert list(body.relationships["skel:skeleton"].targetPathList.explicitItems) == []
    times = layer.ListTimeSamplesForPath("/Arm/Body.points")
    assert list(times) == list(map(float, range(1, 25)))  # whole stage range, solved or copied
    # The extent (reduced on the device for solved frames) is exactly USD's extent of the written
    # points at every frame.
    for t in times:
        points = layer.QueryTimeSample("/Arm/Body.points", t)
        extent = np.asarray(layer.QueryTimeSample("/Arm/Body.extent", t))
        assert np.array_equal(extent, np.asarray(UsdGeom.PointBased.ComputeExtent(points))), t


def test_velocities_are_central_differences_per_second(arm_run):
    _, report = arm_run
    layer = Sdf.Layer.FindOrOpen(report["output"])
    p = {t: np.asarray(layer.QueryTimeSample("/Arm/Body.points", t), np.float64) for t in (8.0, 9.0, 10.0, 24.0, 23.0)}
    v9 = np.asarray(layer.QueryTimeSample("/Arm/Body.velocities", 9.0))
    assert np.abs(v9 - (p[10.0] - p[8.0]) / 2.0 * 24.0).max() < 1e-3
    v24 = np.asarray(layer.QueryTimeSample("/Arm/Body.velocities", 24.0))
    assert np.abs(v24 - (p[24.0] - p[23.0]) * 24.0).max() < 1e-3
    assert np.abs(v9).max() > 1.0  # the arm moves


def test_metadata_is_copied_into_both_output_layers(arm_run):
    scene, report = arm_run
    for path in (report["output"], report["preview"]):
        stage = Usd.Stage.Open(path)
        assert UsdGeom.GetStageUpAxis(stage) == "Y" and UsdGeom.GetStageMetersPerUnit(stage) == 0.01
        assert UsdGeom.StageHasAuthoredMetersPerUnit(stage)
        assert stage.GetTimeCodesPerSecond() == 24.0
        assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (1.0, 24.0)
        assert stage.GetRootLayer().defaultPrim == "Arm"
    preview = Sdf.Layer.FindOrOpen(report["preview"])
    assert list(preview.subLayerPaths) == ["arm_out.usdc", "arm.usda"]


def test_preview_is_not_skinned_twice_and_validates(arm_run):
    scene, report = arm_run
    preview = Usd.Stage.Open(report["preview"])
    assert skinned_prim_paths(preview) == []  # UsdSkel finds no skinning target for the written mesh
    assert skinned_prim_paths(Usd.Stage.Open(str(scene))) == ["/Arm/Body"]
    assert validation_errors(preview) == []
    assert validation_errors(Usd.Stage.Open(report["output"])) == []


def test_partial_range_keeps_the_input_animation_elsewhere(arm_run):
    scene, report = arm_run
    source = Usd.Stage.Open(str(scene))
    preview = Usd.Stage.Open(report["preview"])
    assert report["frames"]["solved"] == [5.0, 12.0] and report["frames"]["written"] == [1.0, 24.0]
    for t in (1, 4, 13, 24):  # copied frames equal the input as a viewer sees it
        expected = composed_world_points(source, "/Arm/Body", t)
        shown = composed_world_points(preview, "/Arm/Body", t)
        assert np.abs(shown - expected).max() <= 1e-5 * diagonal(expected), t
    solved = composed_world_points(preview, "/Arm/Body", 12)
    assert np.abs(solved - composed_world_points(source, "/Arm/Body", 12)).max() > 1e-3  # really deformed


def test_stale_normals_are_blocked(tmp_path):
    path = write_sheet_stage(tmp_path / "sheet.usda")
    stage = Usd.Stage.Open(str(path))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Sheet"))
    mesh.CreateNormalsAttr().Set([(0.0, 1.0, 0.0)] * 25, 1.0)
    stage.GetRootLayer().Save()
    source = open_stage(path)
    (skin,) = load_skins(source, select_skin_prims(source), "cpu", 1)
    output = MeshOutput.for_skin(skin)
    assert [name for name, _ in output.stale_attributes] == ["normals"] and not output.skinned
    plan = OutputPlan()
    out_path, preview_path = plan.add("-o", tmp_path / "out.usdc"), plan.add("--preview", tmp_path / "out.preview.usda")
    writer = DeltaLayerWriter(out_path, path, source.GetRootLayer(), read_stage_metrics(source), [output], plan,
                              preview_path=preview_path)
    with plan, writer:
        for t in (1.0, 2.0):
            writer.write(skin.path, t, skin.input_local_points(t))
            writer.end_frame(t)
        writer.finish()
        plan.commit()
    composed = Usd.Stage.Open(str(preview_path))
    normals = UsdGeom.Mesh(composed.GetPrimAtPath("/World/Sheet")).GetNormalsAttr()
    assert normals.Get(1.0) is None and not normals.HasValue()


def test_writer_is_atomic_and_abort_leaves_nothing(tmp_path):
    path = write_sheet_stage(tmp_path / "sheet.usda", frames=6)
    source = open_stage(path)
    (skin,) = load_skins(source, select_skin_prims(source), "cpu", 1)
    target = tmp_path / "out.usdc"
    plan = OutputPlan()
    plan.add("-o", target)
    with pytest.raises(RuntimeError, match="stop"):
        with plan, DeltaLayerWriter(target, path, source.GetRootLayer(), read_stage_metrics(source),
                                    [MeshOutput.for_skin(skin)], plan, save_every=2) as writer:
            for t in (1.0, 2.0, 3.0):
                writer.write(skin.path, t, skin.input_local_points(t))
                writer.end_frame(t)
            partial = [p.name for p in tmp_path.iterdir() if p.name.startswith(".out.")]
            assert len(partial) == 1 and partial[0].endswith(".partial.usdc")  # saved periodically, hidden
            assert not target.exists()
            raise RuntimeError("stop")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sheet.usda"]


@pytest.mark.parametrize("values", [
    np.random.default_rng(1).normal(scale=1e3, size=(1000, 3)),  # float64: converted
    np.random.default_rng(2).normal(size=(50, 6)).astype(np.float32)[:, ::2],  # a strided view
    np.zeros((0, 3), dtype=np.float32),
    np.array([[np.nan, np.inf, -0.0]], dtype=np.float32),
])
def test_vec3f_arrays_hold_what_from_numpy_holds_and_own_it(values):
    """The writer's one-copy Vt array equals FromNumpy's bit for bit and owns its storage: changing
    the source afterwards, or filling another array, leaves it as it was."""
    from pxr import Vt

    from pyramid_warp.usd.vt import vec3f_array

    source = np.array(values)
    expected = np.asarray(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(source, dtype=np.float32)))
    array = vec3f_array(source)
    assert isinstance(array, Vt.Vec3fArray) and len(array) == len(source)
    np.testing.assert_array_equal(np.asarray(array).view(np.uint32), expected.view(np.uint32))
    source += 1.0
    vec3f_array(source)
    np.testing.assert_array_equal(np.asarray(array).view(np.uint32), expected.view(np.uint32))


@pytest.mark.parametrize("authoring", ["inline", "process"])
def test_velocities_off_writes_the_same_points_and_no_velocities(arm_run, tmp_path, authoring):
    scene, report = arm_run
    off = deform(DeformOptions(input=scene, output=tmp_path / "arm_off.usdc", frames="5:12", device="cpu",
                               save_every=3, settings={"write_velocities": "false"}, authoring=authoring))
    with_velocities, without = Sdf.Layer.FindOrOpen(report["output"]), Sdf.Layer.FindOrOpen(off["output"])
    assert sorted(without.GetPrimAtPath("/Arm/Body").attributes.keys()) == ["extent", "points"]
    times = with_velocities.ListTimeSamplesForPath("/Arm/Body.points")
    assert list(without.ListTimeSamplesForPath("/Arm/Body.points")) == list(times)
    for t in times:
        assert np.array_equal(np.asarray(without.QueryTimeSample("/Arm/Body.points", t)),
                              np.asarray(with_velocities.QueryTimeSample("/Arm/Body.points", t))), t


def test_velocities_off_on_the_prim_blocks_the_inputs_own(tmp_path):
    from pxr import Vt

    path = write_sheet_stage(tmp_path / "sheet.usda")
    stage = Usd.Stage.Open(str(path))
    prim = stage.GetPrimAtPath("/World/Sheet")
    UsdGeom.Mesh(prim).CreateVelocitiesAttr().Set(Vt.Vec3fArray.FromNumpy(np.ones((25, 3), np.float32)))
    prim.CreateAttribute("pyramid:writeVelocities", Sdf.ValueTypeNames.Bool, custom=True).Set(False)
    stage.Save()
    report = deform(DeformOptions(input=path, output=tmp_path / "out.usdc", device="cpu"))
    layer = Sdf.Layer.FindOrOpen(report["output"])
    spec = layer.GetAttributeAtPath("/World/Sheet.velocities")
    assert spec is not None and spec.default == Sdf.ValueBlock() and not layer.ListTimeSamplesForPath(spec.path)
    preview = Usd.Stage.Open(report["preview"])
    assert not preview.GetPrimAtPath("/World/Sheet").GetAttribute("velocities").HasValue()  # the input's velocities no longer describe the deformed points


def test_the_space_estimate_without_velocities_is_a_little_under_the_delta(tmp_path):
    from pyramid_warp.cli import main
    from pyramid_warp.usd.writer import estimated_delta_bytes

    shot = scenes.write_arm_scene(tmp_path / "arm.usda", frames=60)  # 156 points, a bending elbow
    assert main(["deform", str(shot), "-o", str(tmp_path / "take.usdc"), "--iterations", "0", "--no-preview",
                 "--quiet", "--device", "cpu", "--set", "write_velocities=false"]) == 0
    size = (tmp_path / "take.usdc").stat().st_size
    assert 0.95 * size <= estimated_delta_bytes([156], 60, [False]) <= size
    assert estimated_delta_bytes([156], 60, [False]) < 0.6 * estimated_delta_bytes([156], 60)
