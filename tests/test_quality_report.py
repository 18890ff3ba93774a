"""``deform --report`` records the skin quality of every frame, and a run that does not settle says
so on screen and in the report, with the mesh, the frames and the setting to try."""

import json

from usd_test_helpers import asset

from pyramid_warp.cli import main

ARM = "/RiggedSimple/Geom/Z_UP/Armature/Bone_3/Cylinder_2"


def run(tmp_path, capsys, *extra):
    report = tmp_path / "r.json"
    code = main(["deform", str(asset("RiggedSimple.usdz")), "--mesh", ARM, "-o", str(tmp_path / "o.usdc"),
                 "--frames", "1:50x7", "--report", str(report), "--device", "cpu", *extra])
    return code, json.loads(report.read_text()), capsys.readouterr()


def test_report_has_per_frame_strain_and_volume_and_the_defaults_settle(tmp_path, capsys):
    code, report, screen = run(tmp_path, capsys)
    assert code == 0
    assert report["meshes"][0]["height_mode"] == "scale_safe"  # the bend probe rejected absolute heights
    for row in report["per_frame"]:
        quality = row["meshes"][ARM]["quality"]
        assert 0.0 <= quality["strain_rms"] < 0.03 and abs(quality["volume_change"]) < 0.01
        assert quality["new_folds"] == 0
    worst = report["summary"]["quality"][ARM]
    assert worst["strain_rms"] == max(r["meshes"][ARM]["quality"]["strain_rms"] for r in report["per_frame"])
    assert report["summary"]["unsettled"] == []
    assert "worst strain RMS" in screen.out + screen.err and "did not settle" not in screen.out + screen.err


def test_a_collapsing_setting_is_reported_with_its_frames_and_what_to_try(tmp_path, capsys):
    code, report, screen = run(tmp_path, capsys, "--set", "height_mode=absolute")
    assert code == 0
    unsettled = report["summary"]["unsettled"]
    assert len(unsettled) == 1 and unsettled[0]["mesh"] == ARM
    assert unsettled[0]["try"] == "--set height_mode=scale_safe"
    assert {8.0, 15.0, 22.0, 29.0, 36.0, 43.0} <= set(unsettled[0]["frames"])
    assert f"warning: {ARM} did not settle on frame(s)" in screen.err and "try --set height_mode=scale_safe" in screen.err
    # The advice is measured to help: followed once, every frame settles.
    code, report, screen = run(tmp_path, capsys, "--set", "height_mode=absolute", *unsettled[0]["try"].split())
    assert code == 0 and report["summary"]["unsettled"] == [] and "did not settle" not in screen.err


def test_preset_is_the_base_the_other_settings_override(tmp_path, capsys):
    code, report, _ = run(tmp_path, capsys, "--preset", "preview", "--set", "iterations=12")
    assert code == 0
    settings = report["meshes"][0]["settings"]
    assert settings["volume_weight"] == 0.0 and settings["edge_strain_weight"] == 0.0  # from the preset
    assert settings["iterations"] == 12  # the flag wins
