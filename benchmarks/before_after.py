"""Whether two commits deform the same shots: ``pyramid-warp deform`` from two source checkouts on the
demo arm and the usd-wg characters, one constraint set for both, compared per mesh and time code.

    git archive 4ba828b | tar -x -C /tmp/before
    python benchmarks/before_after.py /tmp/before [AFTER_DIR] [--solver jacobi] [--heights absolute]
                                      [--iterations 20] [--rho 0.9] [--cases arm,CesiumMan]

AFTER_DIR defaults to this checkout.  The constraint set is the one every commit since 4ba828b
solves alike: the pyramid term and attraction, no edge strain, volume or bending, a fixed rho (the
automatic one moved to a ladder), ``divergence_ratio`` 10.  Each checkout writes the arm with its
own ``scenes.write_arm_scene`` (the attribute spellings changed), and runs on the CPU.

Printed per mesh: the largest and the mean over time codes of max |after - before| over the rest
bounding-box diagonal, and the same between BEFORE in float32 and in float64: the yardstick, since
a frame whose iteration amplifies rounding (the arm's sharp bend) differs as much between two
precisions of one commit as between the commits.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from pxr import Sdf, Usd, UsdGeom

CHECKOUT = Path(__file__).resolve().parents[1]
# This checkout's package and the tests' helpers (the meshes deform chooses on a character).
sys.path[:0] = [str(Path(__file__).resolve().parent), str(CHECKOUT), str(CHECKOUT / "tests")]
from characters import ASSETS, CHARACTERS  # noqa: E402
from usd_test_helpers import skinned_prim_paths  # noqa: E402

from pyramid_warp.core.validation import bbox_diagonal  # noqa: E402

ARM_MESH = "/Arm/Body"


def deform(root: Path, source: Path, meshes: list[str], output: Path, settings: dict, precision: str) -> Path:
    names = {"edge_strain_weight": 0, "volume_weight": 0, "divergence_ratio": 10, "precision": precision, **settings}
    settings_module = root / "pyramid_warp/settings.py"  # config.py before the restructure
    if settings_module.exists() and "bending_weight" in settings_module.read_text():
        names["bending_weight"] = 0
    args = [sys.executable, "-m", "pyramid_warp", "deform", str(source), "-o", str(output), "--device", "cpu",
            "--quiet", *[a for m in meshes for a in ("--mesh", m)], *[a for k, v in names.items() for a in ("--set", f"{k}={v}")]]
    if "--no-preview" in (root / "pyramid_warp/cli.py").read_text():
        args.append("--no-preview")
    run = subprocess.run(args, cwd=root, env=dict(os.environ, PYTHONPATH=str(root)), capture_output=True, text=True)
    if run.returncode:
        raise SystemExit(f"{root}: deform {source.name} failed:\n{run.stderr[-3000:]}")
    return output


def arm_scene(root: Path, folder: Path) -> Path:
    path = folder / f"arm_{abs(hash(str(root)))}.usda"
    code = f"from pyramid_warp import scenes; scenes.write_arm_scene({str(path)!r})"
    subprocess.run([sys.executable, "-c", code], cwd=root, env=dict(os.environ, PYTHONPATH=str(root)), check=True)
    return path


def sampled_points(layer_path: Path, mesh: str) -> dict[float, np.ndarray]:
    layer = Sdf.Layer.FindOrOpen(str(layer_path))
    path = Sdf.Path(mesh + ".points")
    return {t: np.asarray(layer.QueryTimeSample(path, t), np.float64) for t in layer.ListTimeSamplesForPath(path)}


def difference(a: Path, b: Path, mesh: str, diagonal: float) -> tuple[float, float, float]:
    """(largest, time code of it, mean) over the shared time codes of max |a - b| / diagonal."""
    pa, pb = sampled_points(a, mesh), sampled_points(b, mesh)
    times = sorted(set(pa) & set(pb))
    if not times or len(times) != len(pa) or len(times) != len(pb):
        raise SystemExit(f"{mesh}: the two runs wrote different time codes ({len(pa)} and {len(pb)})")
    errors = np.array([np.abs(pa[t] - pb[t]).max() / diagonal for t in times])
    return float(errors.max()), times[int(errors.argmax())], float(errors.mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("before", type=Path)
    parser.add_argument("after", type=Path, nargs="?", default=CHECKOUT)
    parser.add_argument("--solver", default="chebyshev", choices=("jacobi", "chebyshev"))
    parser.add_argument("--heights", default="absolute", choices=("absolute", "scale_safe"))
    parser.add_argument("--iterations", type=int, default=20)
    parser.add_argument("--rho", type=float, default=0.9)
    parser.add_argument("--cases", default="arm," + ",".join(CHARACTERS))
    args = parser.parse_args()
    settings = {"iterations": args.iterations, "solver": args.solver, "rho": args.rho, "height_mode": args.heights}
    print(f"{args.solver}, {args.heights} heights, {args.iterations} iterations, rho {args.rho}; "
          f"before {args.before}, after {args.after}")
    print(f"{'mesh':52s} {'points':>6s} {'after vs before: max (t), mean':>34s} {'before f32 vs f64: max, mean':>30s}")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for case in args.cases.split(","):
            if case == "arm":
                sources = {root: arm_scene(root, folder) for root in (args.before, args.after)}
                meshes = [ARM_MESH]
            else:
                sources = dict.fromkeys((args.before, args.after), ASSETS / CHARACTERS[case])
                meshes = skinned_prim_paths(Usd.Stage.Open(str(sources[args.after])))
            outputs = {tag: deform(root, sources[root], meshes, folder / f"{case}_{tag}.usdc", settings, precision)
                       for tag, root, precision in (("before", args.before, "float32"), ("after", args.after, "float32"),
                                                    ("before64", args.before, "float64"))}
            stage = Usd.Stage.Open(str(sources[args.after]))
            for mesh in meshes:
                rest = np.asarray(UsdGeom.Mesh(stage.GetPrimAtPath(mesh)).GetPointsAttr().Get(), np.float64)
                diagonal = bbox_diagonal(rest)
                worst, at, mean = difference(outputs["before"], outputs["after"], mesh, diagonal)
                spread, _, spread_mean = difference(outputs["before"], outputs["before64"], mesh, diagonal)
                print(f"{case + ':' + mesh.rsplit('/', 1)[-1]:52s} {len(rest):6d} {worst:14.2e} ({at:6g}) {mean:10.2e}"
                      f" {spread:16.2e} {spread_mean:12.2e}", flush=True)


if __name__ == "__main__":
    main()
