"""``pyramid-warp farm`` on a local Ray of 2 workers: chunked shots equal their single runs, several
shots at once, a worker killed mid-task, reruns that keep finished chunks."""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
from pathlib import Path

import numpy as np
import pytest
from pxr import Sdf, Usd
from usd_test_helpers import composed_world_points, diagonal

from pyramid_warp import scenes
from pyramid_warp.app.chunks import read_chunk_metadata
from pyramid_warp.app.frame_loop import deform
from pyramid_warp.app.options import DeformOptions
from pyramid_warp.cli import main
from pyramid_warp.farm import FarmSpec, _start_ray, keeping_signal_handlers, run_farm, solve_chunk

ray = pytest.importorskip("ray")

MESH = "/Arm/Body"
SETTINGS = {"iterations": 12}


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray for the module: 2 worker CPUs, loopback, no dashboard."""
    with keeping_signal_handlers():  # the suite's later tests check the process's own handlers
        ray.init(num_cpus=2, include_dashboard=False, _node_ip_address="127.0.0.1", log_to_driver=False,
                 logging_level=logging.WARNING)
    # The fault-injecting runner below is defined here, where the workers cannot import it from.
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def shots(tmp_path_factory):
    folder = tmp_path_factory.mktemp("farm_scenes")
    return [scenes.write_arm_scene(folder / "arm.usda", frames=40),
            scenes.write_arm_scene(folder / "bend.usda", frames=14, bend_degrees=60.0),
            scenes.write_arm_scene(folder / "short.usda", frames=8, bend_degrees=90.0)]


def _single_run(scene, folder: Path, settings: dict) -> str:
    return deform(DeformOptions(input=scene, output=folder / f"{scene.stem}_whole.usdc", device="cpu",
                                settings=settings))["preview"]


def _worst(preview, whole_preview) -> float:
    a, b = Usd.Stage.Open(str(preview)), Usd.Stage.Open(str(whole_preview))
    worst = 0.0
    for t in range(int(b.GetStartTimeCode()), int(b.GetEndTimeCode()) + 1):
        expected = composed_world_points(b, MESH, t)
        worst = max(worst, np.abs(composed_world_points(a, MESH, t) - expected).max() / diagonal(expected))
    return worst


def _chunk_frames(folder: Path, stem: str) -> list[float]:
    frames = []
    for chunk in folder.glob(f"{stem}.*.usdc"):
        layer = Sdf.Layer.FindOrOpen(str(chunk))
        frames.extend(layer.ListTimeSamplesForPath(Sdf.Path(f"{MESH}.points")))
    return sorted(frames)


def test_three_shots_at_once_equal_their_single_runs_reruns_keep_finished_chunks_bad_shots_fail_alone(local_ray, shots, tmp_path,
                                                                                                       capsys):
    out = tmp_path / "farm"
    report = run_farm(FarmSpec(inputs=shots, output_dir=out, chunk_frames=10, deform={"device": "cpu", "settings": SETTINGS}))
    assert [shot["status"] for shot in report["shots"]] == ["done"] * 3
    assert [len(shot["chunks"]) for shot in report["shots"]] == [4, 2, 1]
    assert {shot["mode"] for shot in report["shots"]} == {"independent"}
    single = {scene: _single_run(scene, tmp_path, SETTINGS) for scene in shots}
    for scene, shot in zip(shots, report["shots"]):
        assert shot["output"] == str((out / f"{scene.stem}.usdc").resolve())
        assert _worst(out / f"{scene.stem}.preview.usda", single[scene]) <= 1e-6
        assert _chunk_frames(out / "chunks", scene.stem) == [float(t) for t in range(1, shot["frames"] + 1)]
    # Both workers took chunks; every chunk names its worker, time and warnings.
    assert len({(w["host"], w["pid"]) for w in report["workers"]}) == 2
    assert all({"worker", "seconds", "warnings"} <= set(c) for shot in report["shots"] for c in shot["chunks"])
    assert (out / "farm_report.json").is_file()

    chunk_files = sorted((out / "chunks").glob("*.usdc"))
    stamps = {path: path.stat().st_mtime_ns for path in chunk_files}
    flags = ["-o", str(out), "--chunk-frames", "10", "--device", "cpu", "--iterations", "12", "--quiet"]
    assert main(["farm", *map(str, shots), *flags]) == 0  # the command, on the Ray already running
    assert "arm.usda: 40 frame(s) in 4 independent chunk(s) (0 solved, 4 finished before)" in capsys.readouterr().out
    rerun = json.loads((out / "farm_report.json").read_text())
    assert {c["status"] for shot in rerun["shots"] for c in shot["chunks"]} == {"skipped"}
    assert {path: path.stat().st_mtime_ns for path in chunk_files} == stamps
    assert rerun["frames_solved"] == 0
    removed = next(path for path in chunk_files if path.name.startswith("arm.") and ".f21-30." in path.name)
    removed.unlink()
    # With a shot that cannot run beside it: that one fails alone, with its message.
    bad = tmp_path / "noskin.usda"
    Usd.Stage.CreateNew(str(bad)).Save()
    assert main(["farm", str(shots[0]), str(bad), *flags]) == 2
    assert "error: noskin.usda: no mesh selected" in capsys.readouterr().out
    arm, failed = json.loads((out / "farm_report.json").read_text())["shots"]
    assert [c["status"] for c in arm["chunks"]] == ["skipped", "skipped", "solved", "skipped"]
    assert _worst(out / "arm.preview.usda", single[shots[0]]) <= 1e-6
    assert (failed["status"], failed["error_kind"]) == ("failed", "input")
    assert failed["error"].startswith("no mesh selected: the stage has no UsdSkel-bound mesh"), failed["error"]
    assert not (out / "noskin.usdc").exists()


def test_a_dynamic_shot_in_chained_chunks_equals_the_single_run_though_a_worker_dies(local_ray, shots, tmp_path):
    out, marker = tmp_path / "farm", tmp_path / "killed-once"
    settings = {**SETTINGS, "dynamics": True}

    def dies_once_mid_chunk(job, progress):
        """The worker solving chunk 11:20 is killed after its third frame, once."""
        if job["label"] == "11:20" and not marker.exists():
            marker.touch()
            solved = progress.frame

            def frame(*args):
                solved(*args)
                if progress.done == 3:
                    os.kill(os.getpid(), signal.SIGKILL)
            progress.frame = frame
        return solve_chunk(job, progress)

    spec = FarmSpec(inputs=shots[:1], output_dir=out, chunk_frames=10, deform={"device": "cpu", "settings": settings})
    report = run_farm(spec, chunk_runner=dies_once_mid_chunk)
    assert marker.exists()  # the kill happened
    shot = report["shots"][0]
    assert shot["status"] == "done" and shot["mode"] == "chained"
    assert [c["frames"] for c in shot["chunks"]] == [[1, 10], [11, 20], [21, 30], [31, 40]]
    assert shot["removed_partial_files"] >= 1  # what the killed attempt had begun to write
    assert not [p for p in (out / "chunks").iterdir() if ".partial" in p.name]
    # Every frame once: the chunks' samples partition the shot, the clips switch at their starts.
    assert _chunk_frames(out / "chunks", "arm") == [float(t) for t in range(1, 41)]
    assert [read_chunk_metadata(Path(c["path"]))["mode"] for c in shot["chunks"]] == ["chained"] * 4
    assert _worst(out / "arm.preview.usda", _single_run(shots[0], tmp_path, settings)) <= 1e-6



def test_gpu_tasks_the_cluster_cannot_schedule_are_refused_at_once(local_ray, shots, tmp_path):
    if ray.cluster_resources().get("GPU", 0.0) >= 1:
        pytest.skip("this machine gives Ray a GPU")
    with pytest.raises(ValueError, match=r"--gpus-per-task 1: this machine has 0 GPU\(s\) for Ray"):
        run_farm(FarmSpec(inputs=shots[2:], output_dir=tmp_path / "farm", chunk_frames=10, gpus_per_task=1.0))


def test_starting_ray_keeps_the_runs_signal_handlers(tmp_path):
    """ray.init installs its own SIGINT/SIGTERM handlers and leaves them after ray.shutdown; the
    farm's handlers (which end the run and remove its partial files) must survive it."""
    import signal

    class RayThatTakesSignals:
        def init(self, **_):
            signal.signal(signal.SIGTERM, lambda *_: None)
            signal.signal(signal.SIGINT, lambda *_: None)

    def ours(*_):
        raise AssertionError("not called")

    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        signal.signal(signal.SIGTERM, ours)
        signal.signal(signal.SIGINT, ours)
        for address in (None, "127.0.0.1:6379"):
            _start_ray(RayThatTakesSignals(), FarmSpec(inputs=[], output_dir=tmp_path, chunk_frames=4, address=address))
            assert signal.getsignal(signal.SIGTERM) is ours and signal.getsignal(signal.SIGINT) is ours
    finally:
        for sig, handler in saved.items():
            signal.signal(sig, handler)
