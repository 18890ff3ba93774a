"""The speed-accuracy study: how far from its converged result a frame ends, what that costs, and
what the skin looks like, for every solver setting a user can choose, on generated meshes and on the
usd-wg characters.

    python -m benchmarks.study --tiny                                  # CI: a few hundred vertices, seconds
    python -m benchmarks.study --meshes tube:10000 arm:4762 CesiumMan  # the CPU study of RESULTS.md
    python -m benchmarks.study --device cuda:0 --meshes tube:10000 tube:100000 tube:1000000 arm:19882 \\
        CesiumMan RiggedFigure RiggedSimple Elephant --output benchmarks/results/study_cuda.json
    python -m benchmarks.study --plot benchmarks/results/study_cpu.json benchmarks/results/study_cuda.json

(``python benchmarks/study.py ...`` runs the same.)  Meshes: ``tube:N`` is a closed (capped) tube of
about N vertices bent 110 degrees at its middle as linear blend skinning bends it, with an
attraction map lower at the elbow; ``arm:N`` is the demo arm (``scenes.write_arm_scene``) at its most
bent frame, read through USD as ``deform`` reads it; a character name is its first skinned mesh at
the middle frame of its animation.

Per mesh, every configuration of :data:`SWEEP` (or ``--tiny``'s) is solved from the input, at every
iteration count of its row, and compared with the converged float64 solve of the same energy
(``bench_convergence.reference``: Chebyshev in float64 to ``--reference-tolerance``, then continued to
a tenth of it; the continuation's change is the reference's own uncertainty, kept in the output).
A configuration that changes the energy (a term off, another height mode) has its own reference, so
its error is the solver's, and its skin figures say what the term buys.  Every row: time per frame
(median of ``--repeats`` runs, alternated so that the machine's load hits them alike) and per
iteration run, the error against the reference (RMS and max over the vertices, as shares of the
input's bounding-box diagonal, and the RMS as a share of the converged move), the skin figures of
``pyramid_warp.quality`` (strain, dihedral, volume, folds), the final residual, the solver's own
remaining estimate and its ratio to the measured error, rollbacks, and the iterations run (fewer
than the cap where a tolerance or an accuracy target stopped the frame).  Per mesh, ``estimate``
summarises how often and by how much the estimate is below the measured error, over every row and
at the accuracy stops (:func:`estimate_summary`).

Rows go to ``--output`` (JSON, one file per device) and beside it as CSV; ``--plot`` draws the
pictures of RESULTS.md "Speed and accuracy" from one or more such files (``study_plots.py``, needs
matplotlib: ``pip install ".[bench]"``).
"""

from __future__ import annotations

import argparse
import csv
import json
import platform
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import warp as wp

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import bench_convergence as convergence  # noqa: E402
import characters  # noqa: E402
from pyramid_warp import scenes  # noqa: E402
from pyramid_warp.core.validation import bbox_diagonal  # noqa: E402
from pyramid_warp.quality import bind_quality, fold_mask, frame_quality  # noqa: E402
from pyramid_warp.settings import PRESETS, SolverConfig  # noqa: E402

HERE = Path(__file__).resolve().parent
#: Settings that change the solver's path but not the energy it minimises: configurations that
#: differ only in these share one converged reference.
SOLVER_ONLY = frozenset({"solver", "iterations", "tolerance", "accuracy", "rho", "rho_margin", "chebyshev_delay", "gamma",
                         "check_interval", "divergence_ratio", "precision", "cuda_graph"})
#: A rho fixed by hand: the sliding mode's eigenvalue measured on the demo arm (issue 24).
FIXED_RHO = 0.997


@dataclass(frozen=True)
class Configuration:
    """One row family of the study: a label, the settings over the production preset, and the
    iteration counts (the cap, for a tolerance or an accuracy target) it is solved at."""

    label: str
    settings: dict = field(default_factory=dict)
    iterations: tuple = (20,)

    @property
    def keeps_iterations(self) -> bool:
        """A stopped configuration's cap and a preset's count are theirs, not the sweep's counts."""
        return bool({"tolerance", "accuracy"} & set(self.settings)) or self.label.startswith("preset ")

    @property
    def energy_key(self) -> tuple:
        """The settings that change the energy solved (the bind resolves an automatic height mode)."""
        return tuple(sorted((k, v) for k, v in self.settings.items() if k not in SOLVER_ONLY))


ALL_ITERATIONS = (1, 5, 20, 80, 320, 1000)
SOME_ITERATIONS = (20, 80, 320)
#: The full sweep: solvers over the whole iteration range, the other choices at the counts users run.
SWEEP = (
    Configuration("chebyshev", {}, ALL_ITERATIONS),
    Configuration("jacobi", {"solver": "jacobi"}, ALL_ITERATIONS),
    Configuration(f"chebyshev, rho {FIXED_RHO}", {"rho": FIXED_RHO}, ALL_ITERATIONS),
    Configuration("chebyshev, float64", {"precision": "float64"}, SOME_ITERATIONS),
    Configuration("height absolute", {"height_mode": "absolute"}, SOME_ITERATIONS),
    Configuration("height scale_safe", {"height_mode": "scale_safe"}, SOME_ITERATIONS),
    Configuration("no edge strain", {"edge_strain_weight": 0.0}, SOME_ITERATIONS),
    Configuration("no bending", {"bending_weight": 0.0}, SOME_ITERATIONS),
    Configuration("no volume", {"volume_weight": 0.0}, SOME_ITERATIONS),
    Configuration("pyramid only", {"edge_strain_weight": 0.0, "bending_weight": 0.0, "volume_weight": 0.0},
                  SOME_ITERATIONS),
    Configuration("tolerance 1e-6", {"tolerance": 1e-6}, (1000,)),
    Configuration("accuracy 1e-3", {"accuracy": 1e-3}, (2000,)),
    Configuration("accuracy 1e-4", {"accuracy": 1e-4}, (2000,)),
    Configuration("accuracy 1e-5", {"accuracy": 1e-5}, (4000,)),
    Configuration("jacobi, accuracy 1e-4", {"solver": "jacobi", "accuracy": 1e-4}, (8000,)),
    Configuration("two-level", {"coarse_correction": True}, SOME_ITERATIONS),
    Configuration("two-level, accuracy 1e-4", {"coarse_correction": True, "accuracy": 1e-4}, (2000,)),
    *(Configuration(f"preset {name}", {k: v for k, v in settings.items() if k != "iterations"},
                    (settings.get("iterations", SolverConfig.iterations),))
      for name, settings in PRESETS.items()),
)
#: ``--tiny``: the CI configuration (seconds on one core).
TINY_MESH = "tube:600"
TINY_SWEEP = (
    Configuration("chebyshev", {}, (5, 20, 80)),
    Configuration("jacobi", {"solver": "jacobi"}, (5, 20, 80)),
    # float64: in float32 the bending term's fixed point on this tube sits 3e-3 of the diagonal from
    # float64's (RESULTS.md), so a float32 target below that is met against its own fixed point only.
    Configuration("accuracy 1e-3, float64", {"accuracy": 1e-3, "precision": "float64"}, (1000,)),
)
#: Errors of the tiny run are 1e-4 and above: a reference settled to 1e-8 resolves them.
TINY_REFERENCE_TOLERANCE = 1e-8


def sweep_named(labels, iterations=None) -> tuple:
    """The configurations of :data:`SWEEP` with these labels (all when ``labels`` is empty), at
    ``iterations`` instead of their own counts where given (but see ``keeps_iterations``)."""
    known = {c.label: c for c in SWEEP}
    unknown = [label for label in labels if label not in known]
    if unknown:
        raise SystemExit(f"--configurations: unknown {unknown}; known: {list(known)}")
    chosen = [known[label] for label in labels] if labels else list(SWEEP)
    if iterations:
        chosen = [c if c.keeps_iterations else Configuration(c.label, c.settings, tuple(iterations)) for c in chosen]
    return tuple(chosen)


def bent_tube(num_points: int, bend_degrees: float = 110.0) -> convergence.Case:
    """A capped tube of about ``num_points`` vertices (length 30, radius 4) bent at its middle by
    linear blend skinning's smooth blend, with the demo arm's attraction map (lower at the elbow)."""
    segments = max(int(round(np.sqrt(num_points / 2.5))), 6)
    rings = max(int(round((num_points - 2) / segments)), 4)
    length, radius = 30.0, 4.0
    rest, counts, indices = scenes.tube_mesh(rings, segments, length, radius, capped=True)
    x = rest[:, 0]
    share = np.clip((x - 0.35 * length) / (0.3 * length), 0.0, 1.0)
    share = share * share * (3.0 - 2.0 * share)
    angle = np.radians(bend_degrees) * share
    local = rest - [0.5 * length, 0.0, 0.0]
    bent = rest.copy()
    bent[:, 0] = 0.5 * length + np.cos(angle) * local[:, 0] - np.sin(angle) * local[:, 1]
    bent[:, 1] = np.sin(angle) * local[:, 0] + np.cos(angle) * local[:, 1]
    attract = 1.0 - 0.8 * np.exp(-(((x - 0.5 * length) / (0.2 * length)) ** 2))
    return convergence.Case(f"tube {len(rest)}", rest, counts, indices, bent[None], attract, {})


def arm(num_points: int, folder: Path, device: str = "cpu") -> tuple[convergence.Case, int]:
    """The demo arm of about ``num_points`` vertices at frame 24 (the most bent)."""
    rings = max(int(round(np.sqrt(num_points))), 4)
    segments = max(int(round((num_points - 2) / rings)), 6)
    convergence.ARMS.setdefault(rings * segments + 2, (rings, segments))
    return convergence.arm_case(rings * segments + 2, folder, device), 23


def load_mesh(name: str, folder: Path, device: str = "cpu") -> tuple[convergence.Case, int]:
    """The case and the frame index the study solves, for a ``--meshes`` name (skinned on ``device``:
    the GPU machine's Warp has no CPU compiler)."""
    kind, _, size = name.partition(":")
    if kind == "tube":
        return bent_tube(int(size)), 0
    if kind == "arm":
        return arm(int(size), folder, device)
    if name in characters.CHARACTERS:
        case = convergence.character_case(name, device)
        return case, len(case.frames) // 2
    raise SystemExit(f"--meshes {name!r}: expected tube:N, arm:N or one of {sorted(characters.CHARACTERS)}")


def with_energy(case: convergence.Case, settings: dict) -> convergence.Case:
    """``case`` solved with ``settings`` on top of its own changes (for its reference)."""
    return convergence.Case(case.label, case.rest, case.counts, case.indices, case.frames, case.attract,
                            {**case.changes, **settings})


def study_mesh(case: convergence.Case, frame_index: int, configurations, device: str, repeats: int,
               reference_tolerance: float, reference_iterations: int, log=print) -> dict:
    """Every configuration's rows on one mesh, with the references they were measured against."""
    points = case.frames[frame_index]
    diagonal = bbox_diagonal(points)
    quality_model = bind_quality(case.rest, case.counts, case.indices, device=device)
    input_folds = fold_mask(quality_model, quality_model.welding.collapse(points))
    variants, energies = {}, {}
    for configuration in configurations:
        for n in configuration.iterations:
            deformer = case.deformer(device, **{**configuration.settings, "iterations": n})
            variants[(configuration.label, n)] = deformer
            # The bind's automatic height mode depends on the iteration count (its probe solves with
            # them): the reference solves the energy each row solved, its height mode as chosen.
            energies[(configuration.label, n)] = tuple(sorted({**dict(configuration.energy_key),
                                                               "height_mode": deformer.height_mode}.items()))
    references = {}
    for key in dict.fromkeys(energies.values()):
        began = time.perf_counter()
        energy = dict(key)
        ref, info = convergence.reference(with_energy(case, energy), points, reference_tolerance, device,
                                          reference_iterations)
        info["quality"] = frame_quality(quality_model, ref, points, input_folds)
        info["move_rms"] = convergence.rms_share(ref, points, diagonal)
        info["move_max"] = convergence.max_share(ref, points, diagonal)
        references[key] = (ref, info)
        log(f"  reference {energy}: {info['iterations']} + {info['continued_iterations']} iterations, "
            f"residual {info['continued_residual']:.1e}, its change {info['continuation_change_rms']:.1e},"
            f" {time.perf_counter() - began:.0f} s")
    results = {key: convergence.solve_from(d, case, points, None) for key, d in variants.items()}  # warm-up
    times = {key: [] for key in variants}
    for _ in range(repeats):
        for key, deformer in variants.items():
            results[key] = convergence.solve_from(deformer, case, points, None)
            times[key].append(results[key][2])
    rows = []
    by_label = {c.label: c for c in configurations}
    for (label, n), (out, stats, _) in results.items():
        configuration = by_label[label]
        ref, info = references[energies[(label, n)]]
        error_rms = convergence.rms_share(out, ref, diagonal)
        ms = float(np.median(times[(label, n)]))
        quality = frame_quality(quality_model, out, points, input_folds)
        estimate = float(stats.remaining_estimate)
        row = {
            "mesh": case.label, "points": int(len(case.rest)), "configuration": configuration.label,
            "settings": configuration.settings, "precision": configuration.settings.get("precision", "float32"),
            "solver": configuration.settings.get("solver", "chebyshev"), "height_mode": dict(energies[(label, n)])["height_mode"],
            "iterations_cap": n,
            "iterations": int(stats.iterations), "converged": bool(stats.converged),
            "ms_per_frame": ms, "ms_per_iteration": ms / max(stats.iterations, 1),
            "error_rms": error_rms, "error_max": convergence.max_share(out, ref, diagonal),
            "remaining_share": error_rms / info["move_rms"] if info["move_rms"] > 0 else 0.0,
            "residual": float(stats.final_residual), "remaining_estimate": estimate,
            "estimate_over_error": estimate / error_rms if error_rms > 0 and np.isfinite(estimate) else None,
            "rollbacks": int(stats.rollbacks), "rho": float(stats.rho),
            "penetrations": None,  # no collider in these scenes
            **quality,
        }
        target = configuration.settings.get("accuracy")
        if target:
            row["accuracy"] = target
            row["met_accuracy"] = bool(error_rms <= target)
        rows.append(row)
        log(f"  {configuration.label:26s} {n:5d} it ({row['iterations']:5d} run) error {error_rms:.2e} RMS"
            f" {row['error_max']:.2e} max ({row['remaining_share']:.2f} of the move), estimate x"
            f"{row['estimate_over_error'] or float('nan'):.2f}, strain {quality['strain_rms']:.4f},"
            f" rollbacks {row['rollbacks']}, {ms:.1f} ms")
    summary = estimate_summary(rows)
    log(f"  estimate below the error in {summary['below']} of {summary['rows']} rows"
        + (f" (lowest {summary['lowest']:.2f})" if summary["below"] else "")
        + (f"; at {summary['stops']} accuracy stops {summary['stops_lowest']:.2f} to {summary['stops_highest']:.2f}"
           f" times the error, {summary['stops_met']} met their target" if summary["stops"] else ""))
    return {
        "mesh": case.label, "points": int(len(case.rest)), "frame": frame_index + 1, "diagonal": diagonal,
        "input_quality": frame_quality(quality_model, points), "estimate": summary,
        "references": [{"energy": dict(key), **info} for key, (_, info) in references.items()],
        "rows": rows,
    }


def estimate_summary(rows: list[dict]) -> dict:
    """How often, and by how much, the solver's remaining estimate is below the error measured against
    the converged reference: over every row with an estimate, and at the rows an accuracy target
    stopped (``stops``: the estimate over the error there, lowest and highest, and how many of
    them met their target against the reference)."""
    rated = [r for r in rows if r["estimate_over_error"] is not None]
    low = [r for r in rated if r["estimate_over_error"] < 1.0]
    stops = [r for r in rated if r.get("accuracy") and r["converged"]]
    worst = min(low, key=lambda r: r["estimate_over_error"]) if low else None
    return {
        "rows": len(rated), "below": len(low),
        "lowest": worst["estimate_over_error"] if worst else None,
        "lowest_row": f"{worst['configuration']}, {worst['iterations']} it, {worst['rollbacks']} rollback(s)" if worst else None,
        "lowest_without_rollbacks": min((r["estimate_over_error"] for r in low if not r["rollbacks"]), default=None),
        "stops": len(stops), "stops_below": sum(r["estimate_over_error"] < 1.0 for r in stops),
        "stops_met": sum(r["met_accuracy"] for r in stops),
        "stops_lowest": min((r["estimate_over_error"] for r in stops), default=None),
        "stops_highest": max((r["estimate_over_error"] for r in stops), default=None),
    }


def machine(device: str) -> dict:
    """What ran the study: device, CPU, Warp version, commit, date."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as stream:
            cpu = next((line.split(":", 1)[1].strip() for line in stream if line.startswith("model name")), cpu)
    except OSError:
        pass
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=HERE, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit = "unknown"
    name = wp.get_device(device).name if wp.get_device(device).is_cuda else cpu
    return {"device": device, "device_name": name, "cpu": cpu, "warp": wp.config.version, "commit": commit,
            "date": time.strftime("%Y-%m-%d", time.gmtime())}


def write_csv(path: Path, rows: list[dict]) -> None:
    columns = []
    for row in rows:
        columns += [k for k in row if k not in columns]
    with open(path, "w", newline="") as stream:
        writer = csv.DictWriter(stream, fieldnames=columns)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: json.dumps(v) if isinstance(v, dict) else v for k, v in row.items()})


def merged(previous: dict | None, entry: dict) -> dict:
    """``entry`` with the rows and references of an earlier run on the same mesh and frame that it
    does not redo (a sweep can be run in parts)."""
    if not previous or previous.get("frame") != entry["frame"]:
        return entry
    done = {(r["configuration"], r["iterations_cap"]) for r in entry["rows"]}
    kept = [r for r in previous["rows"] if (r["configuration"], r["iterations_cap"]) not in done]
    energies = [r["energy"] for r in entry["references"]]
    references = [r for r in previous["references"] if r["energy"] not in energies]
    rows = kept + entry["rows"]
    return {**entry, "rows": rows, "references": references + entry["references"], "estimate": estimate_summary(rows),
            "seconds": previous.get("seconds", 0.0) + entry["seconds"]}


def run(meshes, configurations, device: str = "cpu", repeats: int = 3, reference_tolerance: float = 1e-10,
        reference_iterations: int = 40_000, output: Path | None = None, log=print) -> dict:
    """The study on ``meshes`` (``--meshes`` names); written to ``output`` (JSON, and CSV beside it)
    after every mesh, merged into what is there from other meshes."""
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    results = {"machine": machine(device), "meshes": {}}
    if output is not None and output.is_file():
        previous = json.loads(output.read_text())
        if previous.get("machine", {}).get("device") == device:
            results["meshes"] = previous.get("meshes", {})
    with tempfile.TemporaryDirectory() as folder:
        for name in meshes:
            began = time.perf_counter()
            case, frame_index = load_mesh(name, Path(folder), device)
            log(f"{case.label} ({name}), frame {frame_index + 1}:")
            entry = study_mesh(case, frame_index, configurations, device, repeats, reference_tolerance,
                               reference_iterations, log)
            entry["seconds"] = time.perf_counter() - began
            results["meshes"][case.label] = merged(results["meshes"].get(case.label), entry)
            if output is not None:
                output.parent.mkdir(parents=True, exist_ok=True)
                output.write_text(json.dumps(results, indent=1))
                write_csv(output.with_suffix(".csv"), [r for m in results["meshes"].values() for r in m["rows"]])
    return results


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--meshes", nargs="+", default=["tube:10000", "arm:4762", "CesiumMan"],
                        help="tube:N, arm:N or usd-wg character names")
    parser.add_argument("--configurations", nargs="*", default=[], metavar="LABEL",
                        help="labels of the sweep to run (default: all; see SWEEP)")
    parser.add_argument("--iterations", type=int, nargs="*", default=[],
                        help="iteration counts of every configuration without a stop (default: each its own)")
    parser.add_argument("--tiny", action="store_true", help=f"the CI run: {TINY_MESH}, {len(TINY_SWEEP)} configurations")
    parser.add_argument("--device", default="cpu", help="cpu or cuda:N")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--reference-tolerance", type=float, default=1e-10)
    parser.add_argument("--reference-iterations", type=int, default=40_000,
                        help="most iterations of a reference and of its continuation each")
    parser.add_argument("--output", type=Path, help="JSON rows (default benchmarks/results/study_<device>.json)")
    parser.add_argument("--plot", type=Path, nargs="+", metavar="JSON", help="draw the pictures from study files and stop")
    args = parser.parse_args(argv)
    if args.plot:
        import study_plots

        for path in study_plots.draw_all([json.loads(p.read_text()) for p in args.plot], HERE / "results"):
            print(path)
        return 0
    device = args.device
    output = args.output or HERE / "results" / f"study_{device.split(':')[0]}.json"
    if args.tiny:
        run([TINY_MESH], TINY_SWEEP, device, 1, TINY_REFERENCE_TOLERANCE, args.reference_iterations, output)
    else:
        run(args.meshes, sweep_named(args.configurations, args.iterations), device, args.repeats, args.reference_tolerance,
            args.reference_iterations, output)
    return 0


if __name__ == "__main__":
    sys.exit(main())
