"""The ring of frames the writer processes read (app/frame_ring.py): it is always set up for the
frame loop's device, never for the CPU by omission."""

from __future__ import annotations

import sys
import tempfile

import pytest

from pyramid_warp import scenes
from pyramid_warp.app import frame_ring
from pyramid_warp.app.frame_loop import DeformOptions, deform
from pyramid_warp.app.frame_ring import FrameRing
from pyramid_warp.app.writer_pool import WriterPool
from pyramid_warp.app.writer_process import WriterProcess

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="writer processes are POSIX only")

MESH = "/Arm/Body"


@pytest.fixture(scope="module")
def arm(tmp_path_factory):
    return scenes.write_arm_scene(tmp_path_factory.mktemp("arm") / "arm.usda", frames=12)


def rings_made(monkeypatch) -> list[dict]:
    """Record each FrameRing the run makes: its device and frame count."""
    made = []
    init = FrameRing.__init__

    def record(self, *args, **kwargs):
        init(self, *args, **kwargs)
        made.append({"device": str(self.device), "slots": self.slots})

    monkeypatch.setattr(FrameRing, "__init__", record)
    return made


def test_the_ring_and_the_writers_are_never_set_up_without_the_device():
    with tempfile.TemporaryFile() as memory_file:
        with pytest.raises(TypeError, match="device"):
            FrameRing(memory_file, {MESH: 10}, 3)
    # Refused at the call, before the writer or the pool (never started here) does anything.
    with pytest.raises(TypeError, match="device"):
        WriterProcess.open(object.__new__(WriterProcess), "out.usdc", "in.usda", None, None, [], {MESH: 10}, None)
    with pytest.raises(TypeError, match="device"):
        WriterPool.open(object.__new__(WriterPool), "out.usdc", "in.usda", None, None, [], {MESH: 10}, None, 12)


@pytest.mark.parametrize("writers", [1, 2])
def test_the_frame_loop_sets_the_ring_up_for_its_device(arm, tmp_path, monkeypatch, writers):
    made = rings_made(monkeypatch)
    pinned_for = []
    monkeypatch.setattr(frame_ring, "pin_host_memory", lambda memory, device: pinned_for.append(str(device)))
    report = deform(DeformOptions(input=arm, output=tmp_path / "out.usdc", authoring="process", writers=writers))
    assert report["summary"]["writers"] == writers
    assert [ring["device"] for ring in made] == pinned_for == [report["device"]]
