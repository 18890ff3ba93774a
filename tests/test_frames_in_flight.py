"""Two frames in flight (``DeformOptions.frames_in_flight`` 2, the default): the frame loop enqueues
frame N+1 before it waits for frame N, and writes exactly what the serial loop (1) writes.

On the CPU device every launch runs at once, so frame N+1's work has run before frame N is read:
a host buffer frame N shares with frame N+1 (the solver's records, the frame record, the collision
report, the history the next frame starts from) shows up here as a row or a sample that differs."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest
from devices import ON_EVERY_DEVICE
from pxr import Sdf, Usd
from usd_production_scenes import write_skinned_collider_scene
from usd_test_helpers import write_sheet_stage

from pyramid_warp import scenes
from pyramid_warp.app import background_writer
from pyramid_warp.app.chunks import ChunkRequest
from pyramid_warp.app.frame_loop import deform
from pyramid_warp.app.options import DeformOptions
from pyramid_warp.app.job import SkinJob
from pyramid_warp.deformer import Deformer
from pyramid_warp.errors import InputError
from pyramid_warp.usd.reader import SkinSource

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bench_shot import write_shot_scene  # noqa: E402

#: Report figures that are wall-clock timings, not results.
TIMINGS = {"solve_ms"}


def _run(scene: Path, folder: Path, frames_in_flight: int, device: str = "cpu", **options) -> dict:
    folder.mkdir()
    return deform(DeformOptions(input=scene, output=folder / "out.usdc", device=device,
                                frames_in_flight=frames_in_flight, **options))


def _results(rows: list[dict]) -> list[dict]:
    """The per-frame rows without their timings."""
    return [{key: ({mesh: {k: v for k, v in figures.items() if k not in TIMINGS} for mesh, figures in value.items()}
                   if key == "meshes" else value)
             for key, value in row.items() if key not in TIMINGS} for row in rows]


def _samples(path: str) -> dict:
    """Every time sample of every attribute of the layer at ``path``, by attribute and time."""
    layer = Sdf.Layer.FindOrOpen(path)
    layer.Reload()
    samples = {}

    def visit(spec_path):
        if spec_path.IsPropertyPath():
            for t in layer.ListTimeSamplesForPath(spec_path):
                samples[(str(spec_path), t)] = np.asarray(layer.QueryTimeSample(spec_path, t))

    layer.Traverse(Sdf.Path.absoluteRootPath, visit)
    return samples


def assert_same_run(serial: dict, overlapped: dict) -> None:
    """Two runs of one scene wrote the same samples and report the same figures, frame by frame."""
    assert overlapped["per_frame"] and _results(overlapped["per_frame"]) == _results(serial["per_frame"])
    a, b = _samples(serial["output"]), _samples(overlapped["output"])
    assert a and a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=str(key))
    assert Path(serial["output"]).read_bytes() == Path(overlapped["output"]).read_bytes()
    for key in ("max_displacement", "max_displacement_frame", "frames_with_warnings", "unsettled", "strained",
                "quality"):
        assert overlapped["summary"][key] == serial["summary"][key], key


def _two_meshes_scene(folder: Path) -> Path:
    """The arm and the belly (with its ball, a collider of both) in one stage."""
    arm = scenes.write_arm_scene(folder / "arm.usda", frames=6, rings=9, segments=8)
    belly = scenes.write_belly_scene(folder / "belly.usda", frames=6, resolution=8)
    stage = Usd.Stage.CreateNew(str(folder / "two.usda"))
    stage.GetRootLayer().subLayerPaths = [arm.name, belly.name]
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(6)
    stage.GetRootLayer().Save()
    return folder / "two.usda"


SCENES = {
    "arm": lambda folder: scenes.write_arm_scene(folder / "arm.usda", frames=6, rings=9, segments=8),
    "arm and animated mesh collider": lambda folder: write_shot_scene(folder / "shot.usda", points=1500, frames=6),
    "skinned collider": lambda folder: write_skinned_collider_scene(folder / "hand.usda"),
    "two meshes": _two_meshes_scene,
}


@pytest.mark.parametrize("scene", list(SCENES))
def test_two_frames_in_flight_write_and_report_what_the_serial_loop_does(tmp_path, scene):
    path = SCENES[scene](tmp_path)
    serial = _run(path, tmp_path / "serial", 1, report=tmp_path / "serial.json")
    overlapped = _run(path, tmp_path / "overlapped", 2, report=tmp_path / "overlapped.json")
    assert_same_run(serial, overlapped)
    if scene != "arm":
        rows = [figures for row in overlapped["per_frame"] for figures in row["meshes"].values()]
        assert any(r.get("collisions", {}).get("pass1_resolved", 0) + r.get("collisions", {}).get("pass2_resolved", 0)
                   for r in rows)
        assert len({r["collisions"]["candidates"] for r in rows if "collisions" in r}) > 1  # frames differ
    assert len({r["max_displacement"] for row in overlapped["per_frame"] for r in row["meshes"].values()}) > 1


@ON_EVERY_DEVICE
def test_frames_the_safeguard_rolled_back_fall_back_as_in_the_serial_loop(tmp_path, device):
    """Frames that roll back (the first, and a run of later ones) are solved again once the frame
    after them is done, then that frame is launched again: the fallback's results and rows are the
    serial loop's (on CUDA too: the frame solved again repeats its first solve bit for bit)."""
    scene = scenes.write_arm_scene(tmp_path / "arm.usda", rings=9, segments=8)
    settings = {"rho": 0.9999, "rho_margin": 0.0, "iterations": 80,
                "edge_strain_weight": 0.0, "bending_weight": 0.0, "volume_weight": 0.0}
    serial = _run(scene, tmp_path / "serial", 1, device=device, frames="1:7", settings=settings)
    overlapped = _run(scene, tmp_path / "overlapped", 2, device=device, frames="1:7", settings=settings)
    rows = [row["meshes"]["/Arm/Body"] for row in overlapped["per_frame"]]
    assert any(r["rollbacks"] and r.get("fallback") for r in rows)
    if device == "cpu":  # frames 2 to 4 settle: a frame in flight follows a frame solved again
        assert not all(r["rollbacks"] for r in rows)
    assert_same_run(serial, overlapped)


def _belly(path):
    return scenes.write_belly_scene(path, frames=6, resolution=8, collider="mesh")


@pytest.mark.parametrize("write_scene, re_solve_rolls_back", [
    (_belly, False), (lambda path: write_shot_scene(path, points=1500, frames=6), False), (_belly, True),
], ids=["belly", "shot", "belly, its re-solves rolled back too"])
def test_every_frame_rolled_back_with_colliders_falls_back_as_in_the_serial_loop(tmp_path, monkeypatch, write_scene,
                                                                                 re_solve_rolls_back):
    """A frame solved again starts from the collision history it started from, not the one the
    frame after it (already solved) left: with every first solve taken as rolled back, each frame is
    solved again after its next one, and the run is the serial loop's, collision figures included;
    so it is where every re-solve rolls back too (each frame carries the previous displacement)."""
    def rolled_back(stats):
        return dataclasses.replace(stats, rollbacks=max(stats.rollbacks, 1))

    stats_of, stats = SkinJob._stats_of, Deformer.stats.fget
    monkeypatch.setattr(SkinJob, "_stats_of", lambda self, deformer, t: (
        rolled_back(stats_of(self, deformer, t)) if deformer is self.deformer else stats_of(self, deformer, t)))
    if re_solve_rolls_back:  # the fallback's deformer sweeps plainly (SkinJob._safe)
        monkeypatch.setattr(Deformer, "stats", property(
            lambda self: rolled_back(stats(self)) if self.config.solver == "jacobi" else stats(self)))
    scene = write_scene(tmp_path / "scene.usda")
    serial = _run(scene, tmp_path / "serial", 1)
    overlapped = _run(scene, tmp_path / "overlapped", 2)
    rows = [figures for row in overlapped["per_frame"] for figures in row["meshes"].values()]
    expected = "kept the previous frame's displacement" if re_solve_rolls_back else "re-solved"
    assert all(r["fallback"].startswith(expected) for r in rows[1:])
    assert sum(r["collisions"]["pass1_resolved"] + r["collisions"]["pass2_resolved"] for r in rows) > 0
    assert_same_run(serial, overlapped)


@pytest.mark.parametrize("fault", ["not finite", "read fails"])
def test_an_input_error_at_a_later_frame_names_it_after_the_frames_before_it(tmp_path, monkeypatch, fault):
    """The error of frame 3 (its points not finite: found when the frame is finished; its read
    failing, say UsdSkel refusing its transforms: raised when it is read, with frame 2 in flight)
    is the serial loop's, and the frames before it are handed to the writer as the serial loop
    hands them."""
    scene = write_sheet_stage(tmp_path / "sheet.usda", frames=5, nan_at=3 if fault == "not finite" else None)
    if fault == "read fails":
        world_points = SkinSource.world_points

        def failing(self, t, frame=None):
            if t == 3.0:
                raise InputError(f"prim {self.path}, frame 3: cannot compute skinning transforms")
            return world_points(self, t, frame)
        monkeypatch.setattr(SkinSource, "world_points", failing)
    handed = []
    write = background_writer._FrameHandoff.write
    monkeypatch.setattr(background_writer._FrameHandoff, "write",
                        lambda self, path, t, points: (handed.append((str(path), t)), write(self, path, t, points)))
    errors, frames = [], []
    for count in (1, 2):
        handed.clear()
        with pytest.raises(InputError) as error:
            _run(scene, tmp_path / f"run{count}", count)
        errors.append(str(error.value))
        frames.append(list(handed))
    assert errors[0] == errors[1] and errors[0].startswith("prim /World/Sheet, frame 3: ")
    assert frames[0] == frames[1] == [("/World/Sheet", 1.0), ("/World/Sheet", 2.0)]


def test_dynamics_and_chunks_solve_one_frame_at_a_time(tmp_path):
    """Where a frame's device state carries into the next one's substeps (dynamics:
    ``SkinJob.can_overlap``), and in a chunk (whose last frame leaves the next chunk's state), the
    loop does not overlap frames; frames_in_flight outside 1 and 2 is refused before anything runs."""
    scene = scenes.write_arm_scene(tmp_path / "arm.usda", frames=4, rings=9, segments=8)
    launched = []
    launch = SkinJob.launch

    def spy(self, *args, in_flight=False):
        launched.append(in_flight)
        return launch(self, *args, in_flight=in_flight)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(SkinJob, "launch", spy)
        _run(scene, tmp_path / "dynamic", 2, settings={"dynamics": True})
        assert launched and not any(launched)
        launched.clear()
        deform(DeformOptions(input=scene, output=tmp_path / "chunks", device="cpu", frames="1:2",
                             chunk=ChunkRequest()))
        assert launched and not any(launched)
        launched.clear()
        _run(scene, tmp_path / "static", 2)
        assert launched and all(launched)
    with pytest.raises(ValueError, match="frames_in_flight must be 1 or 2"):
        _run(scene, tmp_path / "three", 3)


@ON_EVERY_DEVICE
def test_in_flight_on_every_device(tmp_path, device):
    """On CUDA each frame in flight is waited for by its own event: the run is the serial one."""
    scene = write_shot_scene(tmp_path / "shot.usda", points=1500, frames=6)
    assert_same_run(_run(scene, tmp_path / "serial", 1, device=device),
                    _run(scene, tmp_path / "overlapped", 2, device=device))
