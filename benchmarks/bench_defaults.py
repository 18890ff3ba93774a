"""Per-frame cost of the default constraint set on the usd-wg characters: the defaults against the
same settings without the bending term, without the volume term, without edge strain, and with the
pyramid and attraction terms only, solved side by side
(interleaved frame by frame, so that load on a shared machine hits every variant alike).

    python benchmarks/bench_defaults.py --device cuda:0 --characters CesiumMan Elephant

Prints and writes (``--json``) the median solve time per frame of each variant.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import warp as wp

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import characters  # noqa: E402
import pyramid_warp as pw  # noqa: E402

VARIANTS = {
    "defaults": {},
    "bending off": {"bending_weight": 0.0},
    "volume off": {"volume_weight": 0.0},
    "edge strain off": {"edge_strain_weight": 0.0},
    "pyramid only": {"volume_weight": 0.0, "edge_strain_weight": 0.0, "bending_weight": 0.0},
}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--characters", nargs="*", default=["CesiumMan", "Elephant"])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", type=Path)
    parser.add_argument("--cache", type=Path, default=Path(__file__).resolve().parent / ".cache")
    args = parser.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    device = wp.get_device(args.device)
    results = []
    for character in args.characters:
        mesh = characters.load_character(character, cache=args.cache)[0]
        deformers = {k: pw.Deformer(mesh.rest, mesh.counts, mesh.indices, config=pw.SolverConfig(**v), device=str(device))
                     for k, v in VARIANTS.items()}
        inputs = [wp.array(f.astype(np.float32), dtype=wp.vec3, device=device) for f in mesh.frames]
        for d in deformers.values():
            d.solve(inputs[0])  # compile, estimate rho, capture graphs
        times = {k: [] for k in VARIANTS}
        for _ in range(args.repeats):
            for frame in inputs:
                for k, d in deformers.items():
                    d.solve(frame)
                    times[k].append(d.stats.solve_ms)
        row = {"character": character, "points": len(mesh.rest), "frames": len(inputs), "device": str(device),
               "device_name": device.name, **{f"{k} ms": float(np.median(v)) for k, v in times.items()}}
        results.append(row)
        base = row["defaults ms"]
        print(f"{character} ({len(mesh.rest)} points, {device.name}): "
              + ", ".join(f"{k} {row[f'{k} ms']:.2f} ms ({row[f'{k} ms'] / base:.2f}x)" for k in VARIANTS))
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
