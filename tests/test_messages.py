"""What a newcomer meets in an afternoon (issue 25): advice that is measured to help, warnings that
say where their figures are and come once, misspelt names that stop, pxr's own parse errors, one
stream policy, honest timing and ETA, a report that names its units."""

from __future__ import annotations

import io
import json
import re
from types import SimpleNamespace

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, Vt
from usd_test_helpers import asset, file_hash, write_sheet_stage

from pyramid_warp import scenes
from pyramid_warp.app import kernel_load
from pyramid_warp.app import progress as progress_module
from pyramid_warp.app.frame_loop import deform
from pyramid_warp.app.options import DeformOptions
from pyramid_warp.app.settle import ADVICE_MARGIN, SETTLE_RESIDUAL, SettleVerdicts
from pyramid_warp.app.progress import Progress
from pyramid_warp.app.report import REPORT_UNITS, TIMING_PARTS, frame_warning_lines, report_warning_lines
from pyramid_warp.cli import main

RIGGED_ARM = "/RiggedSimple/Geom/Z_UP/Armature/Bone_3/Cylinder_2"


@pytest.fixture(scope="module")
def arm_scene(tmp_path_factory):
    return scenes.write_arm_scene(tmp_path_factory.mktemp("arm") / "arm.usda")


def _deform(argv, capsys):
    code = main(["deform", *argv, "--device", "cpu"])
    printed = capsys.readouterr()
    return code, printed.out, printed.err


def test_iteration_advice_is_measured_and_following_it_once_settles(arm_scene, tmp_path, capsys):
    code, out, err = _deform([str(arm_scene), "-o", str(tmp_path / "a.usdc"), "--iterations", "2"], capsys)
    assert code == 0
    (warning,) = [line for line in err.splitlines() if "did not settle" in line]
    assert warning.startswith("warning: /Arm/Body did not settle on frame(s) ")
    advised = int(re.search(r"try --iterations (\d+) \(measured from how fast the residual falls\)", warning).group(1))
    assert 2 < advised <= 100
    assert "did not settle" not in out and "warning" not in out  # warnings go to stderr, results to stdout
    report = tmp_path / "r.json"
    code, out, err = _deform([str(arm_scene), "-o", str(tmp_path / "b.usdc"), "--iterations", str(advised),
                              "--report", str(report)], capsys)
    assert code == 0 and "did not settle" not in err
    data = json.loads(report.read_text())
    assert data["summary"]["unsettled"] == []
    rows = [row["meshes"]["/Arm/Body"] for row in data["per_frame"]]
    assert all(r["settled"] and r["residual"] <= SETTLE_RESIDUAL for r in rows)


def _stats(history, at, iterations):
    return SimpleNamespace(residual_history=np.asarray(history, float), residual_iterations=np.asarray(at),
                           iterations=iterations)


def test_the_advised_count_extrapolates_the_residuals_and_none_when_they_stop_falling():
    target = ADVICE_MARGIN * SETTLE_RESIDUAL
    geometric = SimpleNamespace(substep_stats=[_stats([4e-3, 2e-3], [8, 16], 16)])
    # Halving every 8 iterations from 2e-3 reaches 5e-4 after 16 more; 1/iterations would need 64.
    assert SettleVerdicts._iterations_to_settle(None, geometric) == int(np.ceil(16 * 2e-3 / target))
    fast = SimpleNamespace(substep_stats=[_stats([1e-1, 2e-3], [8, 16], 16)])
    assert SettleVerdicts._iterations_to_settle(None, fast) == 64  # the slower of the two extrapolations
    slow = SimpleNamespace(substep_stats=[_stats([2.1e-3, 2e-3], [8, 16], 16)])
    rate = (2e-3 / 2.1e-3) ** (1 / 8)
    assert SettleVerdicts._iterations_to_settle(None, slow) == int(np.ceil(16 + np.log(target / 2e-3) / np.log(rate)))
    rising = SimpleNamespace(substep_stats=[_stats([2e-3, 3e-3], [8, 16], 16)])
    assert SettleVerdicts._iterations_to_settle(None, rising) is None
    settled = SimpleNamespace(substep_stats=[_stats([1e-3, 1e-4], [8, 16], 16)])
    assert SettleVerdicts._iterations_to_settle(None, settled) == 0


def _pushed_rigged_simple(path, depth_centre: float = 0.5):
    """RiggedSimple's arm with a sphere pressed into the side of its middle ring from frame 20."""
    stage = Usd.Stage.CreateNew(str(path))
    stage.GetRootLayer().subLayerPaths.append(str(asset("RiggedSimple.usdz")))
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(50)
    UsdGeom.SetStageUpAxis(stage, "Y")
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    ball = UsdGeom.Sphere.Define(stage, "/Ball")
    ball.GetRadiusAttr().Set(1.0)
    move = ball.AddTranslateOp()
    for t, z in ((1, 3.0), (20, depth_centre), (50, depth_centre)):
        move.Set(Gf.Vec3d(0.0, 4.18, z), t)
    ball.GetPrim().CreateAttribute("pyramid:role", Sdf.ValueTypeNames.Token).Set("collider")
    stage.GetRootLayer().Save()
    return path


@pytest.mark.parametrize("iterations", [None, "40"])
def test_strain_a_collider_causes_is_not_called_unsettled(tmp_path, capsys, iterations):
    """The issue's case: a sphere pushing into RiggedSimple was 'did not settle; try --iterations 40',
    then 80, and so on.  The solve converges there; the strain is the dent."""
    shot = _pushed_rigged_simple(tmp_path / "push.usda")
    report = tmp_path / "r.json"
    extra = [] if iterations is None else ["--iterations", iterations]
    code, out, err = _deform([str(shot), "--mesh", RIGGED_ARM, "-o", str(tmp_path / "o.usdc"), "--frames", "1:50x7",
                              "--report", str(report), *extra], capsys)
    assert code == 0
    assert "did not settle" not in err and "try --iterations" not in err
    (note,) = [line for line in err.splitlines() if line.startswith("note: ")]
    assert note.startswith(f"note: {RIGGED_ARM}: contact with the colliders strains the skin (the dent) on frame(s) 22, ")
    data = json.loads(report.read_text())
    assert data["summary"]["unsettled"] == []
    (held,) = data["summary"]["strained"]
    assert held["held_by"] == "contact" and 50.0 in held["frames"]
    rows = {row["time"]: row["meshes"][RIGGED_ARM] for row in data["per_frame"]}
    for t in held["frames"]:
        assert rows[t]["settled"] and rows[t]["strain_held_by"] == "contact"
        assert rows[t]["residual"] <= SETTLE_RESIDUAL and rows[t]["collisions"]["pass1_resolved"] > 0
        assert rows[t]["strain_rms"] > 3 * rows[t]["input_strain_rms"]


def _report(per_frame, report_path=None, warnings=()):
    return {"report": report_path, "per_frame": per_frame,
            "summary": {"unsettled": [], "strained": [], "warnings": list(warnings), "dynamics": {}}}


def test_warnings_say_where_the_figures_are_only_when_a_report_is_written():
    rows = [{"time": 7.0, "warnings": ["/Body: the safeguard rolled back 1 time(s)"]},
            {"time": 8.0, "warnings": ["/Body: the safeguard rolled back 2 time(s)"]}]
    without = report_warning_lines(_report(rows))
    assert without == ["warning: 2 frames (7-8): /Body: the safeguard rolled back 1 to 2 time(s) "
                       "(--report FILE.json records each frame's figures)"]
    with_report = report_warning_lines(_report(rows, "/shots/r.json"))
    assert with_report == ["warning: 2 frames (7-8): /Body: the safeguard rolled back 1 to 2 time(s) "
                           "(each frame's figures are in the report)"]


def test_warnings_that_differ_only_in_a_number_are_one_line():
    rows = [{"time": 22.0, "warnings": ["/R/Bone_3/Arm: strained (edge strain 0.051 against the input's 0.015)"]},
            {"time": 29.0, "warnings": ["/R/Bone_3/Arm: strained (edge strain 0.057 against the input's 1.3e-07)"]},
            {"time": 36.0, "warnings": ["/R/Bone_4/Arm: strained (edge strain 0.06 against the input's 0.01)"]},
            {"time": 43.0}]
    assert frame_warning_lines(rows, "F") == [
        "warning: 2 frames (22, 29): /R/Bone_3/Arm: strained (edge strain 0.051 to 0.057 against the input's "
        "1.3e-07 to 0.015) (F)",
        # A digit inside a prim name is part of the name: another mesh is another line.
        "warning: frame 36: /R/Bone_4/Arm: strained (edge strain 0.06 against the input's 0.01)",
    ]
    run = report_warning_lines(_report([], warnings=["/A: 3 instances left alone", "/A: 5 instances left alone"]))
    assert run == ["warning: /A: 3 to 5 instances left alone (2 times)"]


def _with_primvar(path, name, values, type_name=Sdf.ValueTypeNames.FloatArray):
    stage = Usd.Stage.Open(str(path))
    mesh = stage.GetPrimAtPath("/World/Sheet")
    UsdGeom.PrimvarsAPI(mesh).CreatePrimvar(name, type_name, UsdGeom.Tokens.vertex).Set(values)
    stage.GetRootLayer().Save()
    return path


def test_a_misspelt_painted_map_stops_like_a_misspelt_setting(tmp_path, capsys):
    sheet = _with_primvar(write_sheet_stage(tmp_path / "sheet.usda"), "pyramid:atract", Vt.FloatArray([0.5] * 25))
    before = file_hash(sheet)
    out = tmp_path / "out"
    out.mkdir()
    code, _, err = _deform([str(sheet), "-o", str(out / "o.usdc")], capsys)
    assert code == 2
    assert err == ("pyramid-warp: error: prim /World/Sheet: primvars:pyramid:atract is not a pyramid_warp painted "
                   "map; did you mean primvars:pyramid:attract?\n")
    assert list(out.iterdir()) == [] and file_hash(sheet) == before
    assert main(["inspect", str(sheet)]) == 2  # inspect says deform would refuse it, and why
    assert "primvars:pyramid:atract is not a pyramid_warp painted map" in capsys.readouterr().out
    # A name far from every map lists them; an ordinary primvar (no pyramid: namespace) is no concern.
    other = _with_primvar(write_sheet_stage(tmp_path / "other.usda"), "pyramid:zzz", Vt.FloatArray([0.5] * 25))
    code, _, err = _deform([str(other), "-o", str(out / "o.usdc")], capsys)
    assert code == 2 and "primvars:pyramid:zzz is not a pyramid_warp painted map; the painted maps are " \
                         "primvars:pyramid:attract, " in err
    plain = _with_primvar(write_sheet_stage(tmp_path / "plain.usda"), "displayOpacity", Vt.FloatArray([1.0] * 25))
    assert _deform([str(plain), "-o", str(out / "o.usdc"), "--quiet"], capsys)[0] == 0


def test_a_misspelt_setting_on_the_prim_gets_did_you_mean(tmp_path, capsys):
    sheet = write_sheet_stage(tmp_path / "sheet.usda")
    stage = Usd.Stage.Open(str(sheet))
    stage.GetPrimAtPath("/World/Sheet").CreateAttribute("pyramid:attractWeigth", Sdf.ValueTypeNames.Double).Set(1.0)
    stage.GetRootLayer().Save()
    code, _, err = _deform([str(sheet), "-o", str(tmp_path / "o.usdc")], capsys)
    assert code == 2
    assert "prim /World/Sheet: pyramid:attractWeigth is not a pyramid_warp setting; did you mean pyramid:attractWeight?" in err


def test_a_broken_usda_shows_where_pxr_stopped_reading(tmp_path, capsys):
    shot = tmp_path / "shot.usda"
    shot.write_text('#usda 1.0\n(\n    startTimeCode = 1\n)\n\ndef Mesh "A" {\n    int x = \n}\n')
    for command in (["deform", str(shot), "-o", str(tmp_path / "o.usdc")], ["inspect", str(shot)]):
        assert main(command + (["--device", "cpu"] if command[0] == "deform" else [])) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"pyramid-warp: error: cannot open {shot} as a USD stage: {shot}:7:")
        assert "Expected }" in err and "Failed to open layer" not in err and err.count("\n") == 1


def test_quiet_prints_nothing_and_results_go_to_stdout(tmp_path, capsys):
    sheet = write_sheet_stage(tmp_path / "sheet.usda", frames=5)
    code, out, err = _deform([str(sheet), "-o", str(tmp_path / "q.usdc"), "--quiet"], capsys)
    assert code == 0 and out == "" and err == ""
    sheet_no_role = write_sheet_stage(tmp_path / "auto.usda", frames=5, role=False)
    code, out, err = _deform([str(sheet_no_role), "-o", str(tmp_path / "o.usdc")], capsys)
    assert code == 0
    assert [line for line in out.splitlines() if line.startswith("wrote ")] == \
        [f"wrote {tmp_path / 'o.usdc'} ({(tmp_path / 'o.usdc').stat().st_size / 1e6:.2f} MB, frames 1 to 5)"]
    assert f"preview: {tmp_path / 'o.preview.usda'}" in out.splitlines()
    assert "frame 1 (1/5)" not in out and not [line for line in out.splitlines() if line.startswith("deforming ")]
    err_lines = err.splitlines()
    assert sum(line.startswith("deforming /World/Sheet") for line in err_lines) == 1
    assert sum(line.startswith("frame ") for line in err_lines) == 5


def test_no_eta_until_frames_after_the_first_are_timed(monkeypatch):
    clock = iter([30.0, 30.1, 30.2, 30.3])  # when each frame ended: the first took 30 s, the others 0.1 s
    monkeypatch.setattr(progress_module, "time", SimpleNamespace(perf_counter=lambda: next(clock)))
    stream = io.StringIO()
    progress = Progress(stream=stream, bar=False)
    progress.start(100)
    for t in range(1, 5):
        progress.frame(float(t), 20, 1e-4, 5.0)
    etas = [line.rsplit("ETA ", 1)[1] for line in stream.getvalue().splitlines()]
    assert etas == ["-", "-", "0:00:10", "0:00:10"]  # 0.1 s a frame for the 97 and 96 left, not 30 s


def test_the_compile_note_comes_before_the_first_frame_and_the_cache_is_read_right(tmp_path, monkeypatch):
    sheet = write_sheet_stage(tmp_path / "sheet.usda")
    deform(DeformOptions(input=sheet, output=tmp_path / "warm.usdc", device="cpu"))
    names = kernel_load.kernel_modules(with_collisions=False)
    assert {"pyramid_warp.kernels.pyramid", "pyramid_warp.kernels.skinning"} <= set(names)
    assert kernel_load.uncached_modules(names, "cpu") == []  # built by the run just made: Warp's cache names them
    cache = tmp_path / "cache"
    cache.mkdir()
    assert kernel_load.uncached_modules(names, "cpu", str(cache)) == names  # an empty cache: a first run
    # A build of older code (another hash) is no build of this code.
    (cache / "wp_pyramid_warp.kernels.pyramid_0000000").mkdir()
    assert "pyramid_warp.kernels.pyramid" in kernel_load.uncached_modules(names, "cpu", str(cache))
    monkeypatch.setattr(kernel_load, "uncached_modules", lambda found, device, cache_dir=None: list(found))
    stream = io.StringIO()
    deform(DeformOptions(input=sheet, output=tmp_path / "o.usdc", device="cpu"), progress=Progress(stream=stream, bar=False))
    lines = stream.getvalue().splitlines()
    assert lines[0].startswith("compiling kernels (first run only") and lines[1].startswith("frame 1 (1/4)")


def test_the_time_parts_add_up_and_the_report_names_its_units(tmp_path, capsys):
    sheet = write_sheet_stage(tmp_path / "sheet.usda")
    report_path = tmp_path / "r.json"
    code, out, _ = _deform([str(sheet), "-o", str(tmp_path / "o.usdc"), "--report", str(report_path)], capsys)
    assert code == 0
    report = json.loads(report_path.read_text())
    summary = report["summary"]
    parts = [summary[key] for key, _ in TIMING_PARTS]
    assert all(p >= 0.0 for p in parts) and sum(parts) == pytest.approx(summary["total_s"], rel=1e-9, abs=1e-9)
    line = next(line for line in out.splitlines() if line.startswith("solved "))
    for key, label in TIMING_PARTS:
        assert f"{label} {summary[key]:.2f} s" in line
    assert report["units"] == REPORT_UNITS
    assert "scene units" in report["units"]["max_displacement"] and "diagonal" in report["units"]["distance_max"]
    row = report["per_frame"][0]["meshes"]["/World/Sheet"]
    assert "converged" not in row and row["settled"] is True and row["iteration_cap_reached"] is True
    assert _figures_without_a_unit(report) == set()
    dynamic = deform(DeformOptions(input=scenes.write_belly_scene(tmp_path / "belly.usda"), output=tmp_path / "d.usdc",
                                   frames="1:3", device="cpu", settings={"dynamics": True}, report=tmp_path / "d.json"))
    assert _figures_without_a_unit(dynamic) == set()  # the dynamics and collision figures too


def _figures_without_a_unit(report: dict) -> set:
    """The keys of the report's measured figures (floats, per frame and in the summary) that its units table misses."""
    found = set()

    def walk(node):
        for key, value in node.items():
            if isinstance(value, dict):
                walk(value)
            elif isinstance(value, float):
                found.add(key)

    for row in report["per_frame"]:
        walk(row)
    walk(report["summary"])
    units = report["units"]
    return {k for k in found if k not in units and not any(k.endswith(p[1:]) for p in units if p.startswith("*"))}


def test_one_name_per_setting_on_every_surface():
    """USD's camelCase is the Python/TOML snake_case name spelled another way, for every setting and
    every painted map, and the array API takes each of the solve's maps by that name."""
    import dataclasses

    import pyramid_warp as pw
    from pyramid_warp.settings import snake_case
    from pyramid_warp.usd import schema

    for name in pw.SolverConfig.field_names():
        (usd,) = [n.usd for n in schema.SETTING_ATTRIBUTES if n.python == name]
        assert usd.startswith("pyramid:") and snake_case(usd[len("pyramid:"):]) == name
    solve_maps = {f.name for f in dataclasses.fields(pw.PaintedMaps)}
    for painted in schema.PAINTED_MAPS:
        assert snake_case(painted.name) == painted.keyword, painted
        assert painted.usd == f"primvars:pyramid:{painted.name}"
        assert (painted.keyword in solve_maps) == painted.solve, painted.keyword
    # Dynamics steps and collision steps are two settings with two names, neither of them "substeps".
    assert {"dynamics_substeps", "collision_substeps"} <= set(pw.SolverConfig.field_names())
    assert "substeps" not in pw.SolverConfig.field_names()


def test_settings_errors_name_where_the_value_came_from(tmp_path, capsys):
    sheet = write_sheet_stage(tmp_path / "sheet.usda")
    out = str(tmp_path / "o.usdc")
    code, _, err = _deform([str(sheet), "-o", out, "--set", "solver=gauss"], capsys)
    assert code == 2 and err.startswith("pyramid-warp: error: --set solver=gauss: must be one of")
    toml = tmp_path / "shot.toml"
    toml.write_text('[mesh."/World/Sheet"]\nsolver = "gauss"\n')
    code, _, err = _deform([str(sheet), "-o", out, "--config", str(toml)], capsys)
    assert code == 2 and f'--config {toml} [mesh."/World/Sheet"]: solver = \'gauss\': must be one of' in err
    stage = Usd.Stage.Open(str(sheet))
    stage.GetPrimAtPath("/World/Sheet").CreateAttribute("pyramid:solver", Sdf.ValueTypeNames.String).Set("gauss")
    stage.GetRootLayer().Save()
    code, _, err = _deform([str(sheet), "-o", out], capsys)
    assert code == 2 and "prim /World/Sheet: pyramid:solver = 'gauss': must be one of" in err
    assert not (tmp_path / "o.usdc").exists()


def test_the_usd_spelling_on_set_is_read_with_a_hint(tmp_path, capsys):
    sheet = write_sheet_stage(tmp_path / "sheet.usda")
    report = tmp_path / "r.json"
    code, out, err = _deform([str(sheet), "-o", str(tmp_path / "o.usdc"), "--set", "attractWeight=0.7",
                              "--report", str(report)], capsys)
    assert code == 0
    assert json.loads(report.read_text())["meshes"][0]["settings"]["attract_weight"] == 0.7
    assert ("warning: --set attractWeight: read as attract_weight (attractWeight is the USD spelling, for the skin "
            "prim's pyramid:attractWeight; here the setting is attract_weight)") in err.splitlines()


def test_the_old_substeps_names_stop_and_say_which_is_which(tmp_path, capsys):
    sheet = write_sheet_stage(tmp_path / "sheet.usda")
    with pytest.raises(SystemExit) as usage:
        main(["deform", str(sheet), "-o", str(tmp_path / "o.usdc"), "--substeps", "2"])
    assert usage.value.code == 2
    err = capsys.readouterr().err
    assert "--collision-substeps N" in err and "--set dynamics_substeps=N" in err
    code, _, err = _deform([str(sheet), "-o", str(tmp_path / "o.usdc"), "--set", "substeps=2"], capsys)
    assert code == 2 and "--set substeps=2: unknown solver setting; it was renamed dynamics_substeps" in err
    stage = Usd.Stage.Open(str(sheet))
    stage.GetPrimAtPath("/World/Sheet").CreateAttribute("pyramid:substeps", Sdf.ValueTypeNames.Int).Set(2)
    stage.GetRootLayer().Save()
    code, _, err = _deform([str(sheet), "-o", str(tmp_path / "o.usdc")], capsys)
    assert code == 2 and "pyramid:substeps is not a pyramid_warp setting; it was renamed pyramid:dynamicsSubsteps" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sheet.usda"]


def test_deform_stage_is_what_the_command_does(arm_scene, tmp_path, capsys):
    import pyramid_warp as pw
    from usd_test_helpers import layer_samples

    assert {"deform_stage", "inspect_stage", "InputError"} <= set(pw.__all__)
    assert main(["deform", str(arm_scene), "-o", str(tmp_path / "cli.usdc"), "--frames", "1:8", "--iterations", "6",
                 "--set", "attract_weight=0.3", "--no-preview", "--device", "cpu", "--quiet"]) == 0
    report = pw.deform_stage(arm_scene, tmp_path / "api.usdc", frames="1:8", iterations=6, attract_weight=0.3,
                             preview=False, device="cpu", report_path=tmp_path / "api.json")
    cli, api = layer_samples(tmp_path / "cli.usdc"), layer_samples(tmp_path / "api.usdc")
    assert len(api) > 0 and api == cli  # the same shot, sample for sample
    assert json.loads((tmp_path / "api.json").read_text())["per_frame"] == json.loads(json.dumps(report["per_frame"]))
    assert report["output"] == str(tmp_path / "api.usdc") and report["preview"] is None
    assert report["meshes"][0]["settings"]["iterations"] == 6
    assert sorted(p.name for p in tmp_path.iterdir()) == ["api.json", "api.usdc", "cli.usdc"]
    with pytest.raises(pw.InputError, match=r"^deform_stage: solver = 'gauss': must be one of"):
        pw.deform_stage(arm_scene, tmp_path / "bad.usdc", solver="gauss", device="cpu")
    with pytest.raises(pw.InputError, match=r"^deform_stage: iteration = 3: unknown solver setting; did you mean iterations\?"):
        pw.deform_stage(arm_scene, tmp_path / "bad.usdc", iteration=3, device="cpu")
    assert not (tmp_path / "bad.usdc").exists()
    info = pw.inspect_stage(arm_scene)
    assert info["deform_would"] == "run" and info["skins"][0]["path"] == "/Arm/Body"


def test_unsettled_lines_advise_only_what_is_measured_to_help():
    base = {"mesh": "/Body", "frames": [3.0, 4.0, 5.0, 9.0], "residual_max": 2.5e-3, "strain_rms_max": 0.01,
            "input_strain_rms_at_max": 0.01, "height_mode": "scale_safe"}
    cases = [
        ({"try": "--iterations 40", "iterations_needed": 33, "not_converging": False},
         "warning: /Body did not settle on frame(s) 3-5, 9 (final residual up to 0.0025); try --iterations 40 "
         "(measured from how fast the residual falls)"),
        ({"try": None, "iterations_needed": None, "not_converging": True},
         "warning: /Body did not settle on frame(s) 3-5, 9 (final residual up to 0.0025): the residual stopped "
         "falling or the safeguard rolled back, so more iterations will not help; lower the conflicting weights or "
         "check the input on those frames (docs/troubleshooting.md)"),
        ({"try": None, "iterations_needed": 250_000, "not_converging": False},
         "warning: /Body did not settle on frame(s) 3-5, 9 (final residual up to 0.0025): at the rate its residual "
         "falls it needs about 250000 iterations, more than --iterations takes; loosen the tightest constraints "
         "there (docs/troubleshooting.md)"),
    ]
    for fields, line in cases:
        report = _report([])
        report["summary"]["unsettled"] = [{**base, **fields}]
        assert report_warning_lines(report) == [line]
