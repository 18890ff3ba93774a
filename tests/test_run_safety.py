"""What a run writes and how it ends when its surroundings fail (issue 25): missing output folders,
provenance and stacked deltas, the delta's size on long shots, a full disk, an input changed under
the run, dead runs' partial files, and what an interrupted dynamic shot keeps."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from usd_test_helpers import write_sheet_stage

from pyramid_warp.cli import main


def _tree(folder: Path) -> list[str]:
    """Every file and folder under ``folder``, relative, sorted (empty folders included)."""
    return sorted(str(p.relative_to(folder)) for p in Path(folder).rglob("*"))


# ------------------------------------------------------------------------------------------------
# missing output folders are made, as a render or cache output node makes them


def test_missing_output_folders_are_made_and_named(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write_sheet_stage(tmp_path / "shot.usda")
    code = main(["deform", "shot.usda", "-o", "out/deep/shot.usdc", "--report", "reports/shot.json",
                 "--device", "cpu"])
    err = capsys.readouterr().err
    assert code == 0, err
    assert f"made folder {tmp_path / 'out'}\n" in err and f"made folder {tmp_path / 'out' / 'deep'}\n" in err
    assert f"made folder {tmp_path / 'reports'}\n" in err
    assert _tree(tmp_path) == ["out", "out/deep", "out/deep/shot.preview.usda", "out/deep/shot.usdc", "reports",
                               "reports/shot.json", "shot.usda"]


def test_a_refused_run_removes_the_folders_it_made(tmp_path, capsys):
    """A failure after the folders were made (here a bad frame mid-shot) leaves the tree as it was."""
    shot = write_sheet_stage(tmp_path / "shot.usda", nan_at=3)
    code = main(["deform", str(shot), "-o", str(tmp_path / "out" / "deep" / "shot.usdc"), "--quiet",
                 "--device", "cpu"])
    assert code == 2 and "frame 3" in capsys.readouterr().err
    assert _tree(tmp_path) == ["shot.usda"]


def test_a_folder_that_cannot_be_made_is_refused_up_front(tmp_path, capsys, monkeypatch):
    shot = write_sheet_stage(tmp_path / "shot.usda")
    real_mkdir = Path.mkdir

    def mkdir(self, *args, **kwargs):
        if self.name == "deep":
            raise PermissionError(13, "Permission denied")
        return real_mkdir(self, *args, **kwargs)

    monkeypatch.setattr(Path, "mkdir", mkdir)
    code = main(["deform", str(shot), "-o", str(tmp_path / "out" / "deep" / "shot.usdc"), "--quiet",
                 "--device", "cpu"])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err == (f"pyramid-warp: error: -o {tmp_path / 'out' / 'deep' / 'shot.usdc'}: cannot create folder "
                   f"{tmp_path / 'out' / 'deep'} (Permission denied)\n")
    assert _tree(tmp_path) == ["shot.usda"]  # "out", made on the way, is gone again


# ------------------------------------------------------------------------------------------------
# provenance, and no silent compounding


def test_the_delta_and_its_preview_say_what_wrote_them(tmp_path):
    from pxr import Sdf

    from pyramid_warp import __version__

    shot = write_sheet_stage(tmp_path / "shot.usda")
    assert main(["deform", str(shot), "-o", str(tmp_path / "take.usdc"), "--iterations", "7", "--quiet",
                 "--device", "cpu"]) == 0
    for name, role in (("take.usdc", "delta"), ("take.preview.usda", "preview")):
        layer = Sdf.Layer.OpenAsAnonymous(str(tmp_path / name))
        data = layer.customLayerData
        assert data["creator"] == f"pyramid-warp {__version__}"
        record = data["pyramidWarp"]
        assert (record["tool"], record["version"], record["layer"]) == ("pyramid-warp", __version__, role)
        assert record["input"] == str(shot.resolve()) and record["frames"] == "1:4" and record["device"] == "cpu"
        assert record["settings"]["/World/Sheet"]["iterations"] == 7  # the resolved settings, per mesh
        assert record["settings"]["/World/Sheet"]["solver"] == "chebyshev"
        assert list(record["stacked_on"]) == []
        assert str(shot.resolve()) in layer.documentation and "pyramid-warp" in layer.documentation


def _stacked_deltas(tmp_path):
    """A run over a previous run's preview: the compounding the issue met."""
    shot = write_sheet_stage(tmp_path / "shot.usda")
    assert main(["deform", str(shot), "-o", str(tmp_path / "take.usdc"), "--quiet", "--device", "cpu"]) == 0
    return shot, tmp_path / "take.preview.usda"


def test_a_run_over_a_previous_runs_preview_stops_and_names_the_delta(tmp_path, capsys):
    shot, preview = _stacked_deltas(tmp_path)
    capsys.readouterr()
    code = main(["deform", str(preview), "-o", str(tmp_path / "again.usdc"), "--quiet", "--device", "cpu"])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err == (f"pyramid-warp: error: the input {preview} already holds a pyramid-warp delta, "
                   f"{tmp_path / 'take.usdc'} (written by pyramid-warp 0.1.0 from {shot.resolve()}): deforming it "
                   f"again would compound the deformation; deform {shot.resolve()} instead, or pass --allow-stacked "
                   "to deform on top of it\n")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shot.usda", "take.preview.usda", "take.usdc"]
    # inspect says the same, and exits 2 as a pre-flight check
    assert main(["inspect", str(preview)]) == 2
    out = capsys.readouterr().out
    assert f"pyramid-warp delta in the input: {tmp_path / 'take.usdc'}" in out
    assert "deform would stop: the input" in out and "--allow-stacked" in out
    assert main(["inspect", str(preview), "--allow-stacked"]) == 0


def test_a_delta_sublayered_into_another_stage_is_found_too(tmp_path, capsys):
    shot, _ = _stacked_deltas(tmp_path)
    lighting = tmp_path / "lighting.usda"
    lighting.write_text('#usda 1.0\n(\n    subLayers = [@./take.usdc@, @./shot.usda@]\n)\n')
    code = main(["deform", str(lighting), "-o", str(tmp_path / "again.usdc"), "--quiet", "--device", "cpu"])
    assert code == 2 and f"already holds a pyramid-warp delta, {tmp_path / 'take.usdc'}" in capsys.readouterr().err


def test_allow_stacked_deforms_on_top_and_records_it(tmp_path, capsys):
    from pxr import Sdf

    _, preview = _stacked_deltas(tmp_path)
    code = main(["deform", str(preview), "-o", str(tmp_path / "again.usdc"), "--allow-stacked", "--device", "cpu"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert f"deformed on top of the pyramid-warp delta {tmp_path / 'take.usdc'}" in captured.out + captured.err
    record = Sdf.Layer.OpenAsAnonymous(str(tmp_path / "again.usdc")).customLayerData["pyramidWarp"]
    assert list(record["stacked_on"]) == [str(tmp_path / "take.usdc")]
    assert record["input"] == str(preview.resolve())


# ------------------------------------------------------------------------------------------------
# a long shot's delta is as small as one save would make it


def test_a_long_shots_delta_is_within_ten_percent_of_a_single_save(tmp_path, capsys):
    """Each save of a crate file rewrites every attribute's table of sample times, so a layer saved
    every few frames grows with the square of the shot (twice a single save's size on the issue's
    5,000 frames).  Saved every 5 frames here, the delta still comes out as one save writes it."""
    from usd_test_helpers import layer_samples

    shot = write_sheet_stage(tmp_path / "shot.usda", frames=200)
    sizes = {}
    for name, flags in (("once", ["--save-every", "1000"]), ("often", ["--save-every", "5"]), ("default", [])):
        out = tmp_path / f"{name}.usdc"
        assert main(["deform", str(shot), "-o", str(out), "--iterations", "0", "--no-preview", "--quiet",
                     "--device", "cpu", *flags]) == 0, capsys.readouterr().err
        sizes[name] = out.stat().st_size
    assert sizes["often"] <= 1.1 * sizes["once"], sizes
    assert sizes["default"] <= 1.1 * sizes["once"], sizes
    assert layer_samples(tmp_path / "often.usdc") == layer_samples(tmp_path / "once.usdc")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["default.usdc", "often.usdc", "once.usdc", "shot.usda"]


def test_by_default_the_layer_is_saved_by_bytes_held(tmp_path, monkeypatch):
    """What bounds memory without --save-every: a save once SAVE_BYTES of samples are held."""
    from usd_test_helpers import layer_samples

    from pyramid_warp.app.outputs import OutputPlan
    from pyramid_warp.usd import writer as writer_module
    from pyramid_warp.usd.reader import load_skins
    from pyramid_warp.usd.stage import open_stage, read_stage_metrics, select_skins

    shot = write_sheet_stage(tmp_path / "shot.usda", frames=12)
    stage = open_stage(shot)
    (skin,) = load_skins(stage, list(select_skins(stage, ()).prims), "cpu", reference_time=1.0)
    frame_bytes = 2 * 25 * 12 + 24
    monkeypatch.setattr(writer_module, "SAVE_BYTES", 4 * frame_bytes)
    saves = []
    monkeypatch.setattr(writer_module.DeltaLayerWriter, "save",
                        lambda self, save=writer_module.DeltaLayerWriter.save: (saves.append(self.times[-1]),
                                                                                save(self)))
    plan = OutputPlan()
    out = plan.add("-o", tmp_path / "out.usdc")
    with plan, writer_module.DeltaLayerWriter(out, shot, stage.GetRootLayer(), read_stage_metrics(stage),
                                              [writer_module.MeshOutput.for_skin(skin)], plan) as writer:
        for t in range(1, 13):
            writer.write(skin.path, float(t), skin.input_local_points(float(t)))
            writer.end_frame(float(t))
        writer.finish()
        plan.commit()
    assert saves == [4.0, 8.0, 12.0]  # every 4 frames' bytes (the end writes the small layer afresh)
    assert layer_samples(out)[("/World/Sheet.points", 12.0)] == skin.input_local_points(12.0).astype("f4").tobytes()


# ------------------------------------------------------------------------------------------------
# a full disk: refused up front when it cannot fit, one line when it fills up anyway


class _Usage:
    def __init__(self, free):
        self.total, self.used, self.free = 10 * free, 9 * free, free


def test_outputs_that_cannot_fit_are_refused_before_solving(tmp_path, capsys, monkeypatch):
    from pyramid_warp.app import outputs, run_setup

    shot = write_sheet_stage(tmp_path / "shot.usda", frames=200)
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    monkeypatch.setattr(outputs.shutil, "disk_usage", lambda folder: _Usage(50_000))
    monkeypatch.setattr(run_setup, "SkinJob", None)  # nothing may be bound or solved
    code = main(["deform", str(shot), "-o", str(out_dir / "take.usdc"), "--no-preview", "--quiet", "--device", "cpu"])
    err = capsys.readouterr().err
    assert code == 2, err
    # 200 frames of 25 points: 200 * (2 * 12 * 25 + 72) + 2048 bytes
    assert err == (f"pyramid-warp: error: not enough space for -o {out_dir / 'take.usdc'}: about 136.4 kB needed on "
                   f"the filesystem of {out_dir}, 50.0 kB free; free some space or write elsewhere\n")
    assert _tree(tmp_path) == ["out", "shot.usda"]


def test_the_space_estimate_is_a_little_under_the_delta(tmp_path):
    from pyramid_warp import scenes
    from pyramid_warp.usd.writer import estimated_delta_bytes

    shot = scenes.write_arm_scene(tmp_path / "arm.usda", frames=60)  # 156 points, a bending elbow
    assert main(["deform", str(shot), "-o", str(tmp_path / "take.usdc"), "--iterations", "0", "--no-preview",
                 "--quiet", "--device", "cpu"]) == 0
    size = (tmp_path / "take.usdc").stat().st_size
    assert 0.95 * size <= estimated_delta_bytes([156], 60) <= size


def _full_disk_line(capsys, code, out_dir, flag="-o", name="take.usdc"):
    err = capsys.readouterr().err
    assert code == 1, err
    lines = err.splitlines()
    assert len(lines) == 1, err  # one line, not USD's pile of errors
    assert lines[0].startswith(f"pyramid-warp: error: no space left on the filesystem of {out_dir} while writing "
                               f"{flag} {out_dir / name} (about "), err
    assert lines[0].endswith(" free when the run started); nothing was written: free some space or write "
                             "elsewhere"), err


def test_a_disk_that_fills_up_mid_run_ends_in_one_line(tmp_path, capsys, monkeypatch):
    """USD's own failure, as it raises it (simulated: a small filesystem is below)."""
    from pxr import Tf

    from pyramid_warp.usd import writer as writer_module

    shot = write_sheet_stage(tmp_path / "shot.usda", frames=8)
    out_dir = tmp_path / "out"
    out_dir.mkdir()

    def full(self):
        def raise_like_usd():
            Tf.RaiseRuntimeError("Failed writing usdc data: Error occurred writing file: No space left on device")
        writer_module.write_layer(raise_like_usd, self.partial_path)

    monkeypatch.setattr(writer_module.DeltaLayerWriter, "save", full)
    code = main(["deform", str(shot), "-o", str(out_dir / "take.usdc"), "--save-every", "2", "--quiet",
                 "--device", "cpu"])
    _full_disk_line(capsys, code, out_dir)
    assert _tree(out_dir) == []


@pytest.fixture
def small_filesystem(tmp_path):
    """A 64 kB tmpfs (root with mount rights only; skipped elsewhere)."""
    import subprocess

    folder = tmp_path / "small"
    folder.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(folder)],
                             capture_output=True).returncode == 0 if os.geteuid() == 0 else False
    if not mounted:
        pytest.skip("cannot mount a small tmpfs here (needs root and mount rights)")
    try:
        yield folder
    finally:
        subprocess.run(["umount", "--lazy", str(folder)], check=True)


@pytest.mark.parametrize("authoring", ["thread", "process"])
def test_a_real_full_disk_ends_in_one_line_with_nothing_left(tmp_path, capsys, monkeypatch, small_filesystem,
                                                             authoring):
    from pyramid_warp.app import outputs

    shot = write_sheet_stage(tmp_path / "shot.usda", frames=200)  # a delta of 80 kB
    real_usage = outputs.shutil.disk_usage
    checks = []

    def usage(folder):  # the check before solving is told there is room; the disk then fills up
        checks.append(folder)
        return _Usage(10**9) if len(checks) == 1 else real_usage(folder)

    monkeypatch.setattr(outputs.shutil, "disk_usage", usage)
    code = main(["deform", str(shot), "-o", str(small_filesystem / "take.usdc"), "--save-every", "10",
                 "--authoring", authoring, "--quiet", "--device", "cpu"])
    _full_disk_line(capsys, code, small_filesystem)
    assert _tree(small_filesystem) == []


# ------------------------------------------------------------------------------------------------
# an input rewritten while the run reads it; partial files of dead runs


def _deform_process(shot, out, *flags):
    import subprocess
    import sys

    from usd_test_helpers import checkout_env

    return subprocess.Popen([sys.executable, "-m", "pyramid_warp", "deform", str(shot), "-o", str(out), "--device",
                             "cpu", *flags], cwd=Path(__file__).resolve().parents[1], env=checkout_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_frame(process, frame: int) -> list[str]:
    import time

    lines, deadline = [], time.monotonic() + 120
    while time.monotonic() < deadline:
        line = process.stderr.readline()
        lines.append(line)
        if line.startswith(f"frame {frame} "):
            return lines
        assert line or process.poll() is None, "".join(lines)
    raise AssertionError("".join(lines))


def test_an_input_truncated_mid_run_is_an_error_naming_it(tmp_path):
    """The issue's farm job rewriting a cache under the run: SIGBUS (exit 135) and a partial file
    before, as the crate reader mapped the file; now one line naming the input, and nothing left."""
    from pxr import Sdf

    from pyramid_warp import scenes

    scenes.write_arm_scene(tmp_path / "arm.usda", frames=600)
    shot = tmp_path / "arm.usdc"
    Sdf.Layer.FindOrOpen(str(tmp_path / "arm.usda")).Export(str(shot))
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    process = _deform_process(shot, out_dir / "arm.usdc", "--save-every", "1")
    lines = _wait_for_frame(process, 5)
    os.truncate(shot, shot.stat().st_size // 3)
    _, rest = process.communicate(timeout=60)
    err = "".join(lines) + rest
    assert process.returncode == 2, err
    assert err.splitlines()[-1].startswith(f"pyramid-warp: error: the input {shot} was rewritten ("), err
    assert err.splitlines()[-1].endswith("while the run read it; nothing was written: rerun once it is complete")
    assert _tree(out_dir) == []


def test_a_read_that_fails_because_the_input_changed_says_so(tmp_path, capsys, monkeypatch):
    """Between the check before a frame and its read: the read's failure is reported as the change."""
    from pyramid_warp.app.job import SkinJob

    shot = write_sheet_stage(tmp_path / "shot.usda", frames=6)
    launch = SkinJob.launch

    def launch_then_fail(self, t, *args, **kwargs):
        if t == 3:
            with open(shot, "a") as stream:  # rewritten (grown: a shrunk file would fault in this process)
                stream.write("\n")
            raise RuntimeError("Failed reading 8 bytes at offset 324272 - SdfReadOutOfBoundsError thrown")
        return launch(self, t, *args, **kwargs)

    monkeypatch.setattr(SkinJob, "launch", launch_then_fail)
    code = main(["deform", str(shot), "-o", str(tmp_path / "out.usdc"), "--quiet", "--device", "cpu"])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.startswith(f"pyramid-warp: error: the input {shot} was rewritten (")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shot.usda"]


def test_the_command_and_its_writer_process_read_usdc_without_mmap():
    import subprocess
    import sys

    from usd_test_helpers import checkout_env

    from pyramid_warp.app import writer_process

    env = {k: v for k, v in checkout_env().items() if k != "USDC_USE_PREAD"}
    code = "import pyramid_warp.cli, os, sys; import pxr; print(os.environ['USDC_USE_PREAD'], 'pxr' in sys.modules)"
    shown = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    assert shown.split() == ["1", "True"]
    assert writer_process._child_environment()["USDC_USE_PREAD"] == "1"


def _dead_pid() -> int:
    import subprocess
    import sys

    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_a_later_run_removes_only_dead_runs_partial_files(tmp_path, capsys):
    import socket
    import subprocess
    import sys

    from pyramid_warp.app.partial_files import _owner_tag

    shot = write_sheet_stage(tmp_path / "shot.usda")
    host = _owner_tag().rsplit("-", 1)[0]
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        dead = tmp_path / f".take.{host}-{_dead_pid()}.abc123.partial.usdc"
        dead_preview = tmp_path / f".take.preview.{host}-{_dead_pid()}.x_y.partial.usda"
        live = tmp_path / f".take.{host}-{sleeper.pid}.def456.partial.usdc"
        other_host = "other" if socket.gethostname() != "other" else "else"
        elsewhere = tmp_path / f".take.{other_host}-{_dead_pid()}.g.partial.usdc"
        unrelated = tmp_path / f".other.{host}-{_dead_pid()}.h.partial.usdc"
        for path in (dead, dead_preview, live, elsewhere, unrelated):
            path.write_bytes(b"partial")
        code = main(["deform", str(shot), "-o", str(tmp_path / "take.usdc"), "--device", "cpu"])
        err = capsys.readouterr().err
        assert code == 0, err
        assert "removed 2 partial file(s) left by a run that ended without cleaning up: " in err
        assert not dead.exists() and not dead_preview.exists()
        assert live.exists() and elsewhere.exists() and unrelated.exists()
    finally:
        sleeper.kill()
        sleeper.wait()


def test_a_killed_runs_partial_file_is_removed_by_the_next_run(tmp_path):
    import signal

    from pyramid_warp import scenes

    shot = scenes.write_arm_scene(tmp_path / "arm.usda", frames=600)
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    process = _deform_process(shot, out_dir / "arm.usdc", "--save-every", "1")
    _wait_for_frame(process, 5)
    process.send_signal(signal.SIGKILL)  # no cleanup can run
    process.communicate(timeout=60)
    assert [p.name for p in out_dir.iterdir() if ".partial." in p.name]
    assert main(["deform", str(shot), "-o", str(out_dir / "arm.usdc"), "--frames", "1:2", "--quiet",
                 "--device", "cpu"]) == 0
    assert _tree(out_dir) == ["arm.preview.usda", "arm.usdc"]


# ------------------------------------------------------------------------------------------------
# an interrupted dynamic shot says what it kept; the state is the state, not the shot


def _interrupt_at(monkeypatch, frame: float, signum: int):
    """Send the run a real ``signum`` once ``frame`` is solved."""
    from pyramid_warp.app.progress import Progress

    original = Progress.frame

    def frame_then_signal(self, t, *args):
        original(self, t, *args)
        if t == frame:
            os.kill(os.getpid(), signum)

    monkeypatch.setattr(Progress, "frame", frame_then_signal)


def test_ctrl_c_in_a_dynamic_shot_says_what_it_kept_and_resume_continues(tmp_path, capsys, monkeypatch):
    import signal

    import numpy as np
    from usd_test_helpers import layer_samples

    shot = write_sheet_stage(tmp_path / "shot.usda", frames=12)
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    out = out_dir / "take.usdc"
    argv = ["deform", str(shot), "-o", str(out), "--dynamics", "--state-every", "5", "--device", "cpu"]
    _interrupt_at(monkeypatch, 7.0, signal.SIGINT)
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 128 + signal.SIGINT, err
    state, frames = out_dir / "take.pyramid-state.npz", out_dir / "take.pyramid-state.usdc"
    assert err.rstrip("\n").splitlines()[-1] == (
        f"pyramid-warp: error: stopped by SIGINT (no output was written; kept the dynamics state at frame 5 in "
        f"{state} and the frames up to it in {frames}: rerun the same command with --resume to continue from frame 5)")
    assert _tree(out_dir) == ["take.pyramid-state.npz", "take.pyramid-state.usdc"]  # what the line says, no more
    assert float(np.load(state)["time"]) == 5.0
    assert {t for _, t in layer_samples(frames)} >= {1.0, 2.0, 3.0, 4.0, 5.0}
    monkeypatch.undo()
    assert main(argv + ["--resume", "--quiet"]) == 0, capsys.readouterr().err
    assert main(["deform", str(shot), "-o", str(tmp_path / "whole.usdc"), "--dynamics", "--state-every", "5",
                 "--quiet", "--device", "cpu"]) == 0
    assert layer_samples(out) == layer_samples(tmp_path / "whole.usdc")  # as the uninterrupted run
    assert _tree(out_dir) == ["take.preview.usda", "take.pyramid-state.npz", "take.usdc"]


def test_ctrl_c_before_the_first_state_keeps_nothing_and_says_so(tmp_path, capsys, monkeypatch):
    import signal

    shot = write_sheet_stage(tmp_path / "shot.usda", frames=12)
    _interrupt_at(monkeypatch, 3.0, signal.SIGINT)
    code = main(["deform", str(shot), "-o", str(tmp_path / "take.usdc"), "--dynamics", "--state-every", "5",
                 "--save-every", "1", "--device", "cpu"])
    err = capsys.readouterr().err
    assert code == 128 + signal.SIGINT, err
    assert err.rstrip("\n").splitlines()[-1] == "pyramid-warp: error: stopped by SIGINT (nothing was written)"
    assert _tree(tmp_path) == ["shot.usda"]


def test_the_state_holds_the_dynamics_not_the_shot_with_the_usual_permissions(tmp_path, capsys):
    """Its size does not grow with the shot, no copy of the frames is left beside the output, and
    its permissions follow the umask as the output's do."""
    import stat

    shot = write_sheet_stage(tmp_path / "shot.usda", frames=30)
    sizes = {}
    for frames in ("1:10", "1:30"):
        folder = tmp_path / frames.replace(":", "-")
        assert main(["deform", str(shot), "-o", str(folder / "take.usdc"), "--dynamics", "--frames", frames,
                     "--quiet", "--device", "cpu"]) == 0, capsys.readouterr().err
        assert _tree(folder) == ["take.preview.usda", "take.pyramid-state.npz", "take.usdc"]
        state = folder / "take.pyramid-state.npz"
        sizes[frames] = state.stat().st_size
        mask = os.umask(0)
        os.umask(mask)
        output_mode = stat.S_IMODE((folder / "take.usdc").stat().st_mode)
        assert stat.S_IMODE(state.stat().st_mode) == 0o666 & ~mask == output_mode
    # The same arrays either way; only the digits of the measures' text and their compression differ
    # (one frame of the sheet's points would add more than that).
    assert abs(sizes["1:30"] - sizes["1:10"]) <= 64, sizes
