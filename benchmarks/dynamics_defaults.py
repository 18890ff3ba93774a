"""How the dynamics defaults were chosen: CesiumMan (a walk cycle) through ``deform --dynamics`` for a
grid of jiggle frequencies, damping ratios and masses, against the quasi-static solve with the same
attraction.  Prints per setting: the largest lag of the skin behind the skinned input and the
largest dynamic part (dynamic result minus the quasi-static one), both as shares of the diagonal.

    python3 benchmarks/dynamics_defaults.py [--frames 1:48] [--device cpu]

A reading of soft tissue on a walk: the dynamic part visible (above ~0.3 % of the diagonal, a few
millimetres on a 1.8 m character) and the lag never past ~2-3 % (limbs must not trail).
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
import tempfile
from pathlib import Path

import numpy as np
import warp as wp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pxr import Usd, UsdGeom  # noqa: E402

from pyramid_warp.app.frame_loop import deform  # noqa: E402
from pyramid_warp.app.options import DeformOptions  # noqa: E402

ASSET = Path(__file__).resolve().parents[2] / "shared/assets/usd-wg/CesiumMan.usdz"
MESH = "/CesiumMan/Geom/Z_UP/Armature/Skeleton_torso_joint_1_3/Cesium_Man_2"


def points_by_frame(report: dict) -> dict[float, np.ndarray]:
    stage = Usd.Stage.Open(report["preview"])
    prim = stage.GetPrimAtPath(MESH)
    out = {}
    for row in report["per_frame"]:
        t = row["time"]
        local = np.asarray(UsdGeom.Mesh(prim).GetPointsAttr().Get(t), dtype=np.float64)
        out[t] = local
    return out


def run(asset: Path, folder: Path, name: str, frames: str, device: str, settings: dict) -> dict:
    options = DeformOptions(input=asset, output=folder / f"{name}.usdc", meshes=(MESH,), frames=frames,
                                     device=device, settings={"non_manifold": "freeze", **settings}, state_every=0)
    return deform(options)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--asset", type=Path, default=ASSET, help="CesiumMan.usdz (default: the shared assets)")
    parser.add_argument("--frames", default="1:48")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--frequencies", default="2,3,4,6")
    parser.add_argument("--dampings", default="0.3,0.5,0.8")
    parser.add_argument("--masses", default="1e-4,1e-3,1e-2")
    args = parser.parse_args()
    wp.config.log_level = wp.LOG_WARNING
    if not args.asset.is_file():
        sys.exit(f"{args.asset} not found (pass --asset)")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        print(f"device {args.device}, frames {args.frames}; shares of the input's bounding-box diagonal")
        print(f"{'f Hz':>5} {'zeta':>5} {'mass':>7} {'max lag':>8} {'mean lag':>8} {'dynamic part':>12} {'ms/frame':>8}")
        for f, zeta, mass in itertools.product(*(map(float, a.split(",")) for a in (args.frequencies, args.dampings, args.masses))):
            k = mass * (2.0 * math.pi * f) ** 2
            dyn = run(args.asset, folder, "dyn", args.frames, args.device, {"dynamics": True, "jiggle_frequency": f,
                                                                 "jiggle_damping": zeta, "mass": mass})
            static = run(args.asset, folder, "static", args.frames, args.device, {"attract_weight": k})
            a, b = points_by_frame(dyn), points_by_frame(static)
            diagonal = np.linalg.norm(np.ptp(next(iter(a.values())), axis=0))
            part = max(np.linalg.norm(a[t] - b[t], axis=1).max() for t in a) / diagonal
            lags = [row["meshes"][MESH]["dynamics"]["lag_share"] for row in dyn["per_frame"]]
            ms = np.mean([row["solve_ms"] for row in dyn["per_frame"]])
            print(f"{f:5g} {zeta:5g} {mass:7.0e} {max(lags):8.2%} {np.mean(lags):8.2%} {part:12.2%} {ms:8.1f}", flush=True)


if __name__ == "__main__":
    main()
