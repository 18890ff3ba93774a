"""USD authoring by several writer processes (app/writer_pool.py): the output composes to the
single writer's samples bit for bit (points, extent, velocities, at and between the written times),
is valid USD, and a failing, killed or interrupted run leaves nothing and no process behind."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pxr import Sdf, Usd
from test_writer_process import (children_of, hand_over_in_place, handed_while_stopped, kill_a_writer_after_frame,
                                 page_lock_warnings, refuse_page_locking_over, state_of)
from usd_test_helpers import checkout_env, file_hash, layer_samples, validation_errors, write_sheet_stage

from pyramid_warp import scenes
from pyramid_warp.app import writer_pool, writer_process
from pyramid_warp.app.frame_loop import deform
from pyramid_warp.app.options import DeformOptions
from pyramid_warp.app.outputs import OutputPlan
from pyramid_warp.app.writer_pool import BLOCK_FRAMES, WriterPool, frame_recipients, writer_count
from pyramid_warp.cli import main
from pyramid_warp.errors import InputError
from pyramid_warp.usd.stage import open_stage, read_stage_metrics
from pyramid_warp.usd.writer import DeltaLayerWriter, MeshOutput

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"),
                                reason="writer processes are POSIX only; these tests watch them through /proc")

MESH = "/Arm/Body"
FRAMES = 30  # four blocks: three writers, one of them authoring two blocks


@pytest.fixture(scope="module")
def arm(tmp_path_factory):
    return scenes.write_arm_scene(tmp_path_factory.mktemp("arm") / "arm.usda", frames=FRAMES)


@pytest.fixture(scope="module")
def long_shot(tmp_path_factory):
    """A shot long enough to be stopped in the middle."""
    return scenes.write_arm_scene(tmp_path_factory.mktemp("long") / "arm.usda", frames=3000)


def composed(preview: Path, name: str, times, mesh: str = MESH) -> dict[float, bytes]:
    stage = Usd.Stage.Open(str(preview))
    attr = stage.GetPrimAtPath(mesh).GetAttribute(name)
    return {t: np.asarray(attr.Get(t)).tobytes() for t in times}


def every_quarter_frame() -> list[float]:
    return [1.0 + 0.25 * k for k in range(4 * (FRAMES - 1) + 1)]


@pytest.mark.parametrize("velocities", [True, False])
def test_three_writers_compose_to_the_single_writers_samples(arm, tmp_path, velocities):
    settings = {} if velocities else {"write_velocities": False}
    reports = {n: deform(DeformOptions(input=arm, output=tmp_path / f"w{n}" / "out.usdc", device="cpu", writers=n,
                                       settings=settings)) for n in (1, 3)}
    assert reports[1]["summary"]["writers"] == 1 and reports[3]["summary"]["writers"] == 3
    assert reports[3]["summary"]["authoring"] == "process" and "clip_layers" not in reports[1]
    previews = {n: Path(report["preview"]) for n, report in reports.items()}
    names = ["points", "extent"] + (["velocities"] if velocities else [])
    for name in names:
        single, pooled = (composed(previews[n], name, every_quarter_frame()) for n in (1, 3))
        assert [t for t in single if single[t] != pooled[t]] == []
        stages = [Usd.Stage.Open(str(previews[n])) for n in (1, 3)]
        samples = [stage.GetPrimAtPath(MESH).GetAttribute(name).GetTimeSamples() for stage in stages]
        assert samples[0] == samples[1] == [float(t) for t in range(1, FRAMES + 1)]
    pooled_stage = Usd.Stage.Open(str(previews[3]))
    assert bool(pooled_stage.GetPrimAtPath(MESH).GetAttribute("velocities").GetTimeSamples()) == velocities
    # What lies beside the output, and how the delta reads it.
    folder = tmp_path / "w3"
    assert sorted(p.name for p in folder.iterdir()) == [
        "out.clip1.usdc", "out.clip2.usdc", "out.clip3.usdc", "out.manifest.usda", "out.preview.usda", "out.usdc"]
    delta = Sdf.Layer.FindOrOpen(str(folder / "out.usdc"))
    clips = delta.GetPrimAtPath("/Arm").GetInfo("clips")["default"]
    assert [path.path for path in clips["assetPaths"]] == ["out.clip1.usdc", "out.clip2.usdc", "out.clip3.usdc"]
    assert [tuple(pair) for pair in clips["active"]] == [(1.0, 0.0), (9.0, 1.0), (17.0, 2.0), (25.0, 0.0)]
    assert (delta.startTimeCode, delta.endTimeCode) == (1.0, float(FRAMES))
    assert validation_errors(Usd.Stage.Open(str(folder / "out.usdc"))) == []
    assert validation_errors(pooled_stage) == validation_errors(Usd.Stage.Open(str(previews[1])))
    assert reports[3]["summary"]["output_bytes"] == sum(
        (folder / name).stat().st_size for name in ("out.usdc", "out.clip1.usdc", "out.clip2.usdc",
                                                     "out.clip3.usdc", "out.manifest.usda"))


def test_a_pools_ring_the_driver_will_not_page_lock_warns_once_and_fewer_writers_fit(arm, tmp_path, monkeypatch):
    single = deform(DeformOptions(input=arm, output=tmp_path / "w1" / "out.usdc", device="cpu", writers=1))
    asked = refuse_page_locking_over(monkeypatch, 0)
    pooled = deform(DeformOptions(input=arm, output=tmp_path / "w3" / "out.usdc", device="cpu", writers=3))
    (warning,) = page_lock_warnings(pooled)  # one ring, one warning
    assert "fewer --writers" in warning
    for name in ("points", "extent"):  # every frame arrived
        assert composed(Path(pooled["preview"]), name, every_quarter_frame()) == composed(
            Path(single["preview"]), name, every_quarter_frame())
    refuse_page_locking_over(monkeypatch, asked[-1] - 1)  # lockable memory just short of three writers' ring
    fewer = deform(DeformOptions(input=arm, output=tmp_path / "w2" / "out.usdc", device="cpu", writers=2))
    assert fewer["summary"]["writers"] == 2 and page_lock_warnings(fewer) == []


def test_every_frame_goes_to_its_blocks_writer_and_the_neighbours_velocities_need():
    frames, writers = 4 * BLOCK_FRAMES + 3, 3
    handed = {w: [] for w in range(writers)}
    for i in range(frames):
        for writer, author, begins in frame_recipients(i, frames, writers, velocities=True):
            handed[writer].append((i, author, begins))
    blocks = [range(b * BLOCK_FRAMES, min((b + 1) * BLOCK_FRAMES, frames))
              for b in range((frames - 1) // BLOCK_FRAMES + 1)]
    for b, block in enumerate(blocks):
        expected = ([(block[0] - 1, False, True)] if b else [])  # the frame before, for the first velocity
        expected += [(i, True, not expected and i == block[0]) for i in block]
        if b + 1 < len(blocks):  # the frame after, for the last velocity
            expected += [(block[-1] + 1, False, False)]
        got = handed[b % writers]
        assert got[:len(expected)] == expected, b
        handed[b % writers] = got[len(expected):]
    assert handed == {w: [] for w in range(writers)}
    # Without velocities, each frame goes to its block's writer only.
    assert [frame_recipients(i, frames, writers, velocities=False) for i in range(frames)] == [
        [((i // BLOCK_FRAMES) % writers, True, i % BLOCK_FRAMES == 0)] for i in range(frames)]


def test_the_automatic_writer_count():
    assert writer_count(None, "process", 49_999, 240, cores=16) == 1
    assert writer_count(None, "process", 100_000, 240, cores=16) == 2
    assert writer_count(None, "process", 1_000_000, 240, cores=16) == 8
    assert writer_count(None, "process", 1_000_000, 240, cores=6) == 4  # two cores for the frame loop
    assert writer_count(None, "process", 1_000_000, 20, cores=16) == 3  # no more writers than blocks
    assert writer_count(None, "thread", 1_000_000, 240, cores=16) == 1
    assert writer_count(None, "process", 1_000_000, 240, "a --chunk run writes one chunk layer", cores=16) == 1
    assert writer_count(4, "process", 10, 240) == 4 and writer_count(4, "process", 10, 12) == 2
    with pytest.raises(InputError, match="--writers 3: a --chunk run writes one chunk layer; use --writers 1"):
        writer_count(3, "process", 10, 240, "a --chunk run writes one chunk layer")
    with pytest.raises(InputError, match="--writers 2: .* authoring 'thread' runs in this one"):
        writer_count(2, "thread", 10, 240)


def test_several_writers_refused_for_a_dynamic_shot_saving_its_state(arm, tmp_path, capsys):
    code = main(["deform", str(arm), "-o", str(tmp_path / "out.usdc"), "--device", "cpu", "--writers", "2",
                 "--dynamics"])
    err = capsys.readouterr().err
    assert code == 2 and "--writers 2: a dynamic shot saving its state (--state-every) writes one layer" in err
    assert list(tmp_path.iterdir()) == []


def test_an_error_in_one_writer_comes_back_with_its_traceback_and_leaves_nothing(arm, tmp_path):
    pool, plan, count = start_pool(arm, tmp_path / "out.usdc", 2, 20)
    points = np.zeros((count, 3), np.float32)
    with plan, pool:
        for t in range(1, BLOCK_FRAMES + 2):  # into the second writer's block
            pool.write(Sdf.Path(MESH), float(t), points)
            pool.end_frame(float(t))
        pool.write(Sdf.Path(MESH), 0.5, points)  # before its last frame: the second writer refuses it
        with pytest.raises(writer_process.WriterProcessError, match="ValueError: .* written after") as caught:
            pool.end_frame(0.5)
            pool.flush()
    assert "in write" in str(caught.value.__cause__)  # the writer's own traceback
    assert all(writer._process.poll() is not None for writer in pool._writers)
    assert list(tmp_path.iterdir()) == []


def test_a_frame_two_writers_are_handed_keeps_its_slot_until_both_have_authored_it(arm, tmp_path, monkeypatch):
    """A block's last frame goes to the next block's writer too, for its first velocity, from the
    same slot of the one ring: with that writer stopped, the frame loop waits rather than refill the
    slot under it, and the composed samples are the single writer's."""
    stage = open_stage(arm)
    count = len(stage.GetPrimAtPath(MESH).GetAttribute("points").Get())
    monkeypatch.setattr(writer_pool, "POOL_RING_BYTES", 3 * (count + 2) * 12)  # a ring of 3 slots
    frames = 2 * BLOCK_FRAMES
    pool, plan, _ = start_pool(arm, tmp_path / "pool" / "out.usdc", 2, frames)
    handed = []

    def points_at(t):  # a different shape each frame: the velocities tell the frames apart
        return (np.arange(count * 3, dtype=np.float32).reshape(count, 3) * np.float32(0.01) * np.float32(t * t))

    def hand_over(times):
        hand_over_in_place(pool, times, points_at, handed)

    second = pool._writers[1]._process.pid  # block 2's writer, also handed frame 8
    with plan, pool:
        hand_over(range(1, BLOCK_FRAMES))
        pool.flush()
        # Frame 11 would take frame 8's slot, which the stopped writer has not read yet.
        assert (handed_while_stopped(second, hand_over, range(BLOCK_FRAMES, frames + 1), handed)
                == list(range(1, BLOCK_FRAMES + 3)))
        assert handed == list(range(1, frames + 1))
        pool.finish()
        plan.commit()
    single_plan = OutputPlan()
    single_plan.add("-o", tmp_path / "single.usdc")
    with single_plan:
        single = DeltaLayerWriter(tmp_path / "single.usdc", arm, stage.GetRootLayer(), read_stage_metrics(stage),
                                  [MeshOutput(path=Sdf.Path(MESH), skinned=True)], single_plan)
        for t in range(1, frames + 1):
            single.write(Sdf.Path(MESH), float(t), points_at(t))
            single.end_frame(float(t))
        single.finish()
        single_plan.commit()
    expected = layer_samples(tmp_path / "single.usdc")
    pooled_stage = Usd.Stage.Open(str(tmp_path / "pool" / "out.usdc"))
    pooled = pooled_stage.GetPrimAtPath(MESH)
    for name in ("points", "velocities"):
        attr = pooled.GetAttribute(name)
        assert [t for t in range(1, frames + 1)
                if np.asarray(attr.Get(float(t))).tobytes() != expected[(f"{MESH}.{name}", float(t))]] == []


def test_a_stopped_writer_holds_only_its_own_frames_slots(arm, tmp_path, monkeypatch):
    """Writers author out of order: with the first writer stopped on a frame, the frame loop goes
    on handing the next block to the second through the ring's other slots, refilling none under
    the stopped writer."""
    stage = open_stage(arm)
    count = len(stage.GetPrimAtPath(MESH).GetAttribute("points").Get())
    monkeypatch.setattr(writer_pool, "POOL_RING_BYTES", 3 * (count + 2) * 12)  # a ring of 3 slots
    frames = 2 * BLOCK_FRAMES
    pool, plan, _ = start_pool(arm, tmp_path / "out.usdc", 2, frames, velocities=False)
    handed = []

    def points_at(t):
        return np.arange(count * 3, dtype=np.float32).reshape(count, 3) * np.float32(t)

    def hand_over(times):
        hand_over_in_place(pool, times, points_at, handed)

    first = pool._writers[0]._process.pid  # block 1's writer
    with plan, pool:
        hand_over(range(1, BLOCK_FRAMES))
        pool.flush()
        os.kill(first, signal.SIGSTOP)
        try:
            hand_over([BLOCK_FRAMES])  # block 1's last frame, which the stopped writer holds on to
            producer = threading.Thread(target=hand_over, args=(range(BLOCK_FRAMES + 1, frames + 1),))
            producer.start()
            producer.join(timeout=30)
            assert handed == list(range(1, frames + 1))  # block 2 went by in the other two slots
        finally:
            os.kill(first, signal.SIGCONT)
        pool.finish()
        plan.commit()
    pooled_stage = Usd.Stage.Open(str(tmp_path / "out.usdc"))
    attr = pooled_stage.GetPrimAtPath(MESH).GetAttribute("points")
    assert [t for t in range(1, frames + 1) if np.asarray(attr.Get(float(t))).tobytes() != points_at(t).tobytes()] == []


def start_pool(arm: Path, output: Path, writers: int, frames: int, velocities: bool = True):
    """A WriterPool of ``writers`` over the arm's skin, opened for ``frames`` frames, with its plan
    and the skin's point count."""
    stage = open_stage(arm)
    count = len(stage.GetPrimAtPath(MESH).GetAttribute("points").Get())
    plan = OutputPlan()
    plan.add("-o", output)
    writer_pool.register_pool_outputs(plan, output, writers)
    pool = WriterPool(writer_process.WriterProcess(), writers)
    pool.open(output, arm, stage.GetRootLayer(), read_stage_metrics(stage),
              [MeshOutput(path=Sdf.Path(MESH), skinned=True, velocities=velocities)], {Sdf.Path(MESH): count}, plan,
              frames=frames, device="cpu", frames_in_flight=1)
    return pool, plan, count


def test_a_parent_that_dies_takes_every_writer_with_it(arm, tmp_path):
    script = textwrap.dedent(f"""
        import os, signal, sys
        import numpy as np
        from pathlib import Path
        from pxr import Sdf
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from test_writer_pool import MESH, start_pool
        pool, plan, count = start_pool(Path({str(arm)!r}), Path({str(tmp_path / "out.usdc")!r}), 3, 30)
        for t in range(1, 20):  # every writer has a block
            pool.write(Sdf.Path(MESH), float(t), np.zeros((count, 3), np.float32))
            pool.end_frame(float(t))
        pool.flush()
        print(*[writer._process.pid for writer in pool._writers], flush=True)
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    parent = subprocess.run([sys.executable, "-c", script], env=checkout_env(), capture_output=True, text=True,
                            timeout=120)
    assert parent.returncode == -signal.SIGKILL, parent.stderr
    children = [int(pid) for pid in parent.stdout.splitlines()[-1].split()]  # after Warp's start-up lines
    assert len(children) == 3
    deadline = time.monotonic() + 30
    while any(state_of(child) not in (None, "Z") for child in children) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert all(state_of(child) in (None, "Z") for child in children)


def test_a_writer_killed_mid_shot_fails_the_run_keeping_the_previous_output(arm, tmp_path, capsys, monkeypatch):
    out = tmp_path / "out"
    out.mkdir()
    assert main(["deform", str(arm), "-o", str(out / "arm.usdc"), "--device", "cpu", "--writers", "3",
                 "--report", str(tmp_path / "report.json")]) == 0
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["clip_layers"] == [str(out / f"arm.clip{k}.usdc") for k in (1, 2, 3)]
    assert report["clip_manifest"] == str(out / "arm.manifest.usda") and report["summary"]["writers"] == 3
    said = capsys.readouterr()
    assert "USD authoring by 3 writer processes, into the value-clip layers arm.clip1.usdc to arm.clip3.usdc" in said.err
    assert ("its samples, by 3 writer processes, are in the value-clip layers arm.clip1.usdc to arm.clip3.usdc "
            "and arm.manifest.usda beside it") in said.out
    before = {path.name: file_hash(path) for path in out.iterdir()}
    started = kill_a_writer_after_frame(monkeypatch, BLOCK_FRAMES + 2, 1)
    code = main(["deform", str(arm), "-o", str(out / "arm.usdc"), "--device", "cpu", "--writers", "3"])
    err = capsys.readouterr().err
    assert code == 1, err
    assert "the USD writer process exited (code -9) before the run ended" in err
    assert {path.name: file_hash(path) for path in out.iterdir()} == before
    assert len(started) == 3 and all(state_of(writer._process.pid) is None for writer in started)  # all reaped


def test_fewer_writers_remove_the_clip_layers_the_earlier_run_left(arm, tmp_path):
    output = tmp_path / "out.usdc"
    keep = tmp_path / "out.clip9.usdc"  # a user's file of the same pattern, not a clip layer of ours
    Sdf.Layer.CreateNew(str(keep)).Save()
    deform(DeformOptions(input=arm, output=output, device="cpu", writers=3, write_preview=False))
    deform(DeformOptions(input=arm, output=output, device="cpu", writers=2, write_preview=False))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.clip1.usdc", "out.clip2.usdc", "out.clip9.usdc",
                                                         "out.manifest.usda", "out.usdc"]
    deform(DeformOptions(input=arm, output=output, device="cpu", writers=1, write_preview=False))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.clip9.usdc", "out.usdc"]
    assert not Sdf.Layer.FindOrOpen(str(output)).GetPrimAtPath("/Arm").HasInfo("clips")


def test_ctrl_c_mid_shot_stops_every_writer_and_leaves_nothing(long_shot, tmp_path):
    """Ctrl-C as a terminal sends it: SIGINT to the whole foreground process group.  The writers, in
    sessions of their own, do not get it; the run stops them (SIGTERM to the run alone is
    test_writer_process's case, the same path)."""
    out = tmp_path / "out"
    out.mkdir()
    process = subprocess.Popen(
        [sys.executable, "-m", "pyramid_warp", "deform", str(long_shot), "-o", str(out / "arm.usdc"), "--device", "cpu",
         "--save-every", "1", "--writers", "3"],
        env=checkout_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    lines = []
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        line = process.stderr.readline()
        lines.append(line)
        if line.startswith("frame ") and f"({BLOCK_FRAMES * 2 + 2}/3000)" in line:  # every writer has frames
            break
        assert line or process.poll() is None, "".join(lines)
    children = children_of(process.pid)
    assert len(children) == 3
    os.killpg(process.pid, signal.SIGINT)
    _, rest = process.communicate(timeout=60)
    err = "".join(lines) + rest
    assert process.returncode == 128 + signal.SIGINT, err
    assert err.rstrip("\n").splitlines()[-1] == "pyramid-warp: error: stopped by SIGINT (nothing was written)"
    assert list(out.iterdir()) == []
    assert all(state_of(child) is None for child in children)


def test_a_mesh_defined_in_a_variant_composes_the_same_through_the_clips(tmp_path):
    """The delta's overs live inside the variant that defines the mesh; the clips carry them there
    too (on a sub-frame grid: 25 frames, four blocks)."""
    from usd_production_scenes import write_variant_scene

    scene = write_variant_scene(tmp_path / "variants.usda")
    previews = [Path(deform(DeformOptions(input=scene, output=tmp_path / f"w{n}" / "out.usdc", device="cpu",
                                          writers=n, frames="1:4x0.125"))["preview"]) for n in (1, 2)]
    times = [1.0 + k / 16 for k in range(49)]
    for name in ("points", "extent", "velocities"):
        single, pooled = (composed(preview, name, times, "/Char/Body") for preview in previews)
        assert [t for t in times if single[t] != pooled[t]] == [], name
    assert Sdf.Layer.FindOrOpen(str(tmp_path / "w2" / "out.usdc")).GetPrimAtPath("/Char").HasInfo("clips")


def test_a_clip_layer_that_would_overwrite_the_input_is_refused_before_solving(tmp_path, capsys):
    source = scenes.write_arm_scene(tmp_path / "shot.clip2.usdc", frames=FRAMES)
    before = file_hash(source)
    code = main(["deform", str(source), "-o", str(tmp_path / "shot.usdc"), "--device", "cpu", "--writers", "3"])
    err = capsys.readouterr().err
    assert code == 2 and f"writer 2's clip layer {tmp_path / 'shot.clip2.usdc'} is the input" in err, err
    assert file_hash(source) == before and sorted(p.name for p in tmp_path.iterdir()) == ["shot.clip2.usdc"]


def test_two_meshes_one_without_velocities_compose_the_same_with_edge_block_sizes(tmp_path):
    """Every mesh of a frame goes to the same writers; a mesh with its velocities off ignores the
    frames handed over for the other's; a last block of one frame, and a shot of whole blocks."""
    from pxr import UsdGeom, Vt

    source = write_sheet_stage(tmp_path / "sheet.usda", frames=2 * BLOCK_FRAMES + 1)
    stage = Usd.Stage.Open(str(source))
    first = stage.GetPrimAtPath("/World/Sheet")
    second = UsdGeom.Mesh.Define(stage, "/World/Other")
    for name in ("faceVertexCounts", "faceVertexIndices"):
        second.GetPrim().CreateAttribute(name, Sdf.ValueTypeNames.IntArray).Set(first.GetAttribute(name).Get())
    second.GetPrim().CreateAttribute("pyramid:role", Sdf.ValueTypeNames.String, custom=True).Set("skin")
    second.GetPrim().CreateAttribute("pyramid:writeVelocities", Sdf.ValueTypeNames.Bool, custom=True).Set(False)
    points = first.GetAttribute("points")
    for t in points.GetTimeSamples():
        lifted = np.asarray(points.Get(t), np.float32) * np.float32(1.0 + 0.01 * t) + np.float32(3.0)
        second.CreatePointsAttr().Set(Vt.Vec3fArray.FromNumpy(lifted), t)
    stage.GetRootLayer().Save()
    for frames in (f"1:{2 * BLOCK_FRAMES + 1}", f"1:{2 * BLOCK_FRAMES}"):
        folder = tmp_path / frames.replace(":", "-")
        previews = [Path(deform(DeformOptions(input=source, output=folder / f"w{n}" / "out.usdc", device="cpu",
                                              writers=n, frames=frames))["preview"]) for n in (1, 2)]
        assert (folder / "w2" / "out.clip2.usdc").is_file()
        last = float(frames.split(":")[1])
        times = [1.0 + k / 4 for k in range(int(4 * (last - 1)) + 1)]
        for mesh, names in (("/World/Sheet", ("points", "extent", "velocities")),
                            ("/World/Other", ("points", "extent"))):
            for name in names:
                single, pooled = (composed(preview, name, times, mesh) for preview in previews)
                assert [t for t in times if single[t] != pooled[t]] == [], (frames, mesh, name)
        pooled_stage = Usd.Stage.Open(str(previews[1]))
        assert not pooled_stage.GetPrimAtPath("/World/Other").GetAttribute("velocities").GetTimeSamples()


def test_a_shot_shorter_than_the_writers_blocks_says_how_many_writers_it_got(tmp_path, capsys):
    short = scenes.write_arm_scene(tmp_path / "short.usda", frames=12)
    out = tmp_path / "out" / "out.usdc"
    assert main(["deform", str(short), "-o", str(out), "--device", "cpu", "--writers", "3", "--no-preview"]) == 0
    err = capsys.readouterr().err
    assert "--writers 3: the 12 written frame(s) make 2 block(s) of 8, so 2 writer(s) author them" in err
    assert sorted(p.name for p in out.parent.iterdir()) == [
        "out.clip1.usdc", "out.clip2.usdc", "out.manifest.usda", "out.usdc"]
