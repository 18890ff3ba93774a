"""Both writers author every frame in order from reused buffers, keep memory bounded and never lose
an error; the inline writer authors a frame while the device solves the next one, and the two
write the same shot."""

import os
import threading
import time

import numpy as np
import pytest

from usd_test_helpers import layer_samples

from pyramid_warp import scenes
from pyramid_warp.app import frame_loop, writer_process
from pyramid_warp.app import job as job_module
from pyramid_warp.app.background_writer import (BackgroundWriter, InlineWriter, ProcessHandoff, authoring_mode,
                                                frame_writer)
from pyramid_warp.app.frame_loop import deform
from pyramid_warp.app.options import DeformOptions
from pyramid_warp.app.report import report_summary_lines, report_warning_lines


class RecordingWriter:
    def __init__(self, fail_at=None, delay=0.0):
        self.calls, self.fail_at, self.delay = [], fail_at, delay
        self.thread = None

    def write(self, path, t, points, extent=None):
        self.thread = threading.current_thread()
        time.sleep(self.delay)
        if t == self.fail_at:
            raise OSError(f"disk full at {t}")
        self.calls.append(("write", path, t, np.array(points), None if extent is None else np.array(extent)))

    def end_frame(self, t):
        self.calls.append(("end", t))


def fill_and_hand_over(writer, frames: int, meshes=(("/A", 5), ("/B", 3)), after_frame=None):
    """Hand ``frames`` frames over the way the frame loop does; returns the ids of the buffers used."""
    seen = set()
    for t in range(frames):
        for path, n in meshes:
            buffer = writer.buffer(path)
            seen.add(id(buffer))
            buffer.points()[:] = t + np.arange(n)[:, None]
            buffer.extent()[:] = [[t, t, t], [t + n - 1] * 3]
            writer.write(path, float(t), buffer)
        writer.end_frame(float(t))
        if after_frame is not None:
            after_frame(t)
    return seen


def assert_authored_as_filled(calls, frames: int):
    expected = []
    for t in range(frames):
        expected += [("write", "/A", float(t)), ("write", "/B", float(t)), ("end", float(t))]
    assert [c[:3] for c in calls] == expected
    for call in calls:
        if call[0] == "write":
            assert np.array_equal(call[3], call[2] + np.arange(len(call[3]))[:, None].repeat(3, axis=1))
            assert np.array_equal(call[4], [[call[2]] * 3, [call[2] + len(call[3]) - 1] * 3])


def test_frames_are_authored_in_order_on_another_thread_from_reused_buffers():
    inner = RecordingWriter(delay=0.002)
    with BackgroundWriter(inner, {"/A": 5, "/B": 3}, "cpu", depth=2) as writer:
        seen = fill_and_hand_over(writer, 12)
    assert inner.thread is not threading.current_thread()
    assert len(seen) == 2 * (2 + 3)  # depth + 3 buffers per mesh, reused
    # What was authored is what that frame filled in, not a later frame's, and its extent.
    assert_authored_as_filled(inner.calls, 12)


def test_the_queue_is_bounded():
    release = threading.Event()
    inner = RecordingWriter()
    inner.write = lambda path, t, points: (release.wait(), inner.calls.append(t))
    writer = BackgroundWriter(inner, {"/A": 2}, "cpu", depth=2)
    handed = []

    def produce():
        for t in range(8):
            writer.write("/A", float(t), np.zeros((2, 3), np.float32))
            handed.append(t)

    producer = threading.Thread(target=produce)
    producer.start()
    deadline = time.monotonic() + 10.0
    while not writer._queue.full() and time.monotonic() < deadline:
        time.sleep(0.001)
    producer.join(timeout=0.2)
    # One frame being authored and two waiting: the producer is held back, memory stays flat.
    assert producer.is_alive() and len(handed) == 3
    release.set()
    producer.join()
    writer.close()
    assert inner.calls == [float(t) for t in range(8)]


def test_a_worker_error_surfaces_in_the_frame_loop():
    inner = RecordingWriter(fail_at=3.0)
    writer = BackgroundWriter(inner, {"/A": 2}, "cpu", depth=1)
    with pytest.raises(OSError, match="disk full at 3"):
        for t in range(50):
            writer.write("/A", float(t), np.zeros((2, 3), np.float32))
        writer.close()
    assert [c[2] for c in inner.calls] == [0.0, 1.0, 2.0]
    writer.abort()  # idempotent after the failure


def test_the_inline_writer_authors_on_the_callers_thread_only_when_asked():
    inner = RecordingWriter()
    authored_before = []
    with InlineWriter(inner, {"/A": 5, "/B": 3}, "cpu", depth=2) as writer:
        def after_frame(t):
            authored_before.append(len(inner.calls))
            if t % 3 == 2:
                writer.author_pending()  # the frame loop: once the next frame is enqueued
        seen = fill_and_hand_over(writer, 12, after_frame=after_frame)
    assert inner.thread is threading.current_thread()
    assert authored_before[:2] == [0, 0]  # nothing authored until asked (or the ring would lap)
    assert len(seen) == 2 * (2 + 3)
    assert_authored_as_filled(inner.calls, 12)


def test_the_inline_writer_never_laps_a_waiting_frame():
    # Never asked: it authors on its own before a buffer still waiting comes back into use.
    inner = RecordingWriter()
    writer = InlineWriter(inner, {"/A": 5, "/B": 3}, "cpu", depth=2)
    fill_and_hand_over(writer, 30)
    writer.close()
    assert_authored_as_filled(inner.calls, 30)


def test_the_inline_writer_raises_where_it_fails_and_abort_drops_the_rest():
    inner = RecordingWriter(fail_at=1.0)
    writer = InlineWriter(inner, {"/A": 2}, "cpu", depth=2)
    for t in range(2):
        writer.write("/A", float(t), np.zeros((2, 3), np.float32))
        writer.end_frame(float(t))
    with pytest.raises(OSError, match="disk full at 1"):
        writer.author_pending()
    writer.write("/A", 2.0, np.zeros((2, 3), np.float32))
    writer.abort()
    writer.close()
    assert [c[:3] for c in inner.calls] == [("write", "/A", 0.0), ("end", 0.0)]


def test_the_writer_is_chosen_by_device():
    inner = RecordingWriter()
    chosen = frame_writer(inner, {"/A": 2}, "cpu")
    assert isinstance(chosen, BackgroundWriter) and chosen.mode == "thread"
    chosen.close()
    assert isinstance(frame_writer(inner, {"/A": 2}, "cpu", "inline"), InlineWriter)
    assert isinstance(frame_writer(inner, {"/A": 2}, "cpu", "process"), ProcessHandoff)
    with pytest.raises(ValueError, match="authoring must be one of auto, inline, thread, process, got 'fork'"):
        frame_writer(inner, {"/A": 2}, "cpu", "fork")


@pytest.mark.cuda
def test_auto_authors_in_a_writer_process_on_cuda():
    assert authoring_mode("auto", "cuda:0") == "process"
    assert authoring_mode("auto", "cpu") == "thread"


def automatic_process(monkeypatch):
    """Make "auto" choose the writer process, as it does on CUDA, for a run on the CPU device."""
    chosen = frame_loop.authoring_mode
    monkeypatch.setattr(frame_loop, "authoring_mode",
                        lambda authoring, device, writers=None: "process" if authoring == "auto"
                        else chosen(authoring, device, writers))


@pytest.mark.skipif(os.name != "posix", reason="the writer process is POSIX only")
@pytest.mark.parametrize("python", ["/bin/false", None])
def test_auto_falls_back_to_inline_when_the_writer_process_cannot_start(scene_dir, tmp_path, monkeypatch, python):
    """An automatic choice must not fail a run that inline authoring would finish (a DCC's embedded
    Python, whose executable is the DCC): it authors inline and says why.  With a working
    interpreter it keeps the process."""
    automatic_process(monkeypatch)
    if python is not None:
        monkeypatch.setenv(writer_process.PYTHON_ENV, python)
    reports = {}
    for mode in ("auto", "inline"):
        (tmp_path / mode).mkdir()
        reports[mode] = deform(DeformOptions(input=scene_dir / "arm.usda", output=tmp_path / mode / "out.usdc",
                                             device="cpu", frames="1:6", authoring=mode))
    summary = reports["auto"]["summary"]
    if python is None:
        assert summary["authoring"] == "process"
        assert not any("USD authoring runs inline" in w for w in summary["warnings"])
    else:
        assert summary["authoring"] == "inline"
        said = [w for w in summary["warnings"] if w.startswith("USD authoring runs inline: ")]
        assert len(said) == 1 and "exited (code 1)" in said[0] and "it ran /bin/false -m" in said[0], said
        assert any(line == f"warning: {said[0]}" for line in report_warning_lines(reports["auto"]))
    auto, inline = (layer_samples(reports[m]["output"]) for m in ("auto", "inline"))
    assert len(auto) > 0 and auto == inline


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("scenes")
    scenes.write_all(folder)
    return folder


@pytest.mark.parametrize("scene, options", [
    ("arm.usda", dict(frames="5:12")),  # frames outside the solved range are written unsolved
    ("belly.usda", dict(settings={"dynamics": True}, state_every=3)),  # collisions; state saves flush
])
def test_every_authoring_mode_writes_the_same_shot(scene_dir, tmp_path, scene, options):
    modes = ("inline", "thread", "process")
    reports = {}
    for mode in modes:
        (tmp_path / mode).mkdir()
        reports[mode] = deform(DeformOptions(input=scene_dir / scene, output=tmp_path / mode / "out.usdc", device="cpu",
                                             authoring=mode, **options))
    assert [reports[m]["summary"]["authoring"] for m in modes] == list(modes)
    said = {m: "\n".join(report_summary_lines(reports[m])) for m in reports}  # and the summary says where
    assert "between launching a frame and waiting for it" in said["inline"] and "on the writer thread" in said["thread"]
    assert "in the writer process" in said["process"]
    inline = layer_samples(reports["inline"]["output"])
    assert len(inline) > 0
    for mode in ("thread", "process"):
        other = layer_samples(reports[mode]["output"])
        assert inline.keys() == other.keys()
        assert [k for k in inline if inline[k] != other[k]] == [], mode
        assert untimed(reports["inline"]["per_frame"]) == untimed(reports[mode]["per_frame"])
    if options.get("state_every"):  # the saved state, saved through the process, is the same too
        states = [np.load(tmp_path / m / "out.pyramid-state.npz") for m in ("inline", "process")]
        assert states[0].files == states[1].files and len(states[0].files) > 3
        assert all(np.array_equal(states[0][k], states[1][k]) for k in states[0].files)


def untimed(value):
    """``value`` (a report's rows) without its wall-clock figures."""
    if isinstance(value, dict):
        return {k: untimed(v) for k, v in value.items() if not k.endswith("_ms")}
    if isinstance(value, list):
        return [untimed(v) for v in value]
    return value


@pytest.mark.parametrize("mode", ["inline", "process"])
def test_inline_authoring_runs_while_the_device_solves_the_next_frame(scene_dir, tmp_path, monkeypatch, mode):
    """Inline, the frame is authored there; a writer process is handed it there (the device's
    copy already put it in the memory they share)."""
    events = []
    launch, finish = job_module.SkinJob.launch, job_module.SkinJob.finish
    monkeypatch.setattr(job_module.SkinJob, "launch",
                        lambda self, t, *a, **k: (events.append(("launch", t)), launch(self, t, *a, **k))[1])
    monkeypatch.setattr(job_module.SkinJob, "finish",
                        lambda self: (events.append(("finish", self._launched[0].t)), finish(self))[1])
    from pyramid_warp.app.writer_process import WriterProcess
    from pyramid_warp.usd.writer import DeltaLayerWriter
    writer_class = DeltaLayerWriter if mode == "inline" else WriterProcess
    write = writer_class.write
    monkeypatch.setattr(writer_class, "write",
                        lambda self, path, t, *a, **k: (events.append(("author", t)), write(self, path, t, *a, **k))[1])
    deform(DeformOptions(input=scene_dir / "arm.usda", output=tmp_path / "out.usdc", device="cpu", frames="1:6",
                         authoring=mode))
    for t in range(2, 7):  # frame t - 1 is authored after frame t is enqueued and before waiting for it
        order = [events.index(e) for e in (("launch", t), ("author", t - 1), ("finish", t))]
        assert order == sorted(order), (t, events)
