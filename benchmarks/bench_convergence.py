"""Speed against accuracy: how far from its converged result a frame ends at a given iteration count,
per solver, beside what the report says about it (the residual and the remaining-distance estimate),
the skin-quality figures and the time per frame, side by side in one process on one device.

    python benchmarks/bench_convergence.py                        # the four arm sizes, frame 24
    python benchmarks/bench_convergence.py --sizes 158 1190 --characters CesiumMan
    python benchmarks/bench_convergence.py --sizes --shot 1192 --shot-frames 6 12 18 24   # warm start study
    python benchmarks/bench_convergence.py --sizes --shot 19882 --reference-iterations 8000

The input is the demo arm (``scenes.write_arm_scene``, the elbow bending 110 degrees) at its most
bent frame, solved as ``deform`` solves it (painted attraction map, scale-safe heights, the
production settings otherwise).  The reference is the same solve in float64, Chebyshev, iterated until
the residual (the un-accelerated update over the diagonal) is below ``--reference-tolerance``, then
continued to a tenth of it: the change of that continuation is reported as the reference's own
uncertainty.  Errors are RMS and max over the vertices of |x - x_ref|, as shares of the input's
bounding-box diagonal, and as a share of the converged move |x_ref - input|.

``--shot`` measures a temporal warm start (each frame starting from its input plus the previous
frame's solved displacement) against the cold start the solver uses, over frames 1..24 of the arm,
against per-frame converged references at ``--shot-frames``.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import warp as wp

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import characters  # noqa: E402
import pyramid_warp as pw  # noqa: E402
from pyramid_warp import scenes  # noqa: E402
from pyramid_warp.core.validation import bbox_diagonal  # noqa: E402
from pyramid_warp.quality import bind_quality, fold_mask, frame_quality  # noqa: E402
from pyramid_warp.solver.state import SolverControl, SolverState  # noqa: E402

HERE = Path(__file__).resolve().parent
#: Arm tube resolutions (rings, segments) by vertex count.
ARMS = {158: (13, 12), 1192: (35, 34), 4762: (70, 68), 19882: (142, 140)}
ITERATIONS = (5, 10, 20, 40, 80, 160, 320)
SOLVERS = ("chebyshev", "jacobi")
SLOW_RHO = "chebyshev, rho = 1 - restoring share"
#: Iterations allowed for a reference (it stops at the tolerance first), in restarted chunks.
REFERENCE_ITERATIONS = 40_000
REFERENCE_CHUNK = 1_000


class Case:
    """One mesh and its input frames, with what ``deform`` would solve it with."""

    def __init__(self, label, rest, counts, indices, frames, attract, changes):
        self.label, self.rest, self.counts, self.indices = label, rest, counts, indices
        self.frames, self.attract, self.changes = frames, attract, changes

    def deformer(self, device, **settings) -> pw.Deformer:
        config = pw.SolverConfig.preset("production", **{**self.changes, **settings})
        return pw.Deformer(self.rest, self.counts, self.indices, config=config, device=device)


def arm_case(num_points: int, folder: Path, device: str = "cpu") -> Case:
    from pxr import Usd, UsdGeom

    rings, segments = ARMS[num_points]
    path = scenes.write_arm_scene(folder / f"arm_{num_points}.usda", rings=rings, segments=segments)
    mesh = characters._read("arm", path, 1, str(device))[0]
    stage = Usd.Stage.Open(str(path))
    body = stage.GetPrimAtPath("/Arm/Body")
    attract = np.asarray(UsdGeom.PrimvarsAPI(body).GetPrimvar("pyramid:attract").Get(), dtype=np.float64)
    return Case(f"arm {num_points}", mesh.rest, mesh.counts, mesh.indices, mesh.frames, attract,
                {"height_mode": "scale_safe"})


def character_case(name: str, device: str = "cpu") -> Case:
    mesh = characters.load_character(name, cache=HERE / ".cache", device=str(device))[0]
    return Case(name, mesh.rest, mesh.counts, mesh.indices, mesh.frames, None, {})


def solve_from(deformer: pw.Deformer, case: Case, points: np.ndarray, start: np.ndarray | None):
    """One quasi-static solve of ``points`` starting from ``start`` (the input when None); returns
    the result (mesh order, float64), its stats and the wall time in ms."""
    model = deformer.model
    target = deformer.input_state.points
    target.assign(deformer.to_solver(points).astype(model.numpy_dtype))
    weights = deformer._cached_weights(pw.PaintedMaps(attract=case.attract), None)
    state_in = deformer.input_state if start is None else SolverState(
        wp.array(deformer.to_solver(start).astype(model.numpy_dtype), dtype=model.vec3, device=deformer.device))
    began = time.perf_counter()
    deformer.solver.step(state_in, deformer.result_state, SolverControl(target, weights))
    stats = deformer.solver.collect_stats()
    result = deformer.from_solver(deformer.result_state.points.numpy().astype(np.float64))
    return result, stats, (time.perf_counter() - began) * 1e3


def converge(case: Case, points: np.ndarray, tolerance: float, device, start=None,
             max_iterations: int = REFERENCE_ITERATIONS):
    """float64 Chebyshev from ``start`` (the input when None) until the residual is at most
    ``tolerance``, in chunks of ``REFERENCE_CHUNK`` iterations each restarted from the last (the loop
    launches every configured iteration, so one long solve would cost its full length)."""
    deformer = case.deformer(device, precision="float64", iterations=REFERENCE_CHUNK, tolerance=tolerance)
    iterations = 0
    for _ in range(max(max_iterations // REFERENCE_CHUNK, 1)):
        start, stats, _ = solve_from(deformer, case, points, start)
        iterations += stats.iterations
        if stats.converged:
            break
    return start, iterations, stats.final_residual


def reference(case: Case, points: np.ndarray, tolerance: float, device,
              max_iterations: int = REFERENCE_ITERATIONS) -> tuple[np.ndarray, dict]:
    """The converged float64 solve of ``points`` and how settled it is."""
    began = time.perf_counter()
    ref, iterations, residual = converge(case, points, tolerance, device, None, max_iterations)
    ref2, iterations2, residual2 = converge(case, points, 0.1 * tolerance, device, ref, max_iterations)
    diagonal = bbox_diagonal(points)
    info = {"iterations": iterations, "residual": residual, "continued_iterations": iterations2,
            "continued_residual": residual2, "continuation_change_rms": rms_share(ref2, ref, diagonal),
            "seconds": time.perf_counter() - began}
    return ref2, info


def decay_estimate(stats) -> float:
    """A plainer decay estimate than the report's, for comparison (one window, no gap safety, no
    restoring-share bound): the last residual over 1 - lambda, with
    lambda the sweep's slow eigenvalue read from the residual's decay q per iteration over the checks
    of the run's second half (plain sweeps decay by lambda, Chebyshev with rho by the larger root of
    z^2 - omega lambda z + omega - 1, omega = 2 / (1 + sqrt(1 - rho^2)))."""
    r, k = stats.residual_history, stats.residual_iterations.astype(np.float64)
    if r.size < 2 or not r[-1] > 0.0:
        return float("nan")
    first = min(int(np.flatnonzero(k >= 0.5 * k[-1])[0]), r.size - 2)
    q = (r[-1] / r[first]) ** (1.0 / (k[-1] - k[first]))
    rho = stats.rho  # 0 for plain sweeps and for runs no longer than the Chebyshev delay
    omega = 2.0 / (1.0 + np.sqrt(1.0 - rho * rho)) if rho > 0.0 else 1.0
    slow = (q * q + omega - 1.0) / (omega * q)
    return float(r[-1] / (1.0 - slow)) if q < 1.0 and slow < 1.0 else float("inf")


def rms_share(a, b, diagonal) -> float:
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))) / diagonal)


def max_share(a, b, diagonal) -> float:
    return float(np.max(np.linalg.norm(a - b, axis=1)) / diagonal)


def bench_case(case: Case, frame_index: int, device, iterations, repeats: int, tolerance: float,
               max_iterations: int = REFERENCE_ITERATIONS) -> dict:
    points = case.frames[frame_index]
    diagonal = bbox_diagonal(points)
    ref, ref_info = reference(case, points, tolerance, device, max_iterations)
    move_rms, move_max = rms_share(ref, points, diagonal), max_share(ref, points, diagonal)
    q = bind_quality(case.rest, case.counts, case.indices, device=str(device))
    input_folds = fold_mask(q, q.welding.collapse(points))
    variants = {(s, n): case.deformer(device, solver=s, iterations=n) for s in SOLVERS for n in iterations}
    # A candidate the solver does not use: Chebyshev with rho = 1 - restoring share, the eigenvalue
    # of the slow sliding modes (the automatic probe from rest-pose noise reads faster modes).
    probe = variants[(SOLVERS[0], iterations[-1])]
    solve_from(probe, case, points, None)  # uploads the weights the share is of
    slow_rho = 1.0 - probe.solver.restoring_share
    for n in iterations:
        variants[(SLOW_RHO, n)] = case.deformer(device, solver="chebyshev", iterations=n, rho=round(slow_rho, 6))
    results = {key: solve_from(d, case, points, None) for key, d in variants.items()}  # warm: rho probe, kernels
    times = {key: [] for key in variants}
    for _ in range(repeats):  # alternate the variants so that the machine's load hits them alike
        for key, d in variants.items():
            results[key] = solve_from(d, case, points, None)
            times[key].append(results[key][2])
    rows = []
    for (solver, n), (out, stats, _) in results.items():
        error_rms = rms_share(out, ref, diagonal)
        quality = frame_quality(q, out, points, input_folds)
        rows.append({
            "solver": solver, "iterations": n, "ms_per_frame": float(np.median(times[(solver, n)])),
            "error_rms": error_rms, "error_max": max_share(out, ref, diagonal),
            "remaining_share": error_rms / move_rms if move_rms > 0 else 0.0,
            "residual": stats.final_residual, "remaining_estimate": stats.remaining_estimate,
            "estimate_ratio": stats.remaining_estimate / error_rms if error_rms > 0 else None,
            "decay_estimate_ratio": decay_estimate(stats) / error_rms if error_rms > 0 else None,
            "rollbacks": stats.rollbacks, "rho": stats.rho,
            "residual_history": stats.residual_history.tolist(),
            "residual_iterations": stats.residual_iterations.tolist(),
            "strain_rms": quality["strain_rms"], "new_folds": quality["new_folds"],
        })
    reference_quality = frame_quality(q, ref, points, input_folds)
    return {"mesh": case.label, "points": len(case.rest), "frame": frame_index + 1, "reference": ref_info,
            "converged_move_rms": move_rms, "converged_move_max": move_max,
            "input_strain_rms": frame_quality(q, points)["strain_rms"],
            "reference_strain_rms": reference_quality["strain_rms"], "reference_new_folds": reference_quality["new_folds"],
            "rows": rows}


def shot_study(case: Case, device, iterations, eval_frames, tolerance: float,
               max_iterations: int = REFERENCE_ITERATIONS) -> dict:
    """Cold against warm start over the whole shot, at the frames with references."""
    refs = {f: reference(case, case.frames[f - 1], tolerance, device, max_iterations)[0] for f in eval_frames}
    out = {"mesh": case.label, "points": len(case.rest), "frames": f"1:{len(case.frames)}", "per_iterations": []}
    for n in iterations:
        deformer = case.deformer(device, iterations=n)
        previous = None
        rows = []
        for f, points in enumerate(case.frames, start=1):
            cold, _, cold_ms = solve_from(deformer, case, points, None)
            start = None if previous is None else points + (previous - case.frames[f - 2])
            warm, _, warm_ms = solve_from(deformer, case, points, start)
            previous = warm
            if f in refs:
                diagonal = bbox_diagonal(points)
                cold_error, warm_error = rms_share(cold, refs[f], diagonal), rms_share(warm, refs[f], diagonal)
                rows.append({"frame": f, "move_rms": rms_share(refs[f], points, diagonal), "cold_error_rms": cold_error,
                             "warm_error_rms": warm_error, "warm_over_cold": warm_error / cold_error if cold_error else None,
                             "cold_ms": cold_ms, "warm_ms": warm_ms})
        out["per_iterations"].append({"iterations": n, "frames": rows})
    return out


def markdown(results: dict, iterations=(20, 80, 320)) -> str:
    """The table in RESULTS.md: per mesh and iteration count, the remaining share of the converged move for
    each solver, what the report says (residual, the estimate over the true distance), the skin
    figures and the time, Chebyshev (the default solver) unless named."""
    header = ("| mesh | it | remaining: Chebyshev / Jacobi / slow rho | error RMS (diag) | residual | estimate / true |"
              " strain RMS | new folds | ms / frame |")
    lines = [header, "|" + " --- |" * 9]
    for case in results["cases"].values():
        rows = {(r["solver"], r["iterations"]): r for r in case["rows"]}
        for n in iterations:
            c, j, s = rows.get(("chebyshev", n)), rows.get(("jacobi", n)), rows.get((SLOW_RHO, n))
            if c is None:
                continue
            shares = " / ".join(f"{r['remaining_share']:.2f}" if r else "-" for r in (c, j, s))
            lines.append(f"| {case['mesh']} | {n} | {shares} | {c['error_rms']:.1e} | {c['residual']:.1e} |"
                         f" {c['estimate_ratio']:.2f} (Jacobi {j['estimate_ratio']:.2f}) | {c['strain_rms']:.3f} |"
                         f" {c['new_folds']} | {c['ms_per_frame']:.0f} |")
        lines.append(f"| {case['mesh']} | converged | move {case['converged_move_rms']:.1e} RMS,"
                     f" {case['converged_move_max']:.1e} max | | | | {case['reference_strain_rms']:.3f} |"
                     f" {case['reference_new_folds']} | |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--sizes", type=int, nargs="*", default=sorted(ARMS), choices=sorted(ARMS))
    parser.add_argument("--characters", nargs="*", default=[], choices=sorted(characters.CHARACTERS))
    parser.add_argument("--iterations", type=int, nargs="+", default=list(ITERATIONS))
    parser.add_argument("--frame", type=int, default=24, help="arm frame solved (1-based; 24 is the most bent)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--reference-tolerance", type=float, default=1e-11)
    parser.add_argument("--shot", type=int, nargs="*", default=[], choices=sorted(ARMS))
    parser.add_argument("--shot-iterations", type=int, nargs="+", default=[20, 80])
    parser.add_argument("--shot-frames", type=int, nargs="+", default=[6, 12, 18, 24])
    parser.add_argument("--output", type=Path, default=HERE / "results" / "convergence.json")
    parser.add_argument("--table", action="store_true", help="print RESULTS.md's table from --output and stop")
    parser.add_argument("--reference-iterations", type=int, default=REFERENCE_ITERATIONS,
                        help="most iterations of a reference and of its continuation each")
    args = parser.parse_args()
    if args.table:
        print(markdown(json.loads(args.output.read_text())))
        return
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    device = wp.get_device(args.device)
    results = json.loads(args.output.read_text()) if args.output.is_file() else {}
    results["device"] = f"{device} ({platform.processor() or platform.machine()})"
    results.setdefault("cases", {})
    results.setdefault("shots", {})
    with tempfile.TemporaryDirectory() as folder:
        cases = [arm_case(n, Path(folder)) for n in args.sizes]
        for case in cases + [character_case(c) for c in args.characters]:
            frame = args.frame - 1 if case.label.startswith("arm") else len(case.frames) // 2
            began = time.perf_counter()
            entry = bench_case(case, frame, str(device), args.iterations, args.repeats, args.reference_tolerance,
                               args.reference_iterations)
            results["cases"][case.label] = entry
            print(f"{case.label}: reference {entry['reference']}, {time.perf_counter() - began:.0f} s", flush=True)
            for row in entry["rows"]:
                print(f"  {row['solver']:9s} {row['iterations']:4d} it  error {row['error_rms']:.2e} / {row['error_max']:.2e}"
                      f"  ({row['remaining_share']:.2f} of the move)  residual {row['residual']:.1e}"
                      f"  estimate {row['remaining_estimate']:.2e} (x{row['estimate_ratio'] or 0:.2f},"
                      f" decay x{row['decay_estimate_ratio'] or 0:.2f})"
                      f"  strain {row['strain_rms']:.4f}  new folds {row['new_folds']}  {row['ms_per_frame']:.1f} ms", flush=True)
            args.output.write_text(json.dumps(results, indent=1))
        for n in args.shot:
            case = next(c for c in cases if len(c.rest) == n) if n in args.sizes else arm_case(n, Path(folder))
            study = shot_study(case, str(device), args.shot_iterations, args.shot_frames, args.reference_tolerance,
                               args.reference_iterations)
            results["shots"][case.label] = study
            for block in study["per_iterations"]:
                for row in block["frames"]:
                    print(f"  shot {case.label} {block['iterations']} it frame {row['frame']}: cold {row['cold_error_rms']:.2e}"
                          f" warm {row['warm_error_rms']:.2e} (x{row['warm_over_cold']:.2f})", flush=True)
            args.output.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
