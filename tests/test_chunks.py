"""``deform --chunk`` and ``stitch`` (no Ray): chunk layers hold only their frames, chained dynamics
chunks, stitched value clips equal to the single run, and refused chunk sets."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pxr import Sdf, Usd
from usd_test_helpers import checkout_env, composed_world_points, diagonal, validation_errors

from pyramid_warp import scenes
from pyramid_warp.app.chunks import ChunkRequest, read_chunk_metadata, time_sampled_paths
from pyramid_warp.app.frame_loop import deform
from pyramid_warp.app.options import DeformOptions
from pyramid_warp.cli import main

MESH = "/Arm/Body"
SETTINGS = {"iterations": 12}
SPANS = [(1, 10), (11, 20), (21, 30), (31, 40)]


@pytest.fixture(scope="module")
def shots(tmp_path_factory):
    folder = tmp_path_factory.mktemp("chunk_scenes")
    return {"arm": scenes.write_arm_scene(folder / "arm.usda", frames=40),
            "other": scenes.write_arm_scene(folder / "other.usda", frames=40, bend_degrees=60.0)}


def _chunk(scene, folder: Path, frames: str, settings=SETTINGS, shot=None) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    report = deform(DeformOptions(input=scene, output=folder, frames=frames, device="cpu", settings=settings,
                                  chunk=ChunkRequest(shot_frames=shot)))
    return Path(report["output"])


def _samples(layer_path, attribute: str) -> dict[float, np.ndarray]:
    layer = Sdf.Layer.FindOrOpen(str(layer_path))
    path = Sdf.Path(MESH).AppendProperty(attribute)
    return {t: np.asarray(layer.QueryTimeSample(path, t), np.float64) for t in layer.ListTimeSamplesForPath(path)}


def _worst_against_whole_run(preview, whole_preview, frames) -> float:
    """Largest distance between two composed results (UsdSkel's own composition), over the diagonal."""
    a, b = Usd.Stage.Open(str(preview)), Usd.Stage.Open(str(whole_preview))
    worst = 0.0
    for t in frames:
        expected = composed_world_points(b, MESH, t)
        worst = max(worst, np.abs(composed_world_points(a, MESH, t) - expected).max() / diagonal(expected))
    return worst


def test_a_chunk_holds_only_its_frames_named_by_input_settings_and_range(shots, tmp_path, capsys):
    scene = shots["arm"]
    whole = deform(DeformOptions(input=scene, output=tmp_path / "whole.usdc", device="cpu", settings=SETTINGS))
    folder = tmp_path / "chunks"
    folder.mkdir()
    assert main(["deform", str(scene), "-o", str(folder), "--frames", "11:20", "--chunk", "--iterations", "12",
                 "--device", "cpu"]) == 0
    assert ("chunk: frames 11 to 20 of shot 1:40, independent; frame(s) 10, 21 solved for the border velocities, "
            "not written") in capsys.readouterr().out
    (chunk,) = folder.glob("*.usdc")
    meta = read_chunk_metadata(chunk)
    assert chunk.name == f"arm.{meta['key']}.f11-20.usdc"
    assert (meta["mode"], meta["previous"], meta["next"], meta["shot"]) == ("independent", 10.0, 21.0, "1:40")
    layer = Sdf.Layer.FindOrOpen(str(chunk))
    assert (layer.startTimeCode, layer.endTimeCode) == (11.0, 20.0)
    # Not one sample outside the range: a sublayered chunk never hides another chunk's frames.
    for path in time_sampled_paths(layer):
        assert layer.ListTimeSamplesForPath(path) == [float(t) for t in range(11, 21)], path
    # Its points and velocities (the border frames' included) are the whole run's.
    for attribute in ("points", "velocities"):
        mine, theirs = _samples(chunk, attribute), _samples(whole["output"], attribute)
        scale = diagonal(theirs[11.0]) if attribute == "points" else np.abs(theirs[11.0]).max()
        for t, value in mine.items():
            np.testing.assert_allclose(value, theirs[t], rtol=0, atol=1e-6 * scale)
    # The same settings give the same name; other settings another.
    again = _chunk(scene, tmp_path / "again", "11:20")
    other = _chunk(scene, tmp_path / "other", "11:20", settings={"iterations": 13})
    assert again.name == chunk.name and other.name != chunk.name


def test_dynamics_chunks_chain_through_the_saved_state_and_stitch_to_the_single_run(shots, tmp_path):
    scene, settings = shots["arm"], {**SETTINGS, "dynamics": True}
    whole = deform(DeformOptions(input=scene, output=tmp_path / "whole.usdc", device="cpu", settings=settings))
    # A chained chunk cannot start before the chunk it continues from has saved its state.
    with pytest.raises(ValueError, match=r"starts from the state the previous chunk saved at frame 10.*state\.f10\.npz"):
        _chunk(scene, tmp_path / "alone", "11:20", settings)
    chunks = [_chunk(scene, tmp_path / "chunks", f"{a}:{b}", settings) for a, b in SPANS]
    assert {read_chunk_metadata(c)["mode"] for c in chunks} == {"chained"}
    out = tmp_path / "shot.usdc"
    assert main(["stitch", *map(str, reversed(chunks)), "-o", str(out)]) == 0
    preview = out.with_name("shot.preview.usda")
    assert _worst_against_whole_run(preview, whole["preview"], range(1, 41)) <= 1e-6
    velocities = {t: v for c in chunks for t, v in _samples(c, "velocities").items()}
    reference = _samples(whole["output"], "velocities")
    scale = max(np.abs(v).max() for v in reference.values())
    assert sorted(velocities) == [float(t) for t in range(1, 41)]
    assert max(np.abs(velocities[t] - reference[t]).max() for t in reference) <= 1e-6 * scale


def test_the_stitched_shot_opens_anywhere_with_its_clips_continuous_and_valid(shots, tmp_path, monkeypatch):
    scene = shots["arm"]
    whole = deform(DeformOptions(input=scene, output=tmp_path / "whole.usdc", device="cpu", settings=SETTINGS))
    result = tmp_path / "result"
    chunks = [_chunk(scene, result / "chunks", f"{a}:{b}") for a, b in SPANS]
    assert main(["stitch", *map(str, chunks), "-o", str(result / "shot.usdc")]) == 0
    assert validation_errors(Usd.Stage.Open(str(result / "shot.preview.usda"))) == []
    moved = tmp_path / "elsewhere" / "moved"
    moved.parent.mkdir()
    shutil.move(str(result), str(moved))
    monkeypatch.chdir(tmp_path)  # neither the old folder nor the new one
    stage = Usd.Stage.Open(str(moved / "shot.usdc"))
    points, velocities = stage.GetAttributeAtPath(f"{MESH}.points"), stage.GetAttributeAtPath(f"{MESH}.velocities")
    layer = points.GetPropertyStack(Usd.TimeCode(15))[1].layer
    assert Path(layer.realPath).parent == moved / "chunks"  # the clip resolved from the moved folder
    reference = _samples(whole["output"], "points")
    tcps = stage.GetTimeCodesPerSecond()
    for t in range(1, 41):
        np.testing.assert_array_equal(np.asarray(points.Get(t)), reference[t].astype(np.float32))
    for border in (10, 11, 20, 21, 30, 31):  # central differences across the chunk borders
        expected = (reference[border + 1] - reference[border - 1]) * tcps / 2.0
        np.testing.assert_allclose(np.asarray(velocities.Get(border)), expected, rtol=0, atol=1e-4)
    # Between two chunks' frames the clips interpolate like one layer's samples.
    np.testing.assert_allclose(np.asarray(points.Get(10.5)), 0.5 * (reference[10] + reference[11]), rtol=0, atol=1e-5)


def test_stitch_refuses_gaps_overlaps_other_inputs_and_other_settings(shots, tmp_path, capsys):
    scene, folder = shots["arm"], tmp_path / "chunks"
    first, second, third = (_chunk(scene, folder, spec, shot="1:12") for spec in ("1:4", "5:8", "9:12"))
    overlap = _chunk(scene, tmp_path / "overlap", "3:6", shot="1:12")
    other_input = _chunk(shots["other"], tmp_path / "other", "5:8", shot="1:12")
    other_settings = _chunk(scene, tmp_path / "settings", "5:8", settings={"iterations": 7}, shot="1:12")
    out = tmp_path / "shot.usdc"
    cases = [
        ([first, third], "frames 5 to 8 are missing between chunk .*f1-4.usdc \\(frames 1 to 4\\) and chunk .*f9-12.usdc"),
        ([second, third], "frames 1 to 4 of the shot are missing: the first chunk given is chunk .*f5-8.usdc"),
        ([first, second], "frames 9 to 12 of the shot are missing: the last chunk given is chunk .*f5-8.usdc"),
        ([first, overlap, second, third], "chunk .*f1-4.usdc \\(frames 1 to 4\\) and chunk .*f3-6.usdc \\(frames 3 to 6\\) overlap"),
        ([first, first, second, third], "chunk .*f1-4.usdc \\(frames 1 to 4\\) is given twice"),
        ([first, other_input, third], "chunk .*other.*f5-8.usdc \\(frames 5 to 8\\) is of input .*other.usda, chunk .*f1-4.usdc"),
        ([first, other_settings, third], "were made with different settings \\(/Arm/Body iterations: 7 against 12\\)"),
        ([first, scene], "is not a chunk layer"),
    ]
    for given, message in cases:
        assert main(["stitch", *map(str, given), "-o", str(out)]) == 2
        error = capsys.readouterr().err
        assert error.startswith("pyramid-warp: error: ") and re.search(message, error), error
        assert not out.exists() and not list(tmp_path.glob("shot.*"))  # nothing written
    assert main(["stitch", str(third), str(first), str(second), "-o", str(out), "--report", str(tmp_path / "r.json")]) == 0
    report = json.loads((tmp_path / "r.json").read_text())
    assert [c["frames"] for c in report["chunks"]] == [[1, 4], [5, 8], [9, 12]]
    assert [c["clip"] for c in report["chunks"]] == [f"chunks/{c.name}" for c in (first, second, third)]


def test_the_single_machine_commands_never_import_ray(shots, tmp_path):
    code = ("import sys; from pyramid_warp.cli import main; "
            f"assert main(['deform', {str(shots['arm'])!r}, '-o', {str(tmp_path / 'out.usdc')!r}, '--frames', '1:3', "
            "'--device', 'cpu', '--quiet']) == 0; print('ray' in sys.modules)")
    run = subprocess.run([sys.executable, "-c", code], env=checkout_env(), capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip().splitlines()[-1] == "False"


def test_chunks_with_colliders_chain_the_collision_history_and_equal_the_single_run_bit_for_bit(tmp_path):
    scene = scenes.write_belly_scene(tmp_path / "belly.usda", frames=12)
    whole = deform(DeformOptions(input=scene, output=tmp_path / "whole.usdc", device="cpu", settings=SETTINGS))
    chunks = []
    for a, b in ((1, 4), (5, 8), (9, 12)):
        report = deform(DeformOptions(input=scene, output=tmp_path, frames=f"{a}:{b}", device="cpu", settings=SETTINGS,
                                      chunk=ChunkRequest()))
        chunks.append(report["output"])
        assert report["chunk"]["mode"] == "chained"  # pass 1 starts from the previous frame's result
    layer = Sdf.Layer.FindOrOpen(str(whole["output"]))
    for chunk in chunks:
        mine = Sdf.Layer.FindOrOpen(chunk)
        for path in time_sampled_paths(mine):
            for t in mine.ListTimeSamplesForPath(path):
                np.testing.assert_array_equal(np.asarray(mine.QueryTimeSample(path, t)),
                                              np.asarray(layer.QueryTimeSample(path, t)), err_msg=f"{path} at {t}")


def test_the_overlap_mode_solves_dynamics_chunks_independently_within_its_documented_error(shots, tmp_path):
    scene, settings = shots["arm"], {**SETTINGS, "dynamics": True}
    whole = deform(DeformOptions(input=scene, output=tmp_path / "whole.usdc", device="cpu", settings=settings))
    folder = tmp_path / "chunks"
    folder.mkdir()
    # The last chunk first: nothing waits for another chunk's state.
    for a, b in reversed(SPANS):
        assert main(["deform", str(scene), "-o", str(folder), "--frames", f"{a}:{b}", "--chunk", "--overlap", "10",
                     "--dynamics", "--iterations", "12", "--device", "cpu", "--quiet"]) == 0
    assert not list(folder.glob("*.npz"))
    chunks = sorted(folder.glob("*.usdc"))
    assert {(read_chunk_metadata(c)["mode"], read_chunk_metadata(c)["overlap"]) for c in chunks} == {("overlap", 10)}
    out = tmp_path / "shot.usdc"
    assert main(["stitch", *map(str, chunks), "-o", str(out), "--report", str(tmp_path / "r.json")]) == 0
    assert json.loads((tmp_path / "r.json").read_text())["mode"] == "overlap"
    worst = _worst_against_whole_run(out.with_name("shot.preview.usda"), whole["preview"], range(1, 41))
    assert 0.0 < worst <= 1e-3  # docs/farm.md: 2.3e-4 of the diagonal here (10 frames of overlap)


def test_chunk_flags_refuse_what_they_cannot_do(shots, tmp_path, capsys):
    scene = str(shots["arm"])
    cases = [
        (["deform", scene, "-o", str(tmp_path / "x.usdc"), "--shot-frames", "1:40"], "describe a chunk; add --chunk"),
        (["deform", scene, "-o", str(tmp_path / "x.usdc"), "--chunk"], "with --chunk, -o names the folder"),
        (["deform", scene, "-o", str(tmp_path), "--chunk", "--frames", "4:8", "--shot-frames", "1:40x2"],
         "frame 4 is not a frame of the shot '1:40x2'"),
        (["farm", scene, str(tmp_path / "missing.usda"), "-o", str(tmp_path / "f"), "--chunk-frames", "4"],
         "INPUT .*missing.usda: no such file"),
        (["farm", scene, scene, "-o", str(tmp_path / "f"), "--chunk-frames", "4"], "would both be written as arm.usdc"),
    ]
    for argv, message in cases:
        assert main(argv + ["--device", "cpu", "--quiet"]) == 2, argv
        assert re.search(message, capsys.readouterr().err)
    assert not list(tmp_path.iterdir()) or [p.name for p in tmp_path.iterdir()] == ["f"]


def test_chunks_of_sub_frame_samples_and_of_a_mesh_inside_a_variant_stitch_to_the_single_run(tmp_path):
    from usd_production_scenes import write_subframe_scene, write_variant_scene

    for scene, mesh, spans in ((write_subframe_scene(tmp_path / "sub.usda"), "/World/Sheet", ("1:4", "4.25:8")),
                               (write_variant_scene(tmp_path / "variant.usda"), "/Char/Body", ("1:2", "3:4"))):
        whole = deform(DeformOptions(input=scene, output=tmp_path / f"{scene.stem}_whole.usdc", device="cpu"))
        chunks = [deform(DeformOptions(input=scene, output=tmp_path, frames=spec, device="cpu",
                                       chunk=ChunkRequest()))["output"] for spec in spans]
        out = tmp_path / f"{scene.stem}_stitched.usdc"
        assert main(["stitch", *chunks, "-o", str(out)]) == 0
        stitched = Usd.Stage.Open(str(out.with_name(f"{scene.stem}_stitched.preview.usda")))
        single = Usd.Stage.Open(whole["preview"])
        times = Sdf.Layer.FindOrOpen(whole["output"]).ListTimeSamplesForPath(Sdf.Path(f"{mesh}.points"))
        assert [t for c in chunks for t in Sdf.Layer.FindOrOpen(c).ListTimeSamplesForPath(Sdf.Path(f"{mesh}.points"))] == times
        for t in times:
            for attribute in ("points", "velocities"):
                np.testing.assert_array_equal(np.asarray(stitched.GetAttributeAtPath(f"{mesh}.{attribute}").Get(t)),
                                              np.asarray(single.GetAttributeAtPath(f"{mesh}.{attribute}").Get(t)))
    # The clips stay inside the variant the mesh was deformed in: the other one shows its own input.
    stitched.GetPrimAtPath("/Char").GetVariantSets().SetSelection("lod", "low")
    source = Usd.Stage.Open(str(tmp_path / "variant.usda"))
    source.GetPrimAtPath("/Char").GetVariantSets().SetSelection("lod", "low")
    np.testing.assert_array_equal(np.asarray(stitched.GetAttributeAtPath("/Char/Body.points").Get(2)),
                                  np.asarray(source.GetAttributeAtPath("/Char/Body.points").Get(2)))


def test_a_chunk_run_makes_its_missing_folder_as_a_deform_run_does(shots, tmp_path, capsys):
    scene = str(shots["arm"])
    folder = tmp_path / "farm" / "chunks"
    assert main(["deform", scene, "-o", str(folder), "--frames", "1:4", "--chunk", "--iterations", "2",
                 "--device", "cpu"]) == 0
    assert f"made folder {tmp_path / 'farm'}" in capsys.readouterr().err
    assert len(list(folder.glob("arm.*.f1-4.usdc"))) == 1
    # A refused chunk run leaves no folder behind.
    assert main(["deform", scene, "-o", str(tmp_path / "other"), "--frames", "1:4", "--chunk", "--device", "cpu",
                 "--set", "iterations=-1"]) == 2
    assert not (tmp_path / "other").exists()
