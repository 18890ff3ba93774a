"""Do the authoring modes write the same shot?  Deforms each usd-wg character (or the stages named)
once per mode on one device and compares every time sample of the delta layers, bit for bit.

    python3 benchmarks/authoring_agreement.py --device cuda:0 --modes auto,inline,thread [STAGE ...]

Prints one row per stage and mode (where authoring ran, frames, frame-loop seconds, samples that
differ from the first mode's) and exits 1 when any sample differs.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]  # run from a source checkout; the tests' comparison

from characters import ASSETS, CHARACTERS  # noqa: E402
from usd_test_helpers import layer_samples  # noqa: E402

from pyramid_warp.app.frame_loop import deform  # noqa: E402
from pyramid_warp.app.options import DeformOptions  # noqa: E402
from pyramid_warp.app.progress import Progress  # noqa: E402


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("stages", nargs="*", help="default: the usd-wg characters")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--modes", default="auto,inline,thread", help="authoring modes, comma-separated")
    args = parser.parse_args(argv)
    stages = [Path(s) for s in args.stages] or [ASSETS / name for name in CHARACTERS.values()]
    modes = args.modes.split(",")
    differing = 0
    with tempfile.TemporaryDirectory() as folder:
        for stage in stages:
            first = None
            for mode in modes:
                output = Path(folder) / mode / f"{stage.stem}.usdc"
                output.parent.mkdir(exist_ok=True)
                report = deform(DeformOptions(input=stage, output=output, device=args.device, authoring=mode),
                                Progress(quiet=True))
                samples = layer_samples(output)
                first = samples if first is None else first
                changed = len(first.keys() ^ samples.keys()) + sum(first[k] != samples[k] for k in first.keys() & samples.keys())
                differing += changed
                summary = report["summary"]
                loop_s = summary["read_s"] + summary["solve_s"] + summary["write_s"]
                print(f"{stage.name:34s} {mode:7s} ran {summary['authoring']:7s} {summary['frames']:5d} frames "
                      f"{len(samples):6d} samples, frame loop {loop_s:7.3f} s, differing {changed}")
    print("same shot in every mode" if differing == 0 else f"{differing} samples differ")
    return 0 if differing == 0 else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
