"""Presets (``SolverConfig.preset``, ``--preset``, a TOML ``preset``, ``pyramid:preset``): each runs
and stays within the error docs/presets.md states for it on the bending elbow; explicit settings
override a preset; the report says which preset and which overrides ran."""

import json

import pytest
from pxr import Sdf, Usd
from test_remaining_estimate import elbow, rms_share

import pyramid_warp as pw
from pyramid_warp import scenes
from pyramid_warp.cli import main
from pyramid_warp.errors import InputError
from pyramid_warp.settings import PRESETS, preset_overrides, skin_settings
from pyramid_warp.usd.schema import read_prim_settings

#: The most RMS error (share of the diagonal, against the converged float64 solve of the preset's
#: own terms) docs/presets.md states for each preset on this elbow (measured 1.8e-2, 2.7e-2, 4.4e-7).
STATED_ERROR = {"preview": 2.5e-2, "production": 3.5e-2, "reference": 1e-6}
SETTINGS = {"height_mode": "scale_safe"}


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_each_preset_runs_within_its_stated_error(name):
    rest, counts, indices, bent, attract = elbow(110.0)
    converged = pw.Deformer(rest, counts, indices, config=pw.SolverConfig.preset(
        name, precision="float64", iterations=8000, accuracy=0.0, tolerance=1e-10, **SETTINGS))
    reference = converged.solve(bent, maps=pw.PaintedMaps(attract=attract))
    assert converged.stats.remaining_estimate < 1e-7
    deformer = pw.Deformer(rest, counts, indices, config=pw.SolverConfig.preset(name, **SETTINGS))
    out = deformer.solve(bent, maps=pw.PaintedMaps(attract=attract))
    assert deformer.stats.rollbacks == 0
    assert rms_share(out, reference, bent) <= STATED_ERROR[name]


def test_every_preset_has_a_stated_error():
    assert set(STATED_ERROR) == set(PRESETS) and {"preview", "production", "reference"} <= set(PRESETS)


def test_the_preset_named_last_wins_and_settings_override_it():
    prim = {"preset": "preview", "iterations": 7}
    config, preset = skin_settings(prim, {}, {}, {}, "/Body", None)
    assert preset == "preview" and config.iterations == 7 and config.edge_strain_weight == 0.0
    config, preset = skin_settings(prim, {"preset": "reference"}, {}, {}, "/Body", None)
    assert preset == "reference" and config.precision == "float64" and config.iterations == 7  # the prim's setting stays
    config, preset = skin_settings(prim, {"preset": "reference"}, {"preset": "production"}, {"iterations": 3}, "/Body", None)
    assert preset == "production" and config.iterations == 3 and config.precision == "float32"
    config, preset = skin_settings(prim, {"preset": "reference"}, {}, {}, "/Body", None, preset="preview")
    assert preset == "preview" and config.edge_strain_weight == 0.0
    assert preset_overrides(config, preset) == {"iterations": 7}


def test_an_unknown_preset_names_where_it_was_set():
    with pytest.raises(InputError, match=r"prim /Body pyramid:preset: unknown preset 'fast'"):
        skin_settings({"preset": "fast"}, {}, {}, {}, "/Body", None)
    with pytest.raises(InputError, match=r'\[mesh."/Body"\]: unknown preset'):
        skin_settings({}, {}, {"preset": "fast"}, {}, "/Body", "shot.toml")


def test_report_says_which_preset_and_overrides_ran_from_usd_and_the_command_line(tmp_path, capsys):
    scene = scenes.write_arm_scene(tmp_path / "arm.usda", frames=3)
    stage = Usd.Stage.Open(str(scene))
    body = stage.GetPrimAtPath("/Arm/Body")
    body.CreateAttribute("pyramid:preset", Sdf.ValueTypeNames.Token, custom=True).Set("preview")
    stage.Save()
    assert read_prim_settings(body)["preset"] == "preview"
    report = tmp_path / "r.json"
    assert main(["deform", str(scene), "-o", str(tmp_path / "o.usdc"), "--report", str(report), "--device", "cpu",
                 "--quiet", "--iterations", "6"]) == 0
    mesh = json.loads(report.read_text())["meshes"][0]
    assert mesh["preset"] == "preview" and mesh["settings"]["bending_weight"] == 0.0
    assert mesh["overrides"] == {"iterations": 6, "height_mode": "scale_safe"}  # the flag, and the arm's own setting
    assert main(["deform", str(scene), "-o", str(tmp_path / "o2.usdc"), "--report", str(report), "--device", "cpu",
                 "--quiet", "--preset", "production", "--accuracy", "1e-3", "--iterations", "1000"]) == 0
    document = json.loads(report.read_text())
    mesh = document["meshes"][0]
    assert mesh["preset"] == "production" and mesh["overrides"] == {"accuracy": 1e-3, "iterations": 1000,
                                                                      "height_mode": "scale_safe"}
    # The accuracy target: every frame reports its estimate, below the target, in fewer iterations than
    # the cap; the rest pose (frame 1) stops at its first check.
    rows = [r["meshes"]["/Arm/Body"] for r in document["per_frame"]]
    assert all(not r["iteration_cap_reached"] and r["remaining_estimate"] <= 1e-3 and r["iterations"] < 1000 for r in rows)
    assert rows[0]["iterations"] == 1 < rows[2]["iterations"]


def test_accuracy_flag_range(capsys):
    with pytest.raises(SystemExit):
        main(["deform", "in.usda", "-o", "o.usdc", "--accuracy", "2"])
    assert "--accuracy takes a share of the diagonal between 0 and 1" in capsys.readouterr().err
