"""The background writer authors every frame in order, keeps memory bounded, and never loses an error."""

import threading
import time

import numpy as np
import pytest

from pyramid_warp.app.background_writer import BackgroundWriter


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


def test_frames_are_authored_in_order_on_another_thread_from_reused_buffers():
    inner = RecordingWriter(delay=0.002)
    with BackgroundWriter(inner, {"/A": 5, "/B": 3}, "cpu", depth=2) as writer:
        seen = set()
        for t in range(12):
            for path, n in (("/A", 5), ("/B", 3)):
                buffer = writer.buffer(path)
                seen.add(id(buffer))
                buffer.points()[:] = t + np.arange(n)[:, None]
                buffer.extent()[:] = [[t, t, t], [t + n - 1] * 3]
                writer.write(path, float(t), buffer)
            writer.end_frame(float(t))
    assert inner.thread is not threading.current_thread()
    assert len(seen) == 2 * (2 + 2)  # depth + 2 buffers per mesh, reused
    expected = []
    for t in range(12):
        expected += [("write", "/A", float(t)), ("write", "/B", float(t)), ("end", float(t))]
    assert [c[:3] for c in inner.calls] == expected
    for call in inner.calls:
        if call[0] == "write":  # what was authored is what that frame filled in, not a later frame's
            assert np.array_equal(call[3], call[2] + np.arange(len(call[3]))[:, None].repeat(3, axis=1))
            assert np.array_equal(call[4], [[call[2]] * 3, [call[2] + len(call[3]) - 1] * 3])  # and its extent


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
