"""What USD authoring costs the frame loop's thread, for each place it can run.

    python benchmarks/bench_authoring.py [--points 100000] [--frames 240] [--device-ms 2.5]
                                         [--modes inline,thread,process] [--writers 1,2,4]
                                         [--repeats 2]

No solve: each frame, the loop fills the hand-over buffer with a precomputed frame (what the
device's one copy does), hands it over and then waits ``--device-ms`` (a sleep, which gives the GIL
up as a wait for the device does), the way the frame loop waits for the next frame's device work
after handing this one over.  A writer process is started a second before the timing, as deform
starts it before reading and binding.  So the frames per second printed are what the frame loop would reach
on a device that solves a frame in that time, and "loop" is the frame loop thread's own time per
frame in the hand-over calls.  ``--writers``: the "process" mode is measured with each of these
counts of writer processes (app/writer_pool.py; authoring ms is then summed over the writers).  The
modes alternate ``--repeats`` times in one process.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a source checkout

import numpy as np  # noqa: E402
from pxr import Sdf  # noqa: E402

from bench_pipeline import tube_size  # noqa: E402
from pyramid_warp import scenes  # noqa: E402
from pyramid_warp.app.background_writer import frame_writer  # noqa: E402
from pyramid_warp.app.outputs import OutputPlan  # noqa: E402
from pyramid_warp.app.writer_pool import WriterPool, register_pool_outputs  # noqa: E402
from pyramid_warp.app.writer_process import WriterProcess  # noqa: E402
from pyramid_warp.usd.stage import open_stage, read_stage_metrics  # noqa: E402
from pyramid_warp.usd.writer import DeltaLayerWriter, MeshOutput  # noqa: E402

MESH = Sdf.Path("/Arm/Body")


def run_mode(mode: str, scene: Path, folder: Path, frames: list[tuple[np.ndarray, np.ndarray]],
             device_ms: float, writers: int = 1) -> dict:
    stage = open_stage(scene)
    output = folder / f"out_{mode}.usdc"
    plan = OutputPlan()
    plan.add("-o", output)
    written = [output]
    if writers > 1:
        written += register_pool_outputs(plan, output, writers)
    delta = (output, scene, stage.GetRootLayer(), read_stage_metrics(stage), [MeshOutput(path=MESH, skinned=True)])
    count = len(frames[0][0])
    if mode == "process":  # started as deform starts it, before reading and binding, which take longer than this
        process = WriterProcess() if writers == 1 else WriterPool(WriterProcess(), writers)
        time.sleep(1.0)
    began = time.perf_counter()
    with plan:
        if mode != "process":
            writer = DeltaLayerWriter(*delta, plan)
        elif writers > 1:
            writer = process.open(*delta, {MESH: count}, plan, frames=len(frames), device="cpu", frames_in_flight=1)
        else:
            writer = process.open(*delta, {MESH: count}, plan, device="cpu", frames_in_flight=1)
        with writer, frame_writer(writer, {MESH: count}, "cpu", mode) as authoring:
            loop_s = 0.0
            for t, (points, extent) in enumerate(frames, start=1):
                t0 = time.perf_counter()
                buffer = authoring.buffer(MESH)
                buffer.points()[:] = points
                buffer.extent()[:] = extent
                authoring.author_pending()  # the frame before, as the frame loop does once this one is enqueued
                authoring.write(MESH, float(t), buffer)
                authoring.end_frame(float(t))
                loop_s += time.perf_counter() - t0
                time.sleep(device_ms * 1e-3)  # the device solving the next frame
            t0 = time.perf_counter()
            authoring.close()
            writer.finish()
            finish_s = time.perf_counter() - t0
            authoring_s = authoring.busy_s
        plan.commit()
    total_s = time.perf_counter() - began
    n = len(frames)
    size = sum(path.stat().st_size for path in written)
    for path in written:
        path.unlink()
    return {"mode": mode if writers == 1 else f"{mode}x{writers}", "frames_per_s": n / total_s,
            "loop_ms": 1e3 * loop_s / n, "authoring_ms": 1e3 * authoring_s / n, "finish_ms": 1e3 * finish_s,
            "bytes": size}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--points", type=int, default=100_000)
    parser.add_argument("--frames", type=int, default=240)
    parser.add_argument("--device-ms", type=float, default=2.5)
    parser.add_argument("--modes", default="inline,thread,process")
    parser.add_argument("--writers", default="1", help="writer-process counts for the process mode, e.g. 1,2,4")
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        rings, segments = tube_size(args.points)
        scene = scenes.write_arm_scene(folder / "arm.usdc", frames=args.frames, rings=rings, segments=segments)
        stage = open_stage(scene)
        count = len(stage.GetPrimAtPath(str(MESH)).GetAttribute("points").Get())
        rng = np.random.default_rng(7)
        base = rng.normal(size=(count, 3)).astype(np.float32)
        lower, upper = base.min(axis=0), base.max(axis=0)
        frames = [(base + np.float32(0.01 * t), np.array([lower, upper]) + np.float32(0.01 * t))
                  for t in range(args.frames)]
        print(f"{count} points, {args.frames} frames, device {args.device_ms} ms a frame (emulated)")
        print("mode       frames/s  loop ms/frame  authoring ms/frame  finish ms")
        for _ in range(args.repeats):
            for mode in args.modes.split(","):
                for writers in ([int(n) for n in args.writers.split(",")] if mode == "process" else [1]):
                    r = run_mode(mode, scene, folder, frames, args.device_ms, writers)
                    print(f"{r['mode']:10} {r['frames_per_s']:8.1f}  {r['loop_ms']:13.2f}  {r['authoring_ms']:18.2f}"
                          f"  {r['finish_ms']:9.1f}")


if __name__ == "__main__":
    main()
