"""The input is never written and a run leaves all of its outputs or none (issue 8, items 1-4).

Every case hashes the input's files before and after and lists the folders after: nothing stray."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from devices import ON_EVERY_DEVICE
import numpy as np
import pytest
from pxr import Sdf, Usd
from usd_test_helpers import checkout_env, file_hash, write_sheet_stage

from pyramid_warp import scenes
from pyramid_warp.app import outputs
from pyramid_warp.app.interrupt import RunInterrupted
from pyramid_warp.cli import main

ROOT = Path(__file__).resolve().parents[1]


def _snapshot(*folders) -> dict:
    """Every file under ``folders`` -> its hash (links listed by name, not followed)."""
    found = {}
    for folder in folders:
        for path in sorted(Path(folder).rglob("*")):
            if path.is_symlink():
                found[str(path)] = "-> " + os.readlink(path)
            elif path.is_file():
                found[str(path)] = file_hash(path)
    return found


def _layered_shot(folder: Path) -> Path:
    """shot.usda = subLayers [layers/anim.usda] + a reference to props/prop.usda + a payload
    props/heavy.usda + a value clip clips/clip.usda + a texture tex/skin.png; the animated sheet
    lives in the sublayer."""
    (folder / "layers").mkdir(parents=True)
    (folder / "props").mkdir()
    (folder / "clips").mkdir()
    (folder / "tex").mkdir()
    (folder / "tex" / "skin.png").write_bytes(b"\x89PNG not really")
    heavy = Sdf.Layer.CreateNew(str(folder / "props" / "heavy.usda"))
    Sdf.CreatePrimInLayer(heavy, "/Heavy").specifier = Sdf.SpecifierDef
    heavy.defaultPrim = "Heavy"
    heavy.Save()
    write_sheet_stage(folder / "layers" / "anim.usda")
    prop = Sdf.Layer.CreateNew(str(folder / "props" / "prop.usda"))
    Sdf.CreatePrimInLayer(prop, "/Prop").specifier = Sdf.SpecifierDef
    prop.defaultPrim = "Prop"
    prop.Save()
    clip = Sdf.Layer.CreateNew(str(folder / "clips" / "clip.usda"))
    Sdf.CreatePrimInLayer(clip, "/C").specifier = Sdf.SpecifierDef
    clip.Save()
    shot = folder / "shot.usda"
    shot.write_text("""#usda 1.0
(
    subLayers = [@./layers/anim.usda@]
    startTimeCode = 1
    endTimeCode = 4
)
def "Prop" (references = @./props/prop.usda@) {}
def "Heavy" (payload = @./props/heavy.usda@) {}
def Shader "Skin"
{
    asset inputs:file = @./tex/skin.png@
}
def "Clipped" (
    clips = {
        dictionary default = {
            asset[] assetPaths = [@./clips/clip.usda@]
            string primPath = "/C"
            double2[] active = [(1, 0)]
        }
    }
) {}
""")
    return shot


def _sublayers(path) -> list[str]:
    layer = Sdf.Layer.OpenAsAnonymous(str(path))
    return list(layer.subLayerPaths)


def _refused(capsys, argv, *needles):
    code = main(argv + ["--quiet", "--device", "cpu"])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.startswith("pyramid-warp: error: ") and "Traceback" not in err
    for needle in needles:
        assert needle in err, err
    return err


# ------------------------------------------------------------------------------------------------
# 1. no output may be the input, a file of its layer stack, or another output


def test_a_derived_preview_name_never_lands_on_the_input(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write_sheet_stage(tmp_path / "shot.usda")
    shutil.copy(tmp_path / "shot.usda", tmp_path / "take.preview.usda")
    before = _snapshot(tmp_path)
    # The repro: the preview derived from -o take.usdc is take.preview.usda, the input.
    _refused(capsys, ["deform", "take.preview.usda", "-o", "take.usdc"],
             "the preview take.preview.usda is the input take.preview.usda; it would be overwritten (named after "
             "-o; choose it with --preview PATH or skip it with --no-preview)")
    assert _snapshot(tmp_path) == before


@pytest.mark.parametrize("flag", ["-o", "--report", "--preview"])
def test_no_output_flag_may_name_the_input(tmp_path, capsys, monkeypatch, flag):
    monkeypatch.chdir(tmp_path)
    write_sheet_stage(tmp_path / "shot.usda")
    before = _snapshot(tmp_path)
    argv = {"-o": ["-o", "./shot.usda"],
            "--report": ["-o", "out.usdc", "--report", "shot.usda"],
            "--preview": ["-o", "out.usdc", "--preview", "../" + tmp_path.name + "/shot.usda"]}[flag]
    _refused(capsys, ["deform", "shot.usda", *argv], f"{flag} {Path(argv[-1])} is the input shot.usda")
    assert _snapshot(tmp_path) == before


STACK_FILES = [
    ("layers/anim.usda", "a layer of the layer stack of"),   # sublayer
    ("props/prop.usda", "a layer of the layer stack of"),    # reference
    ("props/heavy.usda", "a layer of the layer stack of"),   # payload
    ("clips/clip.usda", "a layer of the layer stack of"),    # value clip
    ("tex/skin.png", "an asset used by"),                    # texture
]


@pytest.mark.parametrize("flag, target, role", [(flag, target, role) for flag in ("-o", "--report")
                                                for target, role in STACK_FILES
                                                if flag == "--report" or target.endswith(".usda")])
def test_no_output_may_overwrite_a_file_of_the_layer_stack(tmp_path, capsys, target, role, flag):
    shot = _layered_shot(tmp_path)
    before = _snapshot(tmp_path)
    argv = ["-o", str(tmp_path / target)] if flag == "-o" else ["-o", str(tmp_path / "o.usdc"), "--report",
                                                                str(tmp_path / target)]
    _refused(capsys, ["deform", str(shot), *argv], f"{flag} {tmp_path / target} would overwrite",
             role, str(shot))
    assert _snapshot(tmp_path) == before


def test_no_output_may_overwrite_the_config_file(tmp_path, capsys):
    shot = write_sheet_stage(tmp_path / "shot.usda")
    config = tmp_path / "shot.toml"
    config.write_text("iterations = 5\n")
    before = _snapshot(tmp_path)
    _refused(capsys, ["deform", str(shot), "-o", str(tmp_path / "o.usdc"), "--config", str(config), "--report",
                      str(config)], f"--report {config} is the --config file {config}")
    assert _snapshot(tmp_path) == before


def test_links_to_the_input_are_the_input(tmp_path, capsys):
    """Compared by resolved path and inode, not by string: a symlink, a hard link and a symlinked
    folder all reach the input."""
    shot = write_sheet_stage(tmp_path / "shot.usda")
    os.link(shot, tmp_path / "hard.usda")
    os.symlink(shot, tmp_path / "soft.usda")
    os.symlink(tmp_path, tmp_path.parent / f"{tmp_path.name}-alias")
    alias = tmp_path.parent / f"{tmp_path.name}-alias"
    before = _snapshot(tmp_path)
    for output in (tmp_path / "hard.usda", tmp_path / "soft.usda", alias / "shot.usda"):
        _refused(capsys, ["deform", str(shot), "-o", str(output)], f"-o {output} is the input {shot}")
    # ... and the other way round: the input through a link, the output the real file
    _refused(capsys, ["deform", str(tmp_path / "hard.usda"), "-o", str(shot)], f"-o {shot} is the input")
    assert _snapshot(tmp_path) == before
    alias.unlink()


def test_two_outputs_may_not_be_one_file(tmp_path, capsys):
    shot = write_sheet_stage(tmp_path / "shot.usda")
    before = _snapshot(tmp_path)
    out = tmp_path / "out.usdc"
    _refused(capsys, ["deform", str(shot), "-o", str(out), "--report", str(out)],
             f"--report {out} and -o {out} are the same file")
    _refused(capsys, ["deform", str(shot), "-o", str(out), "--preview", str(tmp_path / "p.usda"),
                      "--report", str(tmp_path / "p.usda")], "--report", "and --preview", "are the same file")
    assert _snapshot(tmp_path) == before


def test_the_check_comes_before_the_input_is_read(tmp_path, capsys, monkeypatch):
    shot = write_sheet_stage(tmp_path / "shot.usda")
    from pyramid_warp.app import run_setup

    def never(*args, **kwargs):
        raise AssertionError("the stage was opened before the outputs were checked")

    monkeypatch.setattr(run_setup, "open_stage", never)
    _refused(capsys, ["deform", str(shot), "-o", str(shot)], "is the input")


def test_another_feature_registers_its_outputs_in_the_same_plan(tmp_path):
    """The plan is the one place where an output is added (saved solver states, say)."""
    shot = write_sheet_stage(tmp_path / "shot.usda")
    plan = outputs.OutputPlan()
    plan.add("-o", tmp_path / "out.usdc")
    state = plan.add("--save-state", tmp_path / "out.state.npz")
    with pytest.raises(ValueError, match="--save-state .* is the input"):
        bad = outputs.OutputPlan()
        bad.add("--save-state", shot)
        bad.check_inputs(outputs.input_files(shot))
    with pytest.raises(ValueError, match="--report .* and --save-state .* are the same file"):
        plan.add("--report", state)
    with plan:
        plan.write_bytes(state, b"state")
        assert not state.exists()
        plan.commit()
    assert state.read_bytes() == b"state"


# ------------------------------------------------------------------------------------------------
# 2. the delta holds only overs; the preview is [delta, input] and resolves from wherever it is


@pytest.mark.parametrize("where", ["deeper", "sibling"])
@pytest.mark.parametrize("how", ["sublayered", "referenced"])
def test_layered_inputs_compose_through_the_preview(tmp_path, how, where):
    inputs = tmp_path / "shot"
    inputs.mkdir()
    if how == "sublayered":
        shot = _layered_shot(inputs)
    else:
        (inputs / "assets").mkdir()
        write_sheet_stage(inputs / "assets" / "sheet.usda")
        shot = inputs / "shot.usda"
        shot.write_text('#usda 1.0\n(\n    startTimeCode = 1\n    endTimeCode = 4\n    defaultPrim = "World"\n)\n'
                        'def Xform "World" (references = @./assets/sheet.usda@</World>) {}\n')
    before = _snapshot(inputs)
    out_dir = inputs / "out" / "deep" / "er" if where == "deeper" else tmp_path / "elsewhere"
    out_dir.mkdir(parents=True)
    out = out_dir / "take.usdc"
    assert main(["deform", str(shot), "-o", str(out), "--mesh", "/World/Sheet", "--quiet", "--device", "cpu"]) == 0
    after = {k: v for k, v in _snapshot(inputs).items() if not k.startswith(str(out_dir))}
    assert after == before
    assert sorted(p.name for p in out_dir.iterdir()) == ["take.preview.usda", "take.usdc"]

    delta = Sdf.Layer.OpenAsAnonymous(str(out))
    assert list(delta.subLayerPaths) == []  # never the input's composition
    assert all(spec.specifier == Sdf.SpecifierOver for spec in delta.rootPrims)
    preview = out.with_name("take.preview.usda")
    paths = _sublayers(preview)
    assert paths == ["take.usdc", os.path.relpath(shot, out_dir)]  # [delta, input], relative to the preview

    # The preview shows the delta's points, not the input's: its strongest opinion is the delta's.
    composed = Usd.Stage.Open(str(preview))
    points = composed.GetPrimAtPath("/World/Sheet").GetAttribute("points")
    assert Path(points.GetPropertyStack(3.0)[0].layer.realPath) == out
    authored = np.array(delta.GetAttributeAtPath("/World/Sheet.points").GetInfo("timeSamples")[3.0])
    assert np.array_equal(np.array(points.Get(3.0)), authored)
    # The referenced/sublayered input still composes under it (its other prims are there).
    if how == "sublayered":
        assert composed.GetPrimAtPath("/Prop").IsValid()


def test_preview_paths_follow_the_folder_as_named_not_its_realpath(tmp_path):
    """A symlinked output folder (a shot tree linked into a work area): the preview's relative paths
    are computed from the folder as the user named it, so they resolve when opened through it."""
    work = tmp_path / "work"
    real = tmp_path / "storage" / "renders"
    work.mkdir()
    real.mkdir(parents=True)
    os.symlink(real, work / "renders")
    shot = write_sheet_stage(work / "shot.usda")
    out = work / "renders" / "take.usdc"
    assert main(["deform", str(shot), "-o", str(out), "--quiet", "--device", "cpu"]) == 0
    preview = work / "renders" / "take.preview.usda"
    assert _sublayers(preview) == ["take.usdc", "../shot.usda"]
    assert Usd.Stage.Open(str(preview)).GetPrimAtPath("/World/Sheet").IsValid()


def test_explicit_preview_path_and_no_preview(tmp_path):
    (tmp_path / "in").mkdir()
    (tmp_path / "views").mkdir()
    shot = write_sheet_stage(tmp_path / "in" / "shot.usda")
    out = tmp_path / "out.usdc"
    assert main(["deform", str(shot), "-o", str(out), "--preview", str(tmp_path / "views" / "look.usda"),
                 "--quiet", "--device", "cpu"]) == 0
    assert _sublayers(tmp_path / "views" / "look.usda") == ["../out.usdc",
                                                                                              "../in/shot.usda"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in", "out.usdc", "views"]
    out.unlink()
    assert main(["deform", str(shot), "-o", str(out), "--no-preview", "--quiet", "--device", "cpu"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in", "out.usdc", "views"]


# ------------------------------------------------------------------------------------------------
# 3. signals end a run with nothing partial left


@ON_EVERY_DEVICE
@pytest.mark.parametrize("name", ["SIGTERM", "SIGHUP", "SIGINT"])
def test_a_signal_mid_shot_leaves_nothing(tmp_path, name, device):
    signum = getattr(signal, name)
    frames = 3000  # far more than solve before the signal lands, even on a fast machine
    shot = scenes.write_arm_scene(tmp_path / "arm.usda", frames=frames)
    before = _snapshot(tmp_path)
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    env = checkout_env()
    process = subprocess.Popen(
        [sys.executable, "-m", "pyramid_warp", "deform", str(shot), "-o", str(out_dir / "arm.usdc"),
         "--report", str(out_dir / "arm.json"), "--device", device, "--save-every", "1"],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # Wait for solved frames and a saved partial layer: the run is mid-shot.
    deadline = time.monotonic() + 120
    lines = []
    while time.monotonic() < deadline:
        line = process.stderr.readline()
        lines.append(line)
        if line.startswith("frame ") and f"(5/{frames})" in line:
            break
        assert line or process.poll() is None, "".join(lines)
    assert any(p.name.endswith(".partial.usdc") for p in out_dir.iterdir())
    process.send_signal(signum)
    stdout, rest = process.communicate(timeout=60)
    err = "".join(lines) + rest
    assert process.returncode == 128 + signum, err
    last = err.rstrip("\n").splitlines()[-1]
    assert last == f"pyramid-warp: error: stopped by {name} (nothing was written)", err
    assert list(out_dir.iterdir()) == []
    assert _snapshot(tmp_path) == before


def test_signal_handling_ends_the_bar_line_first(tmp_path, capsys, monkeypatch):
    """On a terminal the bar has no newline; the error must start a line of its own."""
    from pyramid_warp.app.progress import Progress

    shot = write_sheet_stage(tmp_path / "shot.usda", frames=6)
    frame = Progress.frame

    def frame_then_signal(self, t, *args):
        frame(self, t, *args)
        if t == 3:
            os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(Progress, "frame", frame_then_signal)
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True, raising=False)
    code = main(["deform", str(shot), "-o", str(tmp_path / "out.usdc"), "--device", "cpu"])
    err = capsys.readouterr().err
    assert code == 128 + signal.SIGTERM
    assert "\x1b[K\npyramid-warp: error: stopped by SIGTERM (nothing was written)\n" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shot.usda"]
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # handlers restored after the run


@pytest.mark.parametrize("last_frame", [False, True], ids=["mid-shot", "last frame"])
def test_a_signal_whose_raise_python_drops_still_ends_the_run(tmp_path, capsys, monkeypatch, last_frame):
    """A signal handled inside a ``__del__`` (a Warp array freed mid-frame, as CI once caught with
    SIGHUP) has its exception printed and dropped by Python; the run must still stop with the
    signal's exit code and write nothing, on a later frame or, after the last one, before the
    outputs are committed."""
    from pyramid_warp.app.progress import Progress

    frames = 6
    shot = write_sheet_stage(tmp_path / "shot.usda", frames=frames)
    frame = Progress.frame

    class SignalsWhenFreed:
        def __del__(self):
            os.kill(os.getpid(), signal.SIGHUP)
            time.sleep(0.5)  # the handler runs here, inside __del__, and its raise is dropped

    def frame_then_signal(self, t, *args):
        frame(self, t, *args)
        if t == (frames if last_frame else 3):
            holder = SignalsWhenFreed()
            del holder

    dropped = []
    monkeypatch.setattr(Progress, "frame", frame_then_signal)
    monkeypatch.setattr(sys, "unraisablehook", lambda unraisable: dropped.append(unraisable.exc_type))
    code = main(["deform", str(shot), "-o", str(tmp_path / "out.usdc"), "--device", "cpu",
                 "--report", str(tmp_path / "out.json")])
    err = capsys.readouterr().err
    assert dropped == [RunInterrupted]  # Python did drop the handler's raise
    assert code == 128 + signal.SIGHUP, err
    assert err.rstrip("\n").splitlines()[-1] == "pyramid-warp: error: stopped by SIGHUP (nothing was written)"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shot.usda"]
    if not last_frame:  # stopped at the next frame, not after the whole shot
        assert "frame 4 " not in err and "frame 5 " not in err


@pytest.mark.parametrize("failure", ["SIGTERM", "disk full"])
def test_a_failure_inside_inline_authoring_leaves_nothing(tmp_path, capsys, monkeypatch, failure):
    """CUDA runs author on the frame loop's own thread (background_writer.InlineWriter): a signal or
    an error raised there, mid-shot, stops the run like one raised anywhere else.  Forced here on
    the CPU, where the thread writer is the default."""
    from pyramid_warp.app import background_writer, frame_loop
    from pyramid_warp.usd import writer as writer_module

    shot = write_sheet_stage(tmp_path / "shot.usda", frames=6)
    monkeypatch.setattr(frame_loop, "frame_writer",
                        lambda writer, meshes, device, authoring: background_writer.InlineWriter(writer, meshes, device))
    write = writer_module.DeltaLayerWriter.write
    authored = []

    def write_then_fail(self, path, t, *args, **kwargs):
        assert threading.current_thread() is threading.main_thread()
        write(self, path, t, *args, **kwargs)
        authored.append(t)
        if t == 3:
            if failure == "SIGTERM":
                os.kill(os.getpid(), signal.SIGTERM)
            else:
                raise OSError(28, "No space left on device", str(tmp_path / "out.usdc"))

    monkeypatch.setattr(writer_module.DeltaLayerWriter, "write", write_then_fail)
    code = main(["deform", str(shot), "-o", str(tmp_path / "out.usdc"), "--device", "cpu", "--save-every", "1",
                 "--report", str(tmp_path / "out.json")])
    err = capsys.readouterr().err
    if failure == "SIGTERM":
        assert code == 128 + signal.SIGTERM, err
        assert err.rstrip("\n").splitlines()[-1] == "pyramid-warp: error: stopped by SIGTERM (nothing was written)"
    else:
        assert code == 1 and f"no space left on the filesystem of {tmp_path} while writing -o" in err, err
    assert authored == [1.0, 2.0, 3.0]  # stopped mid-shot, where it failed
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shot.usda"]


# ------------------------------------------------------------------------------------------------
# 4. what can be known up front fails up front; a failing run leaves none of its outputs


@pytest.mark.parametrize("case", ["report folder cannot be made", "report folder is a file", "report is a folder",
                                  "output through a file", "preview folder cannot be made"])
def test_unwritable_paths_fail_before_the_first_frame(tmp_path, capsys, monkeypatch, case):
    monkeypatch.chdir(tmp_path)
    write_sheet_stage(tmp_path / "shot.usda")
    (tmp_path / "good.usda").write_text("#usda 1.0\n")
    (tmp_path / "reports").mkdir()
    argv, needle = {
        "report folder cannot be made": (["-o", "o.usdc", "--report", "locked/nope/r.json"],
                                         "--report locked/nope/r.json: cannot create folder "
                                         + str(tmp_path / "locked" / "nope") + " (Permission denied)"),
        "report folder is a file": (["-o", "o.usdc", "--report", "good.usda/r.json"],
                                    "--report good.usda/r.json: " + str(tmp_path / "good.usda") + " is a file"),
        "report is a folder": (["-o", "o.usdc", "--report", "reports"], "--report reports is a folder"),
        "output through a file": (["-o", "good.usda/a.usdc"], "is a file, not a folder"),
        "preview folder cannot be made": (["-o", "o.usdc", "--preview", "locked/views/p.usda"],
                                          "--preview locked/views/p.usda: cannot create folder"),
    }[case]
    (tmp_path / "locked").mkdir()
    real_mkdir = Path.mkdir

    def mkdir(self, *args, **kwargs):
        if self.parent == tmp_path / "locked":
            raise PermissionError(13, "Permission denied")
        return real_mkdir(self, *args, **kwargs)

    monkeypatch.setattr(Path, "mkdir", mkdir)
    before = _snapshot(tmp_path)
    from pyramid_warp.app import run_setup

    monkeypatch.setattr(run_setup, "SkinJob", None)  # nothing may be bound or solved
    _refused(capsys, ["deform", "shot.usda", *argv], needle)
    assert _snapshot(tmp_path) == before


def test_a_folder_that_refuses_new_files_is_found_up_front(tmp_path, capsys, monkeypatch):
    shot = write_sheet_stage(tmp_path / "shot.usda")
    locked = tmp_path / "locked"
    locked.mkdir()
    real_mkstemp = outputs.tempfile.mkstemp

    def mkstemp(*args, dir=None, **kwargs):
        if dir is not None and Path(dir) == locked:
            raise PermissionError(13, "Permission denied")
        return real_mkstemp(*args, dir=dir, **kwargs)

    monkeypatch.setattr(outputs.tempfile, "mkstemp", mkstemp)
    before = _snapshot(tmp_path)
    _refused(capsys, ["deform", str(shot), "-o", str(tmp_path / "o.usdc"), "--report", str(locked / "r.json")],
             f"--report {locked / 'r.json'}: cannot write in folder {locked} (Permission denied)")
    assert _snapshot(tmp_path) == before


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_folder_is_found_up_front(tmp_path, capsys):
    shot = write_sheet_stage(tmp_path / "shot.usda")
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    try:
        _refused(capsys, ["deform", str(shot), "-o", str(tmp_path / "o.usdc"), "--report", str(locked / "r.json")],
                 "cannot write in folder")
    finally:
        locked.chmod(0o755)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["locked", "shot.usda"]


def test_a_failure_while_writing_the_report_leaves_no_output(tmp_path, capsys, monkeypatch):
    """The report is the last file written: when it fails, the layer and preview go too."""
    shot = write_sheet_stage(tmp_path / "shot.usda")
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    write_bytes = outputs.OutputPlan.write_bytes

    def full_disk(self, path, data):
        temp = write_bytes(self, path, data[:10])
        raise OSError(28, "No space left on device", str(temp))

    monkeypatch.setattr(outputs.OutputPlan, "write_bytes", full_disk)
    code = main(["deform", str(shot), "-o", str(out_dir / "o.usdc"), "--report", str(out_dir / "r.json"),
                 "--quiet", "--device", "cpu"])
    err = capsys.readouterr().err
    assert code == 1 and f"no space left on the filesystem of {out_dir} while writing --report {out_dir / 'r.json'}" in err
    assert ".partial" not in err  # the user's path, not the hidden temporary
    assert list(out_dir.iterdir()) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "shot.usda"]


def test_a_bad_frame_mid_shot_leaves_no_output(tmp_path, capsys):
    (tmp_path / "in").mkdir()
    shot = write_sheet_stage(tmp_path / "in" / "shot.usda", nan_at=3)
    before = _snapshot(tmp_path)
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    code = main(["deform", str(shot), "-o", str(out_dir / "o.usdc"), "--report", str(out_dir / "r.json"),
                 "--save-every", "1", "--quiet", "--device", "cpu"])
    assert code == 2 and "frame 3: vertex 7 is not finite" in capsys.readouterr().err
    assert list(out_dir.iterdir()) == []
    assert _snapshot(tmp_path) == before
