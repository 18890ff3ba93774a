"""USD as productions write it (issue 12): skinned colliders, instance prototypes, variants,
sub-frame samples, far from the origin, a continuous rollback fallback (with colliders too), and
the smaller cases (ancestor-only animation, extentsHint, float3[] normals, symlinked output folders, point counts
changing over time, held points).  Every stage is built in pxr; references come from USD itself."""

from __future__ import annotations

import dataclasses

from devices import ON_EVERY_DEVICE
import numpy as np
import pytest
import usd_production_scenes as scenes12
import warp as wp
from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel, UsdUtils, Vt
from usd_test_helpers import (
    composed_world_points,
    diagonal,
    validation_errors,
    write_sheet_stage,
)

from pyramid_warp import scenes
from pyramid_warp.app import job as job_module
from pyramid_warp.app.frame_loop import deform
from pyramid_warp.app.options import DeformOptions
from pyramid_warp.app.inspect import format_inspect, inspect
from pyramid_warp.app.outputs import OutputPlan
from pyramid_warp.app.report import report_warning_lines
from pyramid_warp.cli import main
from pyramid_warp.collision import DEFAULT_THICKNESS_FRACTION
from pyramid_warp.errors import InputError
from pyramid_warp.settings import SolverConfig
from pyramid_warp.usd.colliders import read_colliders
from pyramid_warp.usd.composition import delta_spec_path
from pyramid_warp.usd.reader import load_skins
from pyramid_warp.usd.stage import (
    make_frame_grid,
    open_stage,
    output_times,
    read_stage_metrics,
    select_collider_prims,
    select_skin_prims,
)
from pyramid_warp.usd.writer import DeltaLayerWriter, MeshOutput, check_overrides_win


def run(scene, out, device="cpu", **kwargs):
    return deform(DeformOptions(input=scene, output=out, device=device, **kwargs))



def assert_outputs_validate(report):
    assert validation_errors(Usd.Stage.Open(report["output"])) == []
    assert validation_errors(Usd.Stage.Open(report["preview"])) == []


def local_points(stage, path, t):
    return np.asarray(UsdGeom.Mesh(stage.GetPrimAtPath(path)).GetPointsAttr().Get(t), np.float64)


def assert_float32_round_off(written, expected, ulps=2):
    """Equal up to ``ulps`` units in the last place of float32 at the points' magnitude."""
    tolerance = ulps * float(np.spacing(np.float32(np.abs(expected).max())))
    assert np.abs(np.asarray(written) - np.asarray(expected)).max() <= tolerance


# ------------------------------------------------------------------------------------------------
# 1. Skinned colliders


def test_skinned_collider_is_read_skinned_through_the_skeleton_transform(tmp_path):
    stage = Usd.Stage.Open(str(scenes12.write_skinned_collider_scene(tmp_path / "hand.usda")))
    (hand,) = read_colliders(stage, ["/World/Rig/Hand"], reference_time=1.0)
    for t in (1.0, 3.5, 6.0):
        expected = composed_world_points(stage, "/World/Rig/Hand", t)  # UsdSkel's own skinning
        assert np.abs(hand.points_at(t) - expected).max() <= 1e-6
    assert hand.points_at(6.0)[:, 1].min() == pytest.approx(-0.7, abs=1e-6)  # not the bind pose (4.5)
    info = inspect(stage.GetRootLayer().realPath)
    (row,) = info["colliders"]
    assert row["skinned"] and row["animated"]
    assert "skinned (UsdSkel), animated" in format_inspect(info)


def _box_signed_distance(points, corners):
    """Exact signed distance to the axis-aligned box spanned by ``corners`` (negative inside)."""
    lower, upper = corners.min(axis=0), corners.max(axis=0)
    outside = np.linalg.norm(np.maximum(np.maximum(lower - points, points - upper), 0.0), axis=1)
    inside = np.minimum(points - lower, upper - points).min(axis=1)
    return np.where(inside > 0.0, -inside, outside)


@ON_EVERY_DEVICE
def test_skinned_collider_pushes_the_skin_and_the_report_agrees(tmp_path, device):
    scene = scenes12.write_skinned_collider_scene(tmp_path / "hand.usda")
    report = run(scene, tmp_path / "out.usdc", device)
    source, preview = Usd.Stage.Open(str(scene)), Usd.Stage.Open(report["preview"])
    thickness = DEFAULT_THICKNESS_FRACTION * diagonal(composed_world_points(source, "/World/Rig/Hand", 1.0))
    deepest_input = 0.0
    for row in report["per_frame"]:
        t = row["time"]
        hand = composed_world_points(source, "/World/Rig/Hand", t)  # UsdSkel's skinning: a moved box
        assert np.allclose(np.sort(np.unique(hand[:, 0])), [-0.5, 0.5])
        skin_in = composed_world_points(source, "/World/Sheet", t)
        skin_out = composed_world_points(preview, "/World/Sheet", t)
        deepest_input = max(deepest_input, float(-_box_signed_distance(skin_in, hand).min()))
        distance = _box_signed_distance(skin_out, hand)
        assert distance.min() >= 0.0, t  # no vertex inside the skinned hand
        measured = max(0.0, float((thickness - distance).max()))  # intrusion into the contact offset
        reported = row["meshes"]["/World/Sheet"]["collisions"]["max_penetration"]
        assert reported == pytest.approx(measured, abs=1e-5 * diagonal(skin_in)), t
    assert deepest_input > 0.25  # the input skin really goes deep into the hand
    assert sum(r["meshes"]["/World/Sheet"]["collisions"]["pass1_resolved"] for r in report["per_frame"]) > 0
    assert_outputs_validate(report)


# ------------------------------------------------------------------------------------------------
# 2. Instances and prototypes


def test_prototype_paths_are_refused_and_role_search_sees_into_instances(tmp_path):
    scene = scenes12.write_instanced_scene(tmp_path / "instanced.usda")
    stage = open_stage(scene)
    prototype = str(stage.GetPrototypes()[0].GetPath())
    with pytest.raises(InputError, match=rf"prim {prototype}/Sheet is inside the instance prototype {prototype}"):
        select_skin_prims(stage, [f"{prototype}/Sheet"])
    with pytest.raises(InputError, match="instance prototype"):
        select_collider_prims(stage, [f"{prototype}/Sheet"])
    with pytest.raises(InputError) as error:
        select_skin_prims(stage)
    message = str(error.value)
    assert "the stage has no Mesh prim" not in message
    assert "/World/A/Sheet" in message and "/World/B/Sheet" in message and "instanceable = false" in message
    out = tmp_path / "out.usdc"
    assert main(["deform", str(scene), "-o", str(out), "--mesh", f"{prototype}/Sheet", "--quiet", "--device", "cpu"]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["instanced.usda"]


# ------------------------------------------------------------------------------------------------
# 3. Variants


def test_overs_live_inside_the_selected_variant_and_switching_shows_the_other_variant(tmp_path):
    scene = scenes12.write_variant_scene(tmp_path / "lod.usda")
    report = run(scene, tmp_path / "out.usdc")
    delta = Sdf.Layer.FindOrOpen(report["output"])
    assert delta.GetPrimAtPath("/Char{lod=high}Body") is not None
    assert delta.GetPrimAtPath("/Char/Body") is None  # nothing outside the variant
    assert not any("look" in str(p) for p in delta.GetPrimAtPath("/Char").variantSets.keys())
    source = Usd.Stage.Open(str(scene))
    preview = Usd.Stage.Open(report["preview"])
    high_in = composed_world_points(source, "/Char/Body", 3)
    high_out = composed_world_points(preview, "/Char/Body", 3)
    assert high_out.shape == (110, 3) and np.abs(high_out - high_in).max() > 1e-4  # deformed
    assert_outputs_validate(report)
    # An unrelated variant set may switch without losing the deformation.
    preview.GetPrimAtPath("/Char").GetVariantSet("look").SetVariantSelection("fancy")
    assert np.array_equal(composed_world_points(preview, "/Char/Body", 3), high_out)
    # Switching lod on the preview shows the low mesh as the input has it.
    for stage in (source, preview):
        stage.GetPrimAtPath("/Char").GetVariantSet("lod").SetVariantSelection("low")
    for t in (1, 2.5, 4):
        low_out = composed_world_points(preview, "/Char/Body", t)
        assert low_out.shape == (42, 3)
        assert np.array_equal(low_out, composed_world_points(source, "/Char/Body", t))
    assert validation_errors(preview) == []


def test_overs_follow_the_variant_the_points_come_from(tmp_path):
    """A local opinion on the points outside the variant is what the input shows for every lod:
    the delta overrides it there (and stays out of the variant), like the input does."""
    scene = scenes12.write_variant_scene(tmp_path / "lod.usda")
    stage = Usd.Stage.Open(str(scene))
    points = stage.GetPrimAtPath("/Char/Body").GetAttribute("points")
    for t, value in [(t, points.Get(t)) for t in (1, 4)]:
        points.Set(value, t)
    stage.Save()
    source = open_stage(scene)
    assert str(delta_spec_path(select_skin_prims(source)[0])) == "/Char/Body"
    report = run(scene, tmp_path / "out.usdc")
    assert Sdf.Layer.FindOrOpen(report["output"]).GetPrimAtPath("/Char/Body") is not None


def test_a_referenced_asset_selects_its_variant_in_the_shot(tmp_path):
    asset = scenes12.write_variant_scene(tmp_path / "lod.usda")
    shot = Usd.Stage.CreateNew(str(tmp_path / "shot.usda"))
    for key, value in (("startTimeCode", 1.0), ("endTimeCode", 4.0), ("upAxis", "Y"), ("metersPerUnit", 0.01)):
        shot.GetRootLayer().pseudoRoot.SetInfo(key, value)
    hero = shot.DefinePrim("/Shot/Hero")
    hero.GetReferences().AddReference("lod.usda")
    hero.GetVariantSets().GetVariantSet("lod").SetVariantSelection("low")
    shot.Save()
    report = run(tmp_path / "shot.usda", tmp_path / "out.usdc", meshes=("/Shot/Hero/Body",))
    delta = Sdf.Layer.FindOrOpen(report["output"])
    assert delta.GetPrimAtPath("/Shot/Hero{lod=low}Body") is not None
    preview = Usd.Stage.Open(report["preview"])
    assert composed_world_points(preview, "/Shot/Hero/Body", 2).shape == (42, 3)
    preview.GetPrimAtPath("/Shot/Hero").GetVariantSet("lod").SetVariantSelection("high")
    source = Usd.Stage.Open(str(asset))
    assert np.array_equal(composed_world_points(preview, "/Shot/Hero/Body", 2), composed_world_points(source, "/Char/Body", 2))
    assert_outputs_validate(report)


def test_overs_that_would_not_show_are_refused(tmp_path):
    scene = scenes12.write_variant_scene(tmp_path / "lod.usda")
    source = open_stage(scene)
    (skin,) = load_skins(source, select_skin_prims(source), "cpu", 1.0)
    check_overrides_win(source.GetRootLayer().identifier, [MeshOutput.for_skin(skin)], 1.0)  # as deform writes it
    # An over inside the variant that is not selected: the input's points would win.
    output = MeshOutput(path=skin.path, skinned=False, spec_path=Sdf.Path("/Char{lod=low}Body"))
    with pytest.raises(InputError, match=r"prim /Char/Body: the input has an opinion on points in .*lod\.usda"):
        check_overrides_win(source.GetRootLayer().identifier, [output], 1.0)


@pytest.mark.parametrize("authoring", ["auto", "process"])
def test_overs_that_would_not_show_stop_the_run_before_its_first_frame(tmp_path, authoring, monkeypatch):
    """The check runs before anything is bound, solved or written, wherever authoring runs, and
    inspect makes it too.  (The delta's overs are put in the variant that is not selected, where
    the input's points win.)"""
    scene = scenes12.write_variant_scene(tmp_path / "lod.usda")
    for_skin = MeshOutput.for_skin.__func__
    monkeypatch.setattr(MeshOutput, "for_skin", classmethod(
        lambda cls, skin: dataclasses.replace(for_skin(cls, skin), spec_path=Sdf.Path("/Char{lod=low}Body"))))
    bound = []
    monkeypatch.setattr(job_module.SkinJob, "__init__", lambda self, skin, *a, **k: bound.append(skin.path))
    with pytest.raises(InputError, match=r"prim /Char/Body: the input has an opinion on points in .*lod\.usda at "
                                         r"/Char\{lod=high\}Body\.points that is stronger than the delta layer's "
                                         r"over at /Char\{lod=low\}Body"):
        run(scene, tmp_path / "out.usdc", authoring=authoring)
    assert bound == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lod.usda"]
    info = inspect(scene)
    assert info["deform_would"].startswith("stop: prim /Char/Body would be refused")
    (row,) = [m for m in info["meshes"] if m["path"] == "/Char/Body"]
    assert row["deform_would"] == "refuse" and "stronger than the delta layer's over" in row["why"]


# ------------------------------------------------------------------------------------------------
# 4. Sub-frames


def test_quarter_frame_samples_are_solved_by_default(tmp_path):
    scene = scenes12.write_subframe_scene(tmp_path / "blur.usda")
    report = run(scene, tmp_path / "out.usdc", settings={"iterations": 0})
    quarters = [1 + 0.25 * k for k in range(29)]
    assert [row["time"] for row in report["per_frame"]] == quarters
    delta = Sdf.Layer.FindOrOpen(report["output"])
    assert list(delta.ListTimeSamplesForPath("/World/Sheet.points")) == quarters
    source, preview = Usd.Stage.Open(str(scene)), Usd.Stage.Open(report["preview"])
    for t in (4.75, 5.25, 7.5):
        assert_float32_round_off(local_points(preview, "/World/Sheet", t), local_points(source, "/World/Sheet", t))
    assert_outputs_validate(report)


def test_input_samples_are_kept_outside_a_sub_frame_range(tmp_path):
    scene = scenes12.write_subframe_scene(tmp_path / "blur.usda")
    report = run(scene, tmp_path / "out.usdc", frames="4:6x0.5")
    assert [row["time"] for row in report["per_frame"]] == [4, 4.5, 5, 5.5, 6]  # the grid as given
    source, preview = Usd.Stage.Open(str(scene)), Usd.Stage.Open(report["preview"])
    delta = Sdf.Layer.FindOrOpen(report["output"])
    kept = [1 + 0.25 * k for k in range(12)] + [6.25 + 0.25 * k for k in range(8)]
    assert list(delta.ListTimeSamplesForPath("/World/Sheet.points")) == sorted(kept + [4, 4.5, 5, 5.5, 6])
    for t in (1.25, 2.5, 3.75, 6.25, 7.75, 8.0):  # not solved: the input's own samples
        assert np.array_equal(local_points(preview, "/World/Sheet", t), local_points(source, "/World/Sheet", t)), t
    assert np.abs(local_points(preview, "/World/Sheet", 5.0) - local_points(source, "/World/Sheet", 5.0)).max() > 1e-4
    assert_outputs_validate(report)
    # Asked for, the input's samples inside the range are solved too.
    with_samples = run(scene, tmp_path / "samples.usdc", frames="4:6x0.5", input_samples=True)
    assert [row["time"] for row in with_samples["per_frame"]] == [4 + 0.25 * k for k in range(9)]


def test_drifting_sample_times_are_whole_frames_and_real_sub_frames_are_not():
    grid = make_frame_grid(None, 0, 3024)
    drifting = [f * (1.0 + 5.2e-8) for f in range(1, 3024)]  # SoC-ElephantWithMonochord's sample times
    times, solved = output_times(grid, 0, 3024, drifting)
    assert times.tolist() == list(map(float, range(3025))) and solved.all()
    times, solved = output_times(make_frame_grid(None, 1, 3), 1, 3, [1.0, 1.25, 2.0, 2.0004, 2.75, 3.0, 3.5])
    assert times.tolist() == [1, 1.25, 2, 2.75, 3, 3.5] and solved.tolist() == [True] * 5 + [False]


def test_skeleton_animation_sub_frames_are_solved(tmp_path):
    scene = scenes.write_arm_scene(tmp_path / "arm.usda", frames=6, rings=7, segments=8)
    wrapper = Sdf.Layer.CreateNew(str(tmp_path / "blur.usda"))
    UsdUtils.CopyLayerMetadata(Sdf.Layer.FindOrOpen(str(scene)), wrapper, skipSublayers=True)
    wrapper.subLayerPaths.append("arm.usda")
    stage = Usd.Stage.Open(wrapper)
    rotations = UsdSkel.Animation(stage.GetPrimAtPath("/Arm/Skeleton/Anim")).GetRotationsAttr()
    samples = {t: rotations.Get(t) for t in rotations.GetTimeSamples()}
    twist = Gf.Quatf(Gf.Rotation(Gf.Vec3d(0, 0, 1), 70.0).GetQuat())
    samples[4.75] = Vt.QuatfArray([samples[4.0][0], twist, samples[4.0][2]])  # a sub-frame pose
    for t, value in samples.items():
        rotations.Set(value, t)
    wrapper.Save()
    report = run(wrapper.realPath, tmp_path / "out.usdc", settings={"iterations": 0})
    assert 4.75 in [row["time"] for row in report["per_frame"]]
    # The input's root layer has sublayers of its own: they stay below the delta.
    assert list(Sdf.Layer.FindOrOpen(report["preview"]).subLayerPaths) == ["out.usdc", "blur.usda"]
    assert list(Sdf.Layer.FindOrOpen(report["output"]).subLayerPaths) == []
    preview = Usd.Stage.Open(report["preview"])
    expected = composed_world_points(Usd.Stage.Open(wrapper.realPath), "/Arm/Body", 4.75)
    assert np.abs(composed_world_points(preview, "/Arm/Body", 4.75) - expected).max() <= 1e-5 * diagonal(expected)


# ------------------------------------------------------------------------------------------------
# 5. Far from the origin


def test_time_sampled_points_far_from_the_origin_round_trip_exactly(tmp_path):
    scene = scenes12.write_far_sheet_scene(tmp_path / "far.usda", origin=(1.0e5, 300.0, -45000.0))
    report = run(scene, tmp_path / "out.usdc", settings={"iterations": 0})
    source, preview = Usd.Stage.Open(str(scene)), Usd.Stage.Open(report["preview"])
    for t in range(1, 6):
        assert_float32_round_off(local_points(preview, "/World/Far/Sheet", t), local_points(source, "/World/Far/Sheet", t))
        world = composed_world_points(source, "/World/Far/Sheet", t)  # float64 through the far parent
        # ... and as a viewer composes it: off by the round-off of the small local points, not of 1e5
        local_scale = np.abs(local_points(source, "/World/Far/Sheet", t)).max()
        assert np.abs(composed_world_points(preview, "/World/Far/Sheet", t) - world).max() <= 2 * np.spacing(np.float32(local_scale))
    assert_outputs_validate(report)


@ON_EVERY_DEVICE
def test_skinned_character_far_from_the_origin_is_exact_to_float32(tmp_path, device):
    arm = scenes.write_arm_scene(tmp_path / "arm.usda", frames=4, rings=7, segments=8)
    scene = scenes12.move_far(arm, origin=(1.0e5, 300.0, -1.0e5))
    report = run(scene, tmp_path / "out.usdc", device, settings={"iterations": 0})
    source, preview = Usd.Stage.Open(str(scene)), Usd.Stage.Open(report["preview"])
    for t in range(1, 5):
        world = composed_world_points(source, "/Arm/Body", t)  # UsdSkel, then the transforms in float64
        mesh_to_world = np.array(UsdGeom.Xformable(source.GetPrimAtPath("/Arm/Body")).ComputeLocalToWorldTransform(t))
        expected_local = (world - mesh_to_world[3, :3]) @ np.linalg.inv(mesh_to_world[:3, :3])
        written = local_points(preview, "/Arm/Body", t)
        # float32 round-off of the written (mesh-local) points, not of coordinates at 1e5
        assert np.abs(written - expected_local).max() <= 2e-6 * diagonal(expected_local), t
    assert_outputs_validate(report)


@ON_EVERY_DEVICE
def test_a_static_mesh_under_a_translating_parent_stays_rigid_far_away(tmp_path, device):
    scene = scenes12.write_far_sheet_scene(tmp_path / "ride.usda", origin=(1.0e5, 300.0, -45000.0),
                                           travel=(731.25, 0.5, -912.125), animate_points=False)
    report = run(scene, tmp_path / "out.usdc", device)
    delta = Sdf.Layer.FindOrOpen(report["output"])
    frames = [np.asarray(delta.QueryTimeSample("/World/Far/Sheet.points", float(t))) for t in range(1, 6)]
    velocities = [np.asarray(delta.QueryTimeSample("/World/Far/Sheet.velocities", float(t))) for t in range(1, 6)]
    assert all(np.array_equal(frames[0], f) for f in frames[1:])  # no jitter at all
    assert all(not v.any() for v in velocities)  # exactly zero


# ------------------------------------------------------------------------------------------------
# 6. A rollback frame does not pop


def _frame_jumps(stage_in, stage_out, path, times):
    jumps_in, jumps_out = [], []
    for a, b in zip(times[:-1], times[1:]):
        jumps_in.append(np.linalg.norm(composed_world_points(stage_in, path, b) - composed_world_points(stage_in, path, a), axis=1).max())
        jumps_out.append(np.linalg.norm(composed_world_points(stage_out, path, b) - composed_world_points(stage_out, path, a), axis=1).max())
    return np.array(jumps_in), np.array(jumps_out)


def test_a_frame_whose_solve_gave_up_is_re_solved_continuously(tmp_path, monkeypatch):
    """The safeguard stopping at its checkpoint (the input) on frame 12, as in the issue: that frame
    is re-solved with a safer setting, so the animation does not jump there."""
    import pyramid_warp as pw

    scene = scenes.write_arm_scene(tmp_path / "arm.usda", rings=9, segments=8)
    real_launch = pw.Deformer.launch
    calls = []

    def gives_up_on_the_fourth_solve(self, input_points, **kwargs):
        calls.append(self)
        result = real_launch(self, input_points, **kwargs)
        if len(calls) == 4:  # frame 12: stopped at the start, as after the last allowed rollback
            self.stats.rollbacks = 10
            wp.copy(result, self.input_state.points)
        return result

    monkeypatch.setattr(pw.Deformer, "launch", gives_up_on_the_fourth_solve)
    # The pyramid and attraction terms alone (no edge strain, bending or volume), whose deformation of
    # this arm is large enough for the jump the fallback prevents to stand out from the input's motion.
    # One frame at a time: the stand-in reads the stats of the solve it launched at once (the
    # fallback of frames in flight: test_frames_in_flight.py).
    report = run(scene, tmp_path / "out.usdc", frames="9:14", frames_in_flight=1,
                 settings={"iterations": 30, "edge_strain_weight": 0.0, "bending_weight": 0.0, "volume_weight": 0.0})
    row = report["per_frame"][3]
    assert row["time"] == 12.0 and row["meshes"]["/Arm/Body"]["fallback"].startswith("re-solved")
    assert any("rolled back" in w and "re-solved" in w for w in row["warnings"])
    lines = report_warning_lines(report)
    assert any("frame 12" in line and "rolled back 10 time(s); re-solved" in line for line in lines)
    source, preview = Usd.Stage.Open(str(scene)), Usd.Stage.Open(report["preview"])
    jumps_in, jumps_out = _frame_jumps(source, preview, "/Arm/Body", list(range(9, 15)))
    assert np.all(jumps_out <= 1.25 * jumps_in), (jumps_in, jumps_out)
    # The failure it replaces would have jumped by the deformation itself, beyond the input's motion.
    deformation = np.linalg.norm(composed_world_points(preview, "/Arm/Body", 11) - composed_world_points(source, "/Arm/Body", 11), axis=1).max()
    assert deformation > 1.25 * jumps_in[2]


def test_a_frame_whose_re_solve_also_gives_up_carries_the_previous_displacement(tmp_path, monkeypatch):
    """Frame 12 rolls back, and so does its plain-sweep re-solve: the frame is its input plus frame
    11's displacement (what the history buffers held before frame 12 was launched)."""
    import pyramid_warp as pw

    scene = scenes.write_arm_scene(tmp_path / "arm.usda", rings=9, segments=8)
    real_launch = pw.Deformer.launch
    calls = []

    def gives_up_on_frame_12(self, input_points, **kwargs):
        calls.append(self)
        result = real_launch(self, input_points, **kwargs)
        if len(calls) in (4, 5):  # frame 12 and its re-solve: stopped at the start
            self.stats.rollbacks = 10
            wp.copy(result, self.input_state.points)
        return result

    monkeypatch.setattr(pw.Deformer, "launch", gives_up_on_frame_12)
    report = run(scene, tmp_path / "out.usdc", frames="9:14", settings={"iterations": 30},
                 frames_in_flight=1)  # as above: the stand-in reads its solve's stats at once
    assert report["per_frame"][3]["meshes"]["/Arm/Body"]["fallback"] == "kept the previous frame's displacement"
    source, preview = Usd.Stage.Open(str(scene)), Usd.Stage.Open(report["preview"])
    previous = composed_world_points(preview, "/Arm/Body", 11) - composed_world_points(source, "/Arm/Body", 11)
    carried = composed_world_points(source, "/Arm/Body", 12) + previous
    got = composed_world_points(preview, "/Arm/Body", 12)
    assert np.abs(previous).max() > 1e-3  # frame 11 really was displaced
    assert np.abs(got - carried).max() <= 1e-4 * diagonal(carried)


def test_a_fine_bend_at_the_defaults_is_solved_without_a_rollback(tmp_path):
    """On a finely tessellated elbow (20k points) the default edge strain makes the sweep's residual
    rise a few fold for some iterations as edges leave their band, then decay: the former ratio
    (1.5) rolled frames 5 and 6 back and re-solved them with plain sweeps at three times the cost.
    The safeguard reads that transient as what it is: no frame rolls back, and every one settles
    (the solve itself is compared with a long plain-sweep reference in test_safeguard.py)."""
    scene = scenes.write_arm_scene(tmp_path / "fine_arm.usda", frames=10, rings=200, segments=100)
    report = deform(DeformOptions(input=scene, output=tmp_path / "out.usdc", device="cpu"))
    rows = [row["meshes"]["/Arm/Body"] for row in report["per_frame"]]
    assert [r["rollbacks"] for r in rows] == [0] * 10
    assert not any(r.get("fallback") for r in rows)
    assert all(r["iterations"] == 20 for r in rows) and max(r["residual"] for r in rows) < 1e-4
    assert report["summary"]["unsettled"] == []
    assert not any(row.get("warnings") for row in report["per_frame"])


def test_plain_sweeps_on_a_fine_bend_are_not_rolled_back(tmp_path):
    """A user's own plain sweeps (``solver = "jacobi"``) on the fine elbow: their residual rises a
    few fold as edges leave their band, which the 1.5 ratio read as divergence on every frame of the
    bend; unaccelerated sweeps are stable, so only a tenfold rise rolls them back."""
    scene = scenes.write_arm_scene(tmp_path / "fine_arm.usda", frames=10, rings=200, segments=100)
    report = deform(DeformOptions(input=scene, output=tmp_path / "out.usdc", device="cpu", frames="6:10",
                                  settings={"solver": "jacobi", "iterations": 60}))
    rows = [row["meshes"]["/Arm/Body"] for row in report["per_frame"]]
    assert [r["rollbacks"] for r in rows] == [0] * len(rows)
    assert max(r["residual"] for r in rows) < 1e-4
    assert report["summary"]["unsettled"] == []


@ON_EVERY_DEVICE
def test_rollbacks_from_a_bad_setting_fall_back_without_a_jump(tmp_path, device):
    scene = scenes.write_arm_scene(tmp_path / "arm.usda", rings=9, segments=8)
    # The pyramid and attraction terms alone, which that rho makes ring and then diverge: past 40
    # iterations the swings grow 8% an iteration (the 30 iterations of a shorter solve end before
    # the divergence can be told from a transient, 2.2x above the checkpoint).
    report = run(scene, tmp_path / "out.usdc", device, frames="9:14",
                 settings={"rho": 0.9999, "rho_margin": 0.0, "iterations": 80,
                           "edge_strain_weight": 0.0, "bending_weight": 0.0, "volume_weight": 0.0})
    rolled = [row for row in report["per_frame"] if row["meshes"]["/Arm/Body"]["rollbacks"]]
    assert rolled and all(row["meshes"]["/Arm/Body"].get("fallback") for row in rolled)
    source, preview = Usd.Stage.Open(str(scene)), Usd.Stage.Open(report["preview"])
    jumps_in, jumps_out = _frame_jumps(source, preview, "/Arm/Body", list(range(9, 15)))
    assert np.all(jumps_out <= 1.25 * jumps_in), (jumps_in, jumps_out)
    assert_outputs_validate(report)


@pytest.mark.parametrize("dynamics", [False, True], ids=["quasi-static", "dynamics"])
@pytest.mark.parametrize("write_scene", [scenes.write_belly_scene, scenes.write_fast_collider_scene],
                         ids=["belly", "fast-ball"])
def test_a_rolled_back_frame_with_colliders_is_re_solved_as_a_safe_run_solves_it(tmp_path, monkeypatch, dynamics,
                                                                                  write_scene):
    """The fallback's re-solve must not see what the rolled-back attempt's passes 2 wrote into the
    collision history (the side, face and capture of every vertex near a collider): with every
    first solve taken as rolled back, the belly shot pushed by its ball is, bit for bit, the shot a
    run of plain sweeps writes (and its report's collision figures are that run's); so is the tube
    that a ball drops into from 12 radii in one frame."""
    from pyramid_warp.app.fallback import FALLBACK_ITERATION_FACTOR
    from pyramid_warp.app.job import SkinJob

    original = SkinJob._stats_of

    def always_rolled_back(self, deformer, t):
        stats = original(self, deformer, t)
        if deformer is self.deformer:
            stats = dataclasses.replace(stats, rollbacks=max(stats.rollbacks, 1))
        return stats

    scene = write_scene(tmp_path / "scene.usda", frames=8)
    base = {"dynamics": True, "preroll_frames": 2} if dynamics else {}
    iterations = FALLBACK_ITERATION_FACTOR * SolverConfig().iterations
    safe = deform(DeformOptions(input=scene, output=tmp_path / "s.usdc", device="cpu",
                                settings={**base, "solver": "jacobi", "iterations": iterations}))
    monkeypatch.setattr(SkinJob, "_stats_of", always_rolled_back)
    hostile = deform(DeformOptions(input=scene, output=tmp_path / "h.usdc", device="cpu", settings=base))
    mesh = hostile["meshes"][0]["path"]
    rows = [row["meshes"][mesh] for row in hostile["per_frame"]]
    assert all(r["fallback"].startswith("re-solved") for r in rows)
    assert sum(r["collisions"]["pass2_resolved"] for r in rows) > 0
    stages = [Usd.Stage.Open(r["preview"]) for r in (hostile, safe)]
    ours, theirs = (stage.GetPrimAtPath(mesh).GetAttribute("points") for stage in stages)
    for t in range(1, 9):
        assert np.array_equal(np.asarray(ours.Get(t)), np.asarray(theirs.Get(t))), t
    assert [r["collisions"] for r in rows] == [row["meshes"][mesh]["collisions"] for row in safe["per_frame"]]


# ------------------------------------------------------------------------------------------------
# 7. Smaller cases


def test_only_an_ancestor_animated_without_a_range_solves_its_samples(tmp_path):
    stage = Usd.Stage.Open(str(scenes12.write_far_sheet_scene(tmp_path / "s.usda", origin=(0, 0, 0),
                                                               travel=(1.0, 0.0, 0.0), animate_points=False)))
    stage.GetRootLayer().ClearStartTimeCode()
    stage.GetRootLayer().ClearEndTimeCode()
    stage.Save()
    report = run(stage.GetRootLayer().realPath, tmp_path / "out.usdc")
    assert [row["time"] for row in report["per_frame"]] == [1, 2, 3, 4, 5]
    assert any("no start/end" in w and "1 to 5" in w for w in report["summary"]["warnings"])


def _sheet_with(tmp_path, edit):
    path = write_sheet_stage(tmp_path / "sheet.usda")
    stage = Usd.Stage.Open(str(path))
    edit(stage)
    stage.Save()
    return path


def test_stale_extents_hint_on_the_model_root_is_blocked(tmp_path):
    def author_hint(stage):
        world = stage.GetPrimAtPath("/World")
        Usd.ModelAPI(world).SetKind("component")
        UsdGeom.ModelAPI.Apply(world)
        UsdGeom.ModelAPI(world).SetExtentsHint(Vt.Vec3fArray([(0, 0, 0), (4, 0, 4)]))

    path = _sheet_with(tmp_path, author_hint)
    report = run(path, tmp_path / "out.usdc")
    preview = Usd.Stage.Open(report["preview"])
    assert not UsdGeom.ModelAPI(preview.GetPrimAtPath("/World")).GetExtentsHintAttr().HasValue()
    assert_outputs_validate(report)


def test_float3_normals_primvar_is_blocked_with_its_own_type(tmp_path):
    def author_normals(stage):
        primvar = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/World/Sheet")).CreatePrimvar(
            "normals", Sdf.ValueTypeNames.Float3Array, UsdGeom.Tokens.vertex)
        primvar.Set(Vt.Vec3fArray([(0, 1, 0)] * 25))

    report = run(_sheet_with(tmp_path, author_normals), tmp_path / "out.usdc")
    delta = Sdf.Layer.FindOrOpen(report["output"])
    spec = delta.GetAttributeAtPath("/World/Sheet.primvars:normals")
    assert spec.typeName == Sdf.ValueTypeNames.Float3Array and spec.HasDefaultValue()
    preview = Usd.Stage.Open(report["preview"])
    normals = preview.GetPrimAtPath("/World/Sheet").GetAttribute("primvars:normals")
    assert normals.GetResolveInfo().ValueIsBlocked() and not normals.HasValue()
    assert_outputs_validate(report)


def test_symlinked_output_folder_gets_sublayer_paths_from_the_folder_as_given(tmp_path):
    shots = tmp_path / "shots"
    storage = tmp_path / "storage" / "cache"
    shots.mkdir()
    storage.mkdir(parents=True)
    scene = write_sheet_stage(shots / "sheet.usda")
    (shots / "cache").symlink_to(storage, target_is_directory=True)
    report = run(scene, shots / "cache" / "out.usdc")
    preview_path = shots / "cache" / "out.preview.usda"
    assert list(Sdf.Layer.FindOrOpen(str(preview_path)).subLayerPaths) == ["out.usdc", "../sheet.usda"]
    preview = Usd.Stage.Open(str(preview_path))
    assert preview.GetPrimAtPath("/World/Sheet").IsA(UsdGeom.Mesh)  # the input composes
    assert report["preview"] == str(preview_path)


def test_inspect_notices_a_point_count_changing_at_frame_5(tmp_path):
    def grow(stage):
        points = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Sheet")).GetPointsAttr()
        value = np.asarray(points.Get(4), np.float32)
        points.Set(Vt.Vec3fArray.FromNumpy(np.concatenate([value, value[:3]])), 5)

    info = inspect(_sheet_with(tmp_path, grow))  # inspect describes what deform would refuse
    (row,) = [m for m in info["meshes"] if m["path"] == "/World/Sheet"]
    assert row["deform_would"] == "refuse" and "prim /World/Sheet, frame 5: 28 points instead of 25" in row["why"]
    assert info["deform_would"].startswith("stop: prim /World/Sheet would be refused")


def test_held_points_are_not_reported_as_having_no_time_samples(tmp_path):
    def hold(stage):
        points = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Sheet")).GetPointsAttr()
        value = points.Get(1)
        points.Clear()
        points.Set(value, 1)

    (row,) = [m for m in inspect(_sheet_with(tmp_path, hold))["meshes"] if m["path"] == "/World/Sheet"]
    assert row["deform_would"] == "refuse"
    assert "no time samples" not in row["why"]
    assert "one time sample (held" in row["why"]
