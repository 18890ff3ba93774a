"""Reading: metrics, frame grid, selection, skinning against UsdSkel, painted maps, settings, rest pose."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest
from pxr import Gf, Sdf, UsdGeom, UsdSkel, Vt
from usd_test_helpers import (
    asset,
    composed_world_points,
    diagonal,
    skinned_prim_paths,
    write_sheet_stage,
)

from pyramid_warp import SolverConfig, scenes
from pyramid_warp.errors import InputError
from pyramid_warp.settings import load_config_file, skin_config
from pyramid_warp.usd import schema
from pyramid_warp.usd.reader import (
    SkinSource,
    SolveFrame,
    load_skins,
    world_to_local,
)
from pyramid_warp.usd.schema import (
    REST_POINTS_ATTR,
    read_painted_weights,
    read_prim_settings,
)
from pyramid_warp.usd.stage import (
    find_skel_bindings,
    make_frame_grid,
    open_stage,
    output_times,
    read_stage_metrics,
    select_collider_prims,
    select_skin_prims,
    snap_time,
)


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("scenes")
    scenes.write_all(folder)
    return folder


def test_stage_metrics_come_from_the_root_layer(scene_dir, tmp_path):
    metrics = read_stage_metrics(open_stage(scene_dir / "arm.usda"))
    assert (metrics.up_axis, metrics.meters_per_unit, metrics.time_codes_per_second) == ("Y", 0.01, 24.0)
    assert (metrics.start, metrics.end, metrics.has_authored_range) == (1.0, 24.0, True)
    assert metrics.warnings == ()
    # A root layer that only sublayers the scene authors no metrics of its own: USD falls back.
    wrapper = Sdf.Layer.CreateNew(str(tmp_path / "wrapper.usda"))
    wrapper.subLayerPaths.append(str(scene_dir / "arm.usda"))
    wrapper.Save()
    fallback = read_stage_metrics(open_stage(tmp_path / "wrapper.usda"))
    assert fallback.meters_per_unit == 0.01 and fallback.has_authored_range is False
    assert len(fallback.warnings) == 2


def test_frame_grid_expands_frame_specs_inclusively():
    assert make_frame_grid(None, 1, 48).times.tolist() == list(map(float, range(1, 49)))
    half = make_frame_grid("1:48x0.5", 1, 48)
    assert len(half) == 95 and half.stride == 0.5 and half.times[1] == 1.5
    assert make_frame_grid("12", 1, 48).times.tolist() == [12.0]
    # Float accumulation (1 + 3 * 0.3) is snapped to a clean time.
    assert make_frame_grid("1:2x0.3", 1, 48).times[-1] == 1.9
    # Exporter noise on the stage end (Elephant: 3023.99999999994) still admits the last frame.
    assert make_frame_grid(None, 0, snap_time(3023.99999999994)).times[-1] == 3024.0


@pytest.mark.parametrize("spec, message", [
    ("0:10", "outside the stage's frame range 1 to 48"),
    ("40:60", "outside the stage's frame range 1 to 48"),
    ("abc", "not a frame spec"),
    ("10:1x-3", "stride must be positive"),
])
def test_frame_grid_rejects_bad_specs(spec, message):
    with pytest.raises(InputError, match=message):
        make_frame_grid(spec, 1, 48)


def test_output_times_copy_the_input_outside_a_partial_range():
    grid = make_frame_grid("3:4x0.5", 1, 6)
    times, solved = output_times(grid, 1, 6)
    assert times.tolist() == [1, 2, 3, 3.5, 4, 5, 6]
    assert solved.tolist() == [False, False, True, True, True, False, False]


@pytest.mark.parametrize("name, frames", [
    ("CesiumMan.usdz", [1, 7.5, 20, 48]),
    ("RiggedFigure.usdz", [0, 7, 13, 30]),  # two animation samples only: evaluate between them
    ("RiggedSimple.usdz", [1, 25, 50]),
    ("SoC-ElephantWithMonochord.usdc", [1, 600.5, 1500]),  # joint mapper, 60 time codes/s, cm
])
def test_skinning_agrees_with_usdskel(name, frames):
    stage = open_stage(asset(name))
    bindings = find_skel_bindings(stage)
    assert sorted(str(p) for p in bindings) == skinned_prim_paths(stage)
    for path, binding in bindings.items():
        skin = SkinSource(stage.GetPrimAtPath(path), binding, "cpu", frames[0])
        assert skin.kind == "skel"
        for t in frames:
            reference = composed_world_points(stage, str(path), t)
            ours = skin.world_points(t).numpy()
            assert np.abs(ours - reference).max() <= 1e-5 * diagonal(reference), (path, t)


def test_generated_arm_is_skinned_like_usdskel(scene_dir):
    stage = open_stage(scene_dir / "arm.usda")
    (skin,) = load_skins(stage, select_skin_prims(stage), "cpu", 1)
    for t in (1, 12.5, 24):
        reference = composed_world_points(stage, "/Arm/Body", t)
        assert np.abs(skin.world_points(t).numpy() - reference).max() <= 1e-5 * diagonal(reference)
    bent = composed_world_points(stage, "/Arm/Body", 24)
    assert bent[:, 1].max() > 10.0  # the forearm really swings up


def test_time_sampled_points_go_to_world_space_through_parents(tmp_path):
    matrix = np.array(Gf.Matrix4d().SetRotate(Gf.Rotation(Gf.Vec3d(0, 0, 1), 30.0)).SetTranslateOnly(Gf.Vec3d(5, -2, 1)))
    path = write_sheet_stage(tmp_path / "sheet.usda", parent_matrix=matrix)
    stage = open_stage(path)
    (skin,) = load_skins(stage, select_skin_prims(stage), "cpu", 1)
    assert skin.kind == "points"
    local = np.asarray(UsdGeom.Mesh(stage.GetPrimAtPath("/World/Sheet")).GetPointsAttr().Get(3), np.float64)
    expected = local @ matrix[:3, :3] + matrix[3, :3]
    assert np.abs(skin.world_points(3).numpy() - expected).max() < 1e-5
    round_trip = world_to_local(expected, skin.local_to_world(3))
    assert np.abs(round_trip - local).max() < 1e-5


def test_static_points_under_an_animated_parent_are_an_xform_input(tmp_path):
    stage = open_stage(write_sheet_stage(tmp_path / "s.usda", animate=False))
    stage.SetEditTarget(stage.GetSessionLayer())
    op = UsdGeom.Xformable(stage.GetPrimAtPath("/World")).AddTranslateOp()
    op.Set(Gf.Vec3d(0, 0, 0), 1)
    op.Set(Gf.Vec3d(3, 0, 0), 4)
    (skin,) = load_skins(stage, select_skin_prims(stage), "cpu", 1)
    assert skin.kind == "xform"
    assert np.allclose(skin.world_points(4).numpy() - skin.world_points(1).numpy(), [3.0, 0.0, 0.0])


def test_selection_by_role_by_path_and_errors(scene_dir):
    stage = open_stage(scene_dir / "belly.usda")
    assert [str(p.GetPath()) for p in select_skin_prims(stage)] == ["/Belly/Skin"]
    assert [str(p.GetPath()) for p in select_collider_prims(stage)] == ["/Belly/Pusher"]
    assert [str(p.GetPath()) for p in select_skin_prims(stage, ["/Belly/Skin"])] == ["/Belly/Skin"]
    with pytest.raises(InputError, match="--mesh /Belly/Nope: no prim at that path"):
        select_skin_prims(stage, ["/Belly/Nope"])
    with pytest.raises(InputError, match="prim /Belly/Pusher is a Sphere, not a Mesh"):
        select_skin_prims(stage, ["/Belly/Pusher"])
    with pytest.raises(InputError, match="not an absolute prim path"):
        select_skin_prims(stage, ["Belly/Skin"])
    unlabelled = open_stage(write_sheet_stage(scene_dir / "unlabelled.usda", role=False))
    assert [str(p.GetPath()) for p in select_skin_prims(unlabelled)] == ["/World/Sheet"]  # it deforms: chosen
    static = open_stage(write_sheet_stage(scene_dir / "static.usda", role=False, animate=False))
    with pytest.raises(InputError, match=r"no mesh selected.*\n  /World/Sheet"):
        select_skin_prims(static)


def test_meshes_inside_instances_are_refused(tmp_path):
    stage = open_stage(write_sheet_stage(tmp_path / "s.usda"))
    stage.SetEditTarget(stage.GetSessionLayer())
    instance = stage.DefinePrim("/Copy")
    instance.GetReferences().AddInternalReference("/World")
    instance.SetInstanceable(True)
    assert stage.GetPrimAtPath("/Copy/Sheet").IsInstanceProxy()
    with pytest.raises(InputError, match="prim /Copy/Sheet is inside an instance"):
        select_skin_prims(stage, ["/Copy/Sheet"])


def test_painted_weights_vertex_constant_and_errors(tmp_path):
    stage = open_stage(write_sheet_stage(tmp_path / "s.usda", weight_values=np.linspace(0, 1, 25)))
    prim = stage.GetPrimAtPath("/World/Sheet")
    primvars = UsdGeom.PrimvarsAPI(prim)
    primvars.CreatePrimvar("pyramid:mass", Sdf.ValueTypeNames.Float, UsdGeom.Tokens.constant).Set(2.5)
    pinned = np.zeros(25, np.int32)
    pinned[[0, 4]] = 1
    primvars.CreatePrimvar("pyramid:pinned", Sdf.ValueTypeNames.IntArray, UsdGeom.Tokens.vertex).Set(
        Vt.IntArray.FromNumpy(pinned))
    weights = read_painted_weights(prim, 25, 1)
    assert sorted(weights) == ["attract", "mass", "pinned"]
    assert np.allclose(weights["attract"], np.linspace(0, 1, 25))
    assert weights["mass"].tolist() == [2.5] * 25
    assert weights["pinned"].dtype == bool and np.flatnonzero(weights["pinned"]).tolist() == [0, 4]

    primvars.GetPrimvar("pyramid:attract").Set(Vt.FloatArray([1.0] * 24))
    with pytest.raises(InputError, match=r"prim /World/Sheet: primvars:pyramid:attract has 24 values but the mesh has 25"):
        read_painted_weights(prim, 25, 1)
    primvars.GetPrimvar("pyramid:attract").Set(Vt.FloatArray([1.0] * 12 + [-0.5] + [1.0] * 12))
    with pytest.raises(InputError, match="vertex 12 has -0.5"):
        read_painted_weights(prim, 25, 1)
    primvars.GetPrimvar("pyramid:attract").SetInterpolation(UsdGeom.Tokens.faceVarying)
    with pytest.raises(InputError, match="faceVarying interpolation"):
        read_painted_weights(prim, 25, 1)


def test_settings_precedence(tmp_path):
    stage = open_stage(write_sheet_stage(tmp_path / "s.usda"))
    prim = stage.GetPrimAtPath("/World/Sheet")
    prim.CreateAttribute("pyramid:iterations", Sdf.ValueTypeNames.Int, custom=True).Set(7)
    prim.CreateAttribute("pyramid:solver", Sdf.ValueTypeNames.Token, custom=True).Set("jacobi")
    prim.CreateAttribute("pyramid:attractWeight", Sdf.ValueTypeNames.Double, custom=True).Set(0.3)
    prim.CreateAttribute("pyramid:tolerance", Sdf.ValueTypeNames.Float, custom=True).Set(1e-4)
    settings = read_prim_settings(prim)
    assert settings == {"iterations": 7, "solver": "jacobi", "attract_weight": 0.3, "tolerance": pytest.approx(1e-4)}
    toml = tmp_path / "c.toml"
    toml.write_text('iterations = 9\nattract_weight = 0.4\n[mesh."/World/Sheet"]\nattract_weight = 0.5\n'
                    'check_interval = 4\n')
    file_settings, tables = load_config_file(toml)
    config = skin_config(settings, file_settings, tables["/World/Sheet"], {"check_interval": 2}, "/World/Sheet", toml)
    assert (config.iterations, config.solver, config.attract_weight, config.check_interval) == (9, "jacobi", 0.5, 2)
    assert config.tolerance == pytest.approx(1e-4)

    prim.CreateAttribute("pyramid:iterationz", Sdf.ValueTypeNames.Int, custom=True).Set(3)
    with pytest.raises(ValueError, match=r"prim /World/Sheet: pyramid:iterationz is not a pyramid_warp setting"):
        skin_config(read_prim_settings(prim), {}, {}, {}, "/World/Sheet", None)
    toml.write_text("solver = 'newton'\n")
    with pytest.raises(InputError, match=rf"--config {re.escape(str(toml))}: solver = 'newton': must be one of"):
        skin_config({}, load_config_file(toml)[0], {}, {}, "/World/Sheet", toml)
    toml.write_text("solver = \n")
    with pytest.raises(InputError, match="not valid TOML"):
        load_config_file(toml)


def test_rest_pose_sources(scene_dir):
    stage = open_stage(scene_dir / "arm.usda")
    (skin,) = load_skins(stage, select_skin_prims(stage), "cpu", 1)
    # UsdSkel bind pose: the unskinned points (geomBindTransform is identity, the skeleton sits at
    # the origin), i.e. the straight tube, while frame 1 is already slightly bent.
    rest, source = skin.rest_points(None, 1.0)
    assert source == "UsdSkel bind pose"
    straight = np.asarray(UsdGeom.Mesh(skin.prim).GetPointsAttr().Get(), np.float64)
    assert np.abs(rest - straight).max() < 1e-6
    at_frame, source = skin.rest_points(12, 1.0)
    assert source.startswith("frame 12") and np.abs(at_frame - composed_world_points(stage, "/Arm/Body", 12)).max() < 1e-4

    stage.SetEditTarget(stage.GetSessionLayer())  # keep the shared scene file's layer clean
    skin.prim.CreateAttribute(REST_POINTS_ATTR, Sdf.ValueTypeNames.Point3fArray, custom=True).Set(
        Vt.Vec3fArray.FromNumpy((2.0 * straight).astype(np.float32)))
    authored, source = skin.rest_points(None, 1.0)
    assert source == REST_POINTS_ATTR and np.abs(authored - 2.0 * straight).max() < 1e-5
    # Explicit --rest-frame beats the attribute.
    assert skin.rest_points(12, 1.0)[1].startswith("frame 12")


@pytest.mark.parametrize("fault, message", [
    ({"nan_at": 3}, r"prim /World/Sheet, frame 3: vertex 7 is not finite"),
    ({"topology_change_at": 3}, r"prim /World/Sheet: faceVertexIndices changes at frame 3"),
    ({"animate": False}, r"prim /World/Sheet: its points have no time samples, it is not skinned"),
])
def test_bad_skins_name_prim_and_frame(tmp_path, fault, message):
    stage = open_stage(write_sheet_stage(tmp_path / "bad.usda", **fault))
    with pytest.raises(InputError, match=message):
        (skin,) = load_skins(stage, select_skin_prims(stage), "cpu", 1)
        for t in range(1, 5):
            skin.world_points(t)


def test_skel_bindings_respect_a_blocked_skeleton(scene_dir):
    stage = open_stage(scene_dir / "arm.usda")
    assert list(find_skel_bindings(stage)) == [Sdf.Path("/Arm/Body")]
    stage.SetEditTarget(stage.GetSessionLayer())  # keep the shared scene file's layer clean
    UsdSkel.BindingAPI(stage.GetPrimAtPath("/Arm/Body")).GetSkeletonRel().SetTargets([])
    assert find_skel_bindings(stage) == {}


def test_committed_scenes_match_their_generator(scene_dir):
    committed = Path(__file__).resolve().parents[1] / "scenes"
    for _, name in scenes.SCENES.values():
        assert (committed / name).read_bytes() == (scene_dir / name).read_bytes(), name


def _author_every_setting(prim) -> None:
    """Every setting of the schema table on ``prim`` under its USD spelling, at its default value."""
    defaults = SolverConfig()
    for name in schema.SETTING_ATTRIBUTES:
        value = getattr(defaults, name.python)
        value_type = {bool: Sdf.ValueTypeNames.Bool, int: Sdf.ValueTypeNames.Int, float: Sdf.ValueTypeNames.Double,
                      str: Sdf.ValueTypeNames.String}[type(value)]
        prim.CreateAttribute(name.usd, value_type, custom=True).Set(value)


def test_the_schema_table_names_every_setting_and_the_reader_accepts_every_name(tmp_path):
    # (docs/usd_schema.md is generated from the same table: tests/test_docs.py)
    assert [n.python for n in schema.SETTING_ATTRIBUTES] == list(SolverConfig.field_names())
    # Every setting name in the table is read back from a prim under its USD spelling.
    stage = open_stage(write_sheet_stage(tmp_path / "s.usda"))
    prim = stage.GetPrimAtPath("/World/Sheet")
    _author_every_setting(prim)
    assert read_prim_settings(prim) == dataclasses.asdict(SolverConfig())
    prim.CreateAttribute("pyramid:attract_weight", Sdf.ValueTypeNames.Double, custom=True).Set(0.2)
    with pytest.raises(InputError, match="pyramid:attract_weight is not a pyramid_warp setting; did you mean "
                                         "pyramid:attractWeight"):
        read_prim_settings(prim)


def test_inspect_prints_every_schema_name_authored_on_a_skin(tmp_path, capsys):
    """What inspect lists for a skin is the schema table: every setting and painted map authored on
    the prim comes back, in the prim's spelling in the text and the Python/TOML names in --json."""
    import json

    from pyramid_warp.cli import main

    path = write_sheet_stage(tmp_path / "s.usda")
    stage = open_stage(path)
    prim = stage.GetPrimAtPath("/World/Sheet")
    _author_every_setting(prim)
    primvars = UsdGeom.PrimvarsAPI(prim)
    for painted in schema.PAINTED_MAPS:
        value_type = Sdf.ValueTypeNames.IntArray if painted.name == "pinned" else Sdf.ValueTypeNames.FloatArray
        primvars.CreatePrimvar(f"pyramid:{painted.name}", value_type, UsdGeom.Tokens.constant).Set(
            [0] if painted.name == "pinned" else [1.0])
    stage.GetRootLayer().Save()
    main(["inspect", str(path), "--json"])
    skin = json.loads(capsys.readouterr().out)["skins"][0]
    assert sorted(skin["settings"]) == sorted(n.python for n in schema.SETTING_ATTRIBUTES)
    assert sorted(skin["painted"]) == sorted(m.keyword for m in schema.PAINTED_MAPS)
    main(["inspect", str(path)])
    lines = capsys.readouterr().out.splitlines()
    settings_line = next(line for line in lines if line.startswith("    settings on the prim: "))
    maps_line = next(line for line in lines if line.startswith("    painted maps: "))
    assert sorted(item.split(" = ")[0] for item in settings_line.split(": ", 1)[1].split(", ")) == \
        sorted(n.usd for n in schema.SETTING_ATTRIBUTES)
    assert sorted(maps_line.split(": ", 1)[1].split(", ")) == sorted(m.usd for m in schema.PAINTED_MAPS)


def test_collision_substeps_reach_the_pipeline_from_every_interface(tmp_path):
    from pyramid_warp.app.job import SkinJob

    stage = open_stage(write_sheet_stage(tmp_path / "s.usda"))
    prim = stage.GetPrimAtPath("/World/Sheet")
    prim.CreateAttribute("pyramid:collisionSubsteps", Sdf.ValueTypeNames.Int, custom=True).Set(3)
    ball = UsdGeom.Sphere.Define(stage, "/World/Ball")
    ball.CreateRadiusAttr(0.2)
    toml = tmp_path / "c.toml"
    skin = load_skins(stage, select_skin_prims(stage, ["/World/Sheet"]), "cpu", 1.0)[0]
    rest, source = skin.rest_points(None, 1.0)
    for file_text, cli, expected in (("", {}, 3), ("collision_substeps = 5\n", {}, 5),
                                     ("collision_substeps = 5\n", {"collision_substeps": "7"}, 7)):
        toml.write_text(file_text)
        file_settings, _ = load_config_file(toml)
        config = skin_config(read_prim_settings(prim), file_settings, {}, cli, "/World/Sheet", toml)
        job = SkinJob(skin, config, rest, source, {}, "cpu", 1.0 / 24.0)
        job.attach_colliders(stage, ["/World/Ball"], "cpu")
        assert job.collisions.substeps == expected


def test_dual_quaternion_skinning_is_usdskels_own(tmp_path):
    """A mesh asking for dual-quaternion skinning is skinned by UsdSkel in place, into an array the
    reader fills with one copy: its world points are UsdSkel's, frame by frame, and the animation
    really moved them (the linear kernel would differ at the bent elbow)."""
    from pxr import Usd

    path = scenes.write_arm_scene(tmp_path / "arm.usda", frames=8)
    stage = Usd.Stage.Open(str(path))
    UsdSkel.BindingAPI(stage.GetPrimAtPath("/Arm/Body")).CreateSkinningMethodAttr().Set(UsdSkel.Tokens.dualQuaternion)
    stage.Save()
    stage = Usd.Stage.Open(str(path))
    (skin,) = load_skins(stage, [stage.GetPrimAtPath("/Arm/Body")], "cpu", reference_time=1.0)
    rest = composed_world_points(stage, "/Arm/Body", 1.0)
    for t in (1.0, 4.0, 8.0):
        expected = composed_world_points(stage, "/Arm/Body", t)
        got = skin.world_points(t, SolveFrame.world()).numpy()
        np.testing.assert_allclose(got, expected, atol=1e-5 * diagonal(expected))
    assert np.abs(expected - rest).max() > 0.1 * diagonal(rest)
