"""USD authoring in a writer process: the parent never authors, a stopped child holds the frame
loop back after its ring fills, and a child that dies, or a parent that dies, loses nothing silently
and leaves no process behind."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import warp as wp
from pxr import Sdf
from usd_test_helpers import checkout_env, layer_samples

from pyramid_warp import scenes
from pyramid_warp.app import frame_ring, writer_process
from pyramid_warp.app.frame_loop import deform
from pyramid_warp.app.options import DeformOptions
from pyramid_warp.app.outputs import OutputPlan
from pyramid_warp.app.progress import Progress
from pyramid_warp.cli import main
from pyramid_warp.usd.stage import open_stage, read_stage_metrics
from pyramid_warp.usd.writer import DeltaLayerWriter, MeshOutput

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"),
                                reason="these tests watch processes through Linux's /proc")

MESH = Sdf.Path("/Arm/Body")


@pytest.fixture
def arm(tmp_path):
    return scenes.write_arm_scene(tmp_path / "arm.usda", frames=12)


def start_writer(arm: Path, output: Path, count: int, depth: int = 2):
    """A WriterProcess for ``count`` points of the arm's skin, with its plan."""
    stage = open_stage(arm)
    plan = OutputPlan()
    plan.add("-o", output)
    writer = writer_process.WriterProcess().open(output, arm, stage.GetRootLayer(), read_stage_metrics(stage),
                                                 [MeshOutput(path=MESH, skinned=True)], {MESH: count}, plan,
                                                 save_every=1, depth=depth, device="cpu",
                                                 frames_in_flight=1)
    return writer, plan


def frame_points(t: int, count: int) -> np.ndarray:
    return (np.arange(count * 3, dtype=np.float32).reshape(count, 3) + t) * np.float32(0.01)


def state_of(pid: int) -> str | None:
    """The process's state letter from /proc (None: gone; "Z": exited, not yet reaped)."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return None
    return text.rsplit(")", 1)[1].split()[0]


def children_of(pid: int) -> list[int]:
    """The live processes whose parent is ``pid`` (from every /proc/N/stat: the kernel's own
    children list needs an option not every kernel is built with)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (FileNotFoundError, ProcessLookupError):
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            found.append(int(stat.parent.name))
    return found


def hand_over_in_place(writer, times, points_at, handed: list) -> None:
    """Hand frames ``times`` of the arm's skin to ``writer`` (a WriterProcess or a WriterPool),
    filled in place in its ring: the points ``points_at(t)`` and their extent; each time joins
    ``handed`` once it is handed over."""
    for t in times:
        points = points_at(t)
        frame = writer.frame_buffer(MESH)
        frame.points()[:] = points
        frame.extent()[:] = [points.min(axis=0), points.max(axis=0)]
        writer.write(MESH, float(t), frame)
        writer.end_frame(float(t))
        handed.append(t)


def handed_while_stopped(pid: int, hand_over, times, handed: list) -> list:
    """What ``hand_over(times)``, run on a thread while process ``pid`` is stopped, has handed over
    after a second; the process is resumed and the thread has finished when this returns."""
    os.kill(pid, signal.SIGSTOP)
    try:
        producer = threading.Thread(target=hand_over, args=(times,))
        producer.start()
        time.sleep(1.0)
        before = list(handed)
    finally:
        os.kill(pid, signal.SIGCONT)
    producer.join(timeout=60)
    return before


def test_the_shot_is_authored_in_the_child_only(arm, tmp_path, monkeypatch):
    authored_here = []
    write = DeltaLayerWriter.write
    monkeypatch.setattr(DeltaLayerWriter, "write", lambda self, *a, **k: (authored_here.append(a[1]), write(self, *a, **k)))
    report = deform(DeformOptions(input=arm, output=tmp_path / "out.usdc", device="cpu", authoring="process"))
    assert report["summary"]["authoring"] == "process" and report["summary"]["authoring_s"] > 0.0
    # What follows the last frame (the child's last frames and its save) is part of the loop's write time.
    assert 0.0 < report["summary"]["write_finish_s"] <= report["summary"]["write_s"]
    assert authored_here == []
    samples = layer_samples(report["output"])
    assert sorted(t for (attr, t) in samples if attr == f"{MESH}.points") == [float(t) for t in range(1, 13)]


def test_a_stopped_child_holds_the_frame_loop_back_after_its_ring(arm, tmp_path):
    count, depth = 50, 2
    writer, plan = start_writer(arm, tmp_path / "out.usdc", count, depth)
    handed = []

    def hand_over(frames):
        for t in frames:
            writer.write(MESH, float(t), frame_points(t, count))
            writer.end_frame(float(t))
            handed.append(t)

    with plan:
        hand_over([1])
        writer.flush()  # frame 1 authored: the stop below lands on a child that is serving
        # depth + 1 slots: the frames in them are handed over, the next one waits for a slot.
        assert handed_while_stopped(writer._process.pid, hand_over, range(2, 10), handed) == [1, 2, 3, 4]
        assert handed == list(range(1, 10))
        writer.finish()
        plan.commit()
    samples = layer_samples(tmp_path / "out.usdc")
    for t in range(1, 10):  # each frame as handed over, not a later frame that reused its slot
        assert samples[(f"{MESH}.points", float(t))] == frame_points(t, count).tobytes()


def test_a_frame_filled_in_place_is_not_refilled_before_the_child_authors_it(arm, tmp_path):
    """The frame loop fills the ring's frames in place (the device's one copy lands there) and hands
    them over uncopied: with the child stopped, it waits for a slot once every slot holds a frame
    not yet authored, and never refills a frame under the child."""
    count, depth = 50, 2
    writer, plan = start_writer(arm, tmp_path / "out.usdc", count, depth)
    handed = []

    def extent_of(t):
        points = frame_points(t, count)
        return np.array([points.min(axis=0), points.max(axis=0)])

    def hand_over(frames):
        hand_over_in_place(writer, frames, lambda t: frame_points(t, count), handed)

    with plan:
        hand_over([1])
        writer.flush()
        # depth + 1 slots: frame 1's is free again (authored), frames 2 to 4 fill them, frame 5 waits.
        assert handed_while_stopped(writer._process.pid, hand_over, range(2, 10), handed) == [1, 2, 3, 4]
        assert handed == list(range(1, 10))
        writer.finish()
        plan.commit()
    samples = layer_samples(tmp_path / "out.usdc")
    for t in range(1, 10):  # each frame as it was filled, not a later frame that reused its slot
        assert samples[(f"{MESH}.points", float(t))] == frame_points(t, count).tobytes()
        assert samples[(f"{MESH}.extent", float(t))] == extent_of(t).astype(np.float32).tobytes()


def test_a_writer_that_keeps_up_gets_the_same_slot_back(arm, tmp_path):
    """The lowest free slot is taken: while the child keeps up, one slot serves every frame, its
    pages mapped and warm in both processes (a fresh slot costs page faults in both)."""
    count = 50
    writer, plan = start_writer(arm, tmp_path / "out.usdc", count, depth=4)
    slots = []
    with plan:
        for t in range(1, 6):
            frame = writer.frame_buffer(MESH)
            slots.append(frame.slot)
            frame.points()[:] = frame_points(t, count)
            writer.write(MESH, float(t), frame)
            writer.end_frame(float(t))
            writer.flush()
        writer.finish()
        plan.commit()
    assert slots == [0] * 5
    samples = layer_samples(tmp_path / "out.usdc")
    assert [t for t in range(1, 6) if samples[(f"{MESH}.points", float(t))] != frame_points(t, count).tobytes()] == []


def test_the_writer_process_starts_without_importing_warp():
    """The child runs app/writer_child.py: Warp there would cost its start and its exit (which a
    writer's finish waits for) tenths of a second each."""
    code = "import sys, pyramid_warp.app.writer_child; print('warp' in sys.modules)"
    child = subprocess.run([sys.executable, "-c", code], env=checkout_env(), capture_output=True, text=True, timeout=60)
    assert child.stdout.split() == ["False"], child.stderr


def test_a_ring_whose_frames_are_all_taken_says_so_instead_of_waiting_for_ever():
    with tempfile.TemporaryFile() as memory_file:
        ring = frame_ring.FrameRing(memory_file, {MESH: 10}, 2, device="cpu")
        assert [ring.acquire(MESH).slot for _ in range(2)] == [0, 1]  # taken, never handed to a writer
        with pytest.raises(RuntimeError, match="all 2 frames of the ring are taken and none handed over"):
            ring.acquire(MESH)


@pytest.mark.skipif(not hasattr(os, "memfd_create"), reason="no memfd on this system")
def test_the_writers_memory_file_is_memory_not_a_file_on_disk():
    """The CUDA driver page-locks shared memory but refuses a mapping of a file on disk, so the ring
    the frames land in must be memory."""
    with writer_process.anonymous_memory_file() as memory_file:
        assert os.readlink(f"/proc/self/fd/{memory_file.fileno()}").startswith("/memfd:pyramid-warp-frames")


@pytest.mark.cuda
def test_the_ring_is_page_locked_for_a_cuda_device_and_its_copy_lands_as_sent():
    """On CUDA the device's copy goes straight into the memory the writers map, page-locked so that
    it is asynchronous.  The writers' own memory file: the driver refuses a file on disk."""
    count = 1000
    data = np.random.default_rng(0).normal(size=(count + 2, 3)).astype(np.float32)
    with writer_process.anonymous_memory_file() as memory_file:
        ring = frame_ring.FrameRing(memory_file, {MESH: count}, 3, device="cuda:0")
        assert ring.pinned
        frame = ring.acquire(MESH)
        wp.copy(frame.packed, wp.array(data, dtype=wp.vec3f, device="cuda:0"))
        wp.synchronize_device("cuda:0")
        assert frame.packed.numpy().tobytes() == data.tobytes()
        ring.close()
        assert not ring.pinned


def refuse_page_locking_over(monkeypatch, limit_bytes: int) -> list:
    """Have the driver refuse to page-lock a ring larger than ``limit_bytes`` (as it does when the
    host memory it may lock runs out), for the run's device whatever it is; the sizes asked for
    are returned."""
    asked = []

    def pin(memory, device):
        asked.append(len(memory))
        if len(memory) > limit_bytes:
            raise frame_ring.PageLockRefused(
                f"cuMemHostRegister of {len(memory)} bytes returned CUDA_ERROR_OUT_OF_MEMORY (2)")
        return lambda: None

    monkeypatch.setattr(frame_ring, "pin_host_memory", pin)
    return asked


def page_lock_warnings(report) -> list[str]:
    return [w for w in report["summary"]["warnings"] if "not page-locked" in w]


def test_a_ring_the_driver_will_not_page_lock_warns_once_and_its_frames_arrive_intact(arm, tmp_path, monkeypatch):
    expected = deform(DeformOptions(input=arm, output=tmp_path / "expected.usdc", device="cpu", authoring="process"))
    asked = refuse_page_locking_over(monkeypatch, 0)
    report = deform(DeformOptions(input=arm, output=tmp_path / "out.usdc", device="cpu", authoring="process"))
    (ring_bytes,) = asked
    assert page_lock_warnings(report) == [
        f"the {ring_bytes / 2**20:.1f} MB ring of 26 frames the USD writer reads is not page-locked for cpu's copies "
        f"(cuMemHostRegister of {ring_bytes} bytes returned CUDA_ERROR_OUT_OF_MEMORY (2)): each frame's copy from "
        f"the device is staged by the driver and waits for it, slower than an asynchronous copy; hand the writers "
        f"a smaller ring (a smaller --save-every; with several writer processes, fewer --writers), or give the job "
        f"more host memory to lock (the driver locks it itself, whatever `ulimit -l` says: free memory on the "
        f"host, or raise the memory limit of the container or VM the job runs in)"]
    assert layer_samples(report["output"]) == layer_samples(expected["output"])  # every frame, byte for byte


def test_the_page_locking_warnings_advice_lets_the_ring_be_page_locked(arm, tmp_path, monkeypatch):
    # Lockable memory just short of the default ring: a smaller --save-every, or as much memory as
    # the ring the warning names, has it page-locked.
    asked = refuse_page_locking_over(monkeypatch, 0)
    deform(DeformOptions(input=arm, output=tmp_path / "probe.usdc", device="cpu", authoring="process"))
    default_ring = asked.pop()
    refuse_page_locking_over(monkeypatch, default_ring - 1)
    warned = deform(DeformOptions(input=arm, output=tmp_path / "warned.usdc", device="cpu", authoring="process"))
    (warning,) = page_lock_warnings(warned)
    named_bytes = int(warning.split("cuMemHostRegister of ")[1].split(" bytes")[0])
    for limit, save_every in ((default_ring - 1, 5), (named_bytes, None)):
        refuse_page_locking_over(monkeypatch, limit)
        report = deform(DeformOptions(input=arm, output=tmp_path / f"advised{limit}.usdc", device="cpu",
                                      authoring="process", save_every=save_every))
        assert page_lock_warnings(report) == [], (limit, save_every)


@pytest.mark.cuda
def test_a_ring_the_cuda_driver_refuses_stays_usable_and_says_why(monkeypatch):
    count = 1000
    data = np.random.default_rng(0).normal(size=(count + 2, 3)).astype(np.float32)
    monkeypatch.setattr(frame_ring, "_cuda_driver", lambda: (lambda address, size, flags: 2, lambda address: 0,
                                                             lambda status: f"CUDA_ERROR_OUT_OF_MEMORY ({status})"))
    with writer_process.anonymous_memory_file() as memory_file:
        ring = frame_ring.FrameRing(memory_file, {MESH: count}, 3, device="cuda:0")
        assert not ring.pinned
        assert "not page-locked for cuda:0's copies" in ring.warning
        assert "returned CUDA_ERROR_OUT_OF_MEMORY (2)" in ring.warning
        frame = ring.acquire(MESH)
        wp.copy(frame.packed, wp.array(data, dtype=wp.vec3f, device="cuda:0"))
        wp.synchronize_device("cuda:0")
        assert frame.packed.numpy().tobytes() == data.tobytes()
        ring.close()


def test_an_error_in_the_child_comes_back_with_its_traceback(arm, tmp_path):
    writer, plan = start_writer(arm, tmp_path / "out.usdc", 20)
    with plan, writer:
        writer.write(MESH, 1.0, frame_points(1, 20))
        writer.end_frame(1.0)
        writer.write(MESH, 0.5, frame_points(1, 20))  # a time before the last: the child's writer refuses it
        with pytest.raises(writer_process.WriterProcessError, match="ValueError: .* written after 1") as caught:
            writer.end_frame(0.5)
            writer.flush()
    assert "in write" in str(caught.value.__cause__)  # the child's own traceback
    assert writer._process.wait(timeout=30) == 0  # it sent the error and ended
    assert not [p.name for p in tmp_path.iterdir() if ".partial" in p.name]  # the plan removed the delta


def kill_a_writer_after_frame(monkeypatch, frame_time: float, writer: int) -> list:
    """Record every writer process the run starts (the list returned) and SIGKILL the ``writer``-th
    once the frame loop reports the frame at ``frame_time``."""
    started = []
    init = writer_process.WriterProcess.__init__

    def record(self, *args, **kwargs):
        init(self, *args, **kwargs)
        started.append(self)

    monkeypatch.setattr(writer_process.WriterProcess, "__init__", record)
    frame = Progress.frame

    def frame_then_kill(self, t, *args):
        frame(self, t, *args)
        if t == frame_time:
            os.kill(started[writer]._process.pid, signal.SIGKILL)

    monkeypatch.setattr(Progress, "frame", frame_then_kill)
    return started


def test_a_child_that_dies_mid_shot_fails_the_run_with_nothing_written(arm, tmp_path, capsys, monkeypatch):
    started = kill_a_writer_after_frame(monkeypatch, 3, 0)
    out = tmp_path / "out"
    out.mkdir()
    code = main(["deform", str(arm), "-o", str(out / "arm.usdc"), "--device", "cpu", "--authoring", "process",
                 "--report", str(out / "arm.json")])
    err = capsys.readouterr().err
    assert code == 1, err
    assert "the USD writer process exited (code -9) before the run ended" in err
    assert "frame 12 " not in err  # it stopped when the child was found gone, not at the end
    assert list(out.iterdir()) == []
    assert state_of(started[0]._process.pid) is None  # reaped


def test_a_parent_that_dies_takes_its_writer_process_with_it(arm, tmp_path):
    script = textwrap.dedent(f"""
        import os, signal, sys
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from test_writer_process import MESH, frame_points, start_writer
        from pathlib import Path
        writer, plan = start_writer(Path({str(arm)!r}), Path({str(tmp_path / "out.usdc")!r}), 20)
        writer.write(MESH, 1.0, frame_points(1, 20))
        writer.end_frame(1.0)
        writer.flush()
        print(writer._process.pid, flush=True)
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    parent = subprocess.run([sys.executable, "-c", script], env=checkout_env(), capture_output=True, text=True,
                            timeout=120)
    assert parent.returncode == -signal.SIGKILL, parent.stderr
    child = int(parent.stdout.split()[-1])  # after Warp's start-up lines
    deadline = time.monotonic() + 30
    while state_of(child) not in (None, "Z") and time.monotonic() < deadline:
        time.sleep(0.05)
    assert state_of(child) in (None, "Z")


def test_a_signal_mid_shot_stops_the_writer_process_and_leaves_nothing(tmp_path):
    shot = scenes.write_arm_scene(tmp_path / "arm.usda", frames=3000)
    out = tmp_path / "out"
    out.mkdir()
    process = subprocess.Popen(
        [sys.executable, "-m", "pyramid_warp", "deform", str(shot), "-o", str(out / "arm.usdc"), "--device", "cpu",
         "--save-every", "1", "--authoring", "process"],
        env=checkout_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines = []
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        line = process.stderr.readline()
        lines.append(line)
        if line.startswith("frame ") and "(5/3000)" in line:
            break
        assert line or process.poll() is None, "".join(lines)
    children = children_of(process.pid)
    assert len(children) == 1
    process.send_signal(signal.SIGTERM)
    _, rest = process.communicate(timeout=60)
    err = "".join(lines) + rest
    assert process.returncode == 128 + signal.SIGTERM, err
    assert err.rstrip("\n").splitlines()[-1] == "pyramid-warp: error: stopped by SIGTERM (nothing was written)"
    assert list(out.iterdir()) == []
    assert state_of(children[0]) is None  # the run waited for it


def test_a_child_that_never_says_it_is_ready_is_killed_after_the_timeout(tmp_path, monkeypatch):
    """A program that is not a Python interpreter may never answer (a DCC's GUI, say): the wait ends
    at its timeout, the child is killed and reaped, and the error says what was run."""
    hangs = tmp_path / "hangs"
    hangs.write_text("#!/bin/sh\nexec sleep 60\n")
    hangs.chmod(0o755)
    monkeypatch.setenv(writer_process.PYTHON_ENV, str(hangs))
    writer = writer_process.WriterProcess()
    began = time.monotonic()
    with pytest.raises(writer_process.WriterProcessError, match="did not start within 0.5 s; it ran .*hangs -m"):
        writer.wait_ready(timeout_s=0.5)
    assert time.monotonic() - began < 10
    assert writer._process.poll() == -signal.SIGKILL and state_of(writer._process.pid) is None
    writer.abort()


def test_a_writer_process_that_cannot_start_fails_the_run_saying_what_it_ran(arm, tmp_path, capsys, monkeypatch):
    """Where Python is embedded in another program, sys.executable is that program: the run must
    say what it started, and how to choose the interpreter."""
    monkeypatch.setenv(writer_process.PYTHON_ENV, "/bin/false")
    out = tmp_path / "out"
    out.mkdir()
    code = main(["deform", str(arm), "-o", str(out / "arm.usdc"), "--device", "cpu", "--authoring", "process"])
    err = capsys.readouterr().err
    assert code == 1, err
    assert "the USD writer process exited (code 1) before it was ready" in err
    assert "it ran /bin/false -m pyramid_warp.app.writer_child" in err and "PYRAMID_WARP_PYTHON" in err
    assert list(out.iterdir()) == []
