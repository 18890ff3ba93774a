"""The ring of frames the writer processes read (app/frame_ring.py): it is always set up for the
frame loop's device, never for the CPU by omission, and keeps within its memory bound down to the
frames the frame loop holds at once, whatever the ring's size the layer is the same."""

from __future__ import annotations

import sys
import tempfile

import numpy as np
import pytest
from pxr import Usd
from usd_test_helpers import layer_samples

from pyramid_warp import scenes
from pyramid_warp.app import frame_ring, writer_pool, writer_process
from pyramid_warp.app.frame_layout import ring_bytes
from pyramid_warp.app.frame_loop import deform
from pyramid_warp.app.options import DeformOptions
from pyramid_warp.app.frame_ring import FrameRing, ring_frames
from pyramid_warp.app.writer_pool import WriterPool
from pyramid_warp.app.writer_process import WriterProcess

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="writer processes are POSIX only")

MESH = "/Arm/Body"
FRAMES = 12


@pytest.fixture(scope="module")
def arm(tmp_path_factory):
    return scenes.write_arm_scene(tmp_path_factory.mktemp("arm") / "arm.usda", frames=FRAMES)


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


def test_a_ring_keeps_within_its_bound_down_to_the_frames_the_loop_holds():
    num_points = {MESH: 98}
    frame = ring_bytes(num_points, 1)
    assert frame == 1200
    assert ring_frames(num_points, 26, 30 * frame, 2) == 26  # all it wants, within the bound
    assert ring_frames(num_points, 26, 6 * frame - 1, 2) == 5  # what fits
    assert ring_frames(num_points, 26, 2 * frame, 1) == 2  # one in flight and the one before: within the bound
    assert ring_frames(num_points, 26, 2 * frame, 2) == 3  # two in flight and the one before: over it
    assert ring_frames(num_points, 26, frame - 1, 1) == 2
    assert ring_frames(num_points, 4, None, 2) == 4
    with tempfile.TemporaryFile() as memory_file, pytest.raises(ValueError, match="two frames or more"):
        FrameRing(memory_file, num_points, 1, device="cpu")


@pytest.fixture(scope="module")
def single_ring_output(arm, tmp_path_factory):
    """The layer and preview one writer with the default ring writes for the arm."""
    report = deform(DeformOptions(input=arm, output=tmp_path_factory.mktemp("default") / "out.usdc",
                                  authoring="process", writers=1))
    return report["output"], report["preview"]


def point_count(scene) -> int:
    stage = Usd.Stage.Open(str(scene))
    return len(stage.GetPrimAtPath(MESH).GetAttribute("points").Get())


def composed_points(preview, times) -> list[bytes]:
    stage = Usd.Stage.Open(str(preview))
    attr = stage.GetPrimAtPath(MESH).GetAttribute("points")
    return [np.asarray(attr.Get(t)).tobytes() for t in times]


@pytest.mark.parametrize("frames_in_flight, slots", [(1, 2), (2, 3)])
def test_a_mesh_whose_ring_holds_two_frames_gets_the_frames_the_loop_holds_and_the_same_layer(
        arm, tmp_path, monkeypatch, single_ring_output, frames_in_flight, slots):
    count = point_count(arm)
    bound = ring_bytes({MESH: count}, 2)
    monkeypatch.setattr(writer_process, "RING_BYTES", bound)
    made = rings_made(monkeypatch)
    report = deform(DeformOptions(input=arm, output=tmp_path / "out.usdc", authoring="process", writers=1,
                                  frames_in_flight=frames_in_flight))
    assert [ring["slots"] for ring in made] == [slots]
    assert (ring_bytes({MESH: count}, slots) <= bound) == (frames_in_flight == 1)
    assert layer_samples(report["output"]) == layer_samples(single_ring_output[0])


@pytest.mark.parametrize("frames_in_flight, slots", [(1, 2), (2, 3)])
def test_a_pools_ring_that_holds_two_frames_gets_the_frames_the_loop_holds_and_the_same_samples(
        arm, tmp_path, monkeypatch, single_ring_output, frames_in_flight, slots):
    count = point_count(arm)
    monkeypatch.setattr(writer_pool, "POOL_RING_BYTES", ring_bytes({MESH: count}, 2))
    made = rings_made(monkeypatch)
    report = deform(DeformOptions(input=arm, output=tmp_path / "out.usdc", authoring="process", writers=2,
                                  frames_in_flight=frames_in_flight))
    assert report["summary"]["writers"] == 2 and [ring["slots"] for ring in made] == [slots]
    times = [1.0 + 0.5 * k for k in range(2 * FRAMES - 1)]
    assert composed_points(report["preview"], times) == composed_points(single_ring_output[1], times)
