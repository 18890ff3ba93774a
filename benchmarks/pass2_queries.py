"""Pass 2's launch time against how many of its vertices query the collider's BVH: a probe, not
product code.

    python benchmarks/pass2_queries.py DEVICE [POINTS] [FRAMES]      # e.g. cuda:0 100000 60

Deforms the first FRAMES frames of ``bench_shot.py``'s production shot (the graded arm and its
animated mesh collider) with the production preset and ``cuda_graph`` off, and times every pass-2
launch on its own (CUDA events; the host clock on the CPU), reading back after each how many
vertices ran a BVH query in it (``CollisionRecords.queries``).  On a GPU a launch lasts as long as
its slowest thread, so whether its time follows the querying vertices says whether the queries set
it.
"""
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import warp as wp

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a source checkout
import bench_shot  # noqa: E402
import pyramid_warp as pw  # noqa: E402
from pyramid_warp.collision import pipeline as P  # noqa: E402


def timed_pass2(rows: list):
    """``CollisionPipeline.resolve_iterate`` wrapped to append (launch µs, vertices that queried,
    most queries of one vertex, how many of those had a cached face when the launch began) per
    launch to ``rows``."""
    resolve = P.CollisionPipeline.resolve_iterate

    def resolve_timed(self, x_prev, x_next):
        device = wp.get_device(self.device)
        before = self.state.records.queries.numpy().copy()
        cached = self.state.records.cache_face.numpy() >= 0
        wp.synchronize_device(device)
        began = time.perf_counter()
        if device.is_cuda:
            start, stop = wp.Event(device, enable_timing=True), wp.Event(device, enable_timing=True)
            wp.get_stream(device).record_event(start)
        resolve(self, x_prev, x_next)
        if device.is_cuda:
            wp.get_stream(device).record_event(stop)
        wp.synchronize_device(device)
        took = wp.get_event_elapsed_time(start, stop) * 1e3 if device.is_cuda else (time.perf_counter() - began) * 1e6
        queried = self.state.records.queries.numpy() - before
        rows.append((took, int((queried > 0).sum()), int(queried.max()), int(((queried > 0) & cached).sum())))

    return resolve_timed


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    device = argv[0] if argv else "cuda:0"
    points = int(argv[1]) if len(argv) > 1 else 100_000
    frames = int(argv[2]) if len(argv) > 2 else 40
    folder = Path(tempfile.mkdtemp())
    shot = bench_shot.write_shot_scene(folder / "shot.usdc", points, 1000, "graded")
    rows: list = []
    P.CollisionPipeline.resolve_iterate = timed_pass2(rows)
    pw.deform_stage(shot, folder / "out.usdc", device=device, frames=f"1:{frames}", preset="production",
                    authoring="inline", cuda_graph=False)
    r = np.array(rows[len(rows) // 4:])  # past the first frames (compilation, the first contacts)
    print(f"## pass 2 on the graded arm, {points} points, production, {len(r)} launches, {device}")
    print(f"launch us: median {np.median(r[:, 0]):.1f}, min {r[:, 0].min():.1f}, max {r[:, 0].max():.1f}")
    print(f"vertices querying a launch: median {np.median(r[:, 1]):.0f}, max {r[:, 1].max():.0f}; "
          f"most queries of one vertex {r[:, 2].max():.0f}; of the querying vertices, {r[:, 3].sum() / max(r[:, 1].sum(), 1):.2f} "
          f"had a cached face that did not decide")
    for low, high in ((0, 1), (1, 10), (10, 50), (50, 200), (200, 10**9)):
        chosen = (r[:, 1] >= low) & (r[:, 1] < high)
        if chosen.any():
            print(f"| {low}-{high} querying | {chosen.sum()} launches | median {np.median(r[chosen, 0]):.1f} us |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
