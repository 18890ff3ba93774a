"""Folds of the arm scene at a sharp bend: RESULTS.md's "Folds at a sharp bend" (the known limit in
docs/concepts.md).

    python benchmarks/fold_study.py                                  # RESULTS.md's cases, defaults
    python benchmarks/fold_study.py --sizes 96x120 --bends 55 --iterations 200 \
        --variant edge_strain_min=0.6 --variant edge_strain_weight=0

Builds ``scenes.write_arm_scene`` (the demo's tube, 24 frames, the elbow easing to ``--bends``
degrees) at every ``--sizes`` tessellation (rings x segments), runs ``deform`` with a report at the
defaults plus each ``--variant`` (``key=value`` settings, comma-separated), and prints one table row
per case: the worst frame's new folds and flipped faces against the input (which has none), the
worst strain RMS, the frame of the most new folds, and the safeguard's rollbacks.  Quasi-static frames are solved independently
(each from its own input), so ``--frames`` may sample the shot; the folds peak mid-bend (frames
13-16 of the 110-degree shot), not at the end.  CPU by default; times are wall seconds.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a source checkout

from pyramid_warp import scenes  # noqa: E402
from pyramid_warp.app.frame_loop import deform  # noqa: E402
from pyramid_warp.app.options import DeformOptions  # noqa: E402


def parse_settings(text: str) -> dict:
    settings = {}
    for item in filter(None, text.split(",")):
        key, value = item.split("=", 1)
        try:
            settings[key] = float(value)
        except ValueError:
            settings[key] = value
    return settings


def fold_case(folder: Path, rings: int, segments: int, bend: float, settings: dict, frames: str | None,
              device: str) -> dict:
    """The worst frame's figures of one arm, bend and setting over the solved frames."""
    scene = folder / f"arm_{rings}x{segments}_{bend:g}.usdc"
    if not scene.exists():
        scenes.write_arm_scene(scene, frames=24, rings=rings, segments=segments, bend_degrees=bend)
    began = time.perf_counter()
    report = deform(DeformOptions(input=scene, output=folder / "out.usdc", device=device, frames=frames,
                                  settings=settings, write_preview=False, report=folder / "report.json"))
    rows = [row["meshes"]["/Arm/Body"] for row in report["per_frame"]]
    quality = [row["quality"] for row in rows]
    worst = max(range(len(rows)), key=lambda i: quality[i]["new_folds"])
    return {"points": report["meshes"][0]["points"], "new_folds": max(q["new_folds"] for q in quality),
            "flipped": max(q["flipped_faces"] for q in quality), "strain": max(q["strain_rms"] for q in quality),
            "worst_frame": report["per_frame"][worst]["time"] if quality[worst]["new_folds"] else None, "rollbacks": sum(r["rollbacks"] for r in rows),
            "wall_s": time.perf_counter() - began}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", nargs="*", default=["13x12", "48x60", "96x120"], help="rings x segments")
    parser.add_argument("--bends", nargs="*", type=float, default=[110.0, 55.0], help="elbow bend, degrees")
    parser.add_argument("--iterations", nargs="*", type=int, default=[20, 200])
    parser.add_argument("--variant", action="append", default=[], help="settings, key=value[,key=value]")
    parser.add_argument("--frames", default=None, help="frames to solve (deform --frames; default: all 24)")
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args(argv)
    variants = ["defaults", *args.variant]
    print("| setting | points | bend | iterations | new folds | flipped | strain RMS | worst frame | rollbacks | s |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    with tempfile.TemporaryDirectory(prefix="pyramid_warp_folds_") as tmp:
        for variant in variants:
            for size in args.sizes:
                rings, segments = (int(v) for v in size.split("x"))
                for bend in args.bends:
                    for iterations in args.iterations:
                        settings = {"iterations": iterations}
                        if variant != "defaults":
                            settings.update(parse_settings(variant))
                        r = fold_case(Path(tmp), rings, segments, bend, settings, args.frames, args.device)
                        print(f"| {variant} | {r['points']} | {bend:g} | {iterations} | {r['new_folds']} | "
                              f"{r['flipped']} | {r['strain']:.3f} | {r['worst_frame'] or '-'} | {r['rollbacks']} | "
                              f"{r['wall_s']:.1f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
