"""The study's substep rows (issue 24): what collision substeps and dynamics substeps cost and buy,
each against a run at ``--reference-substeps`` (16) steps a frame, through the command's own path.

    python -m benchmarks.study_substeps --tiny                              # CI: seconds
    python -m benchmarks.study_substeps                                     # the CPU rows of RESULTS.md
    python -m benchmarks.study_substeps --device cuda:0 --collision-points 100000 --collision-frames 24 \\
        --dynamic-shot CesiumMan --output benchmarks/results/study_substeps_cuda.json

(``python benchmarks/study_substeps.py ...`` runs the same.)  Two shots, each deformed with
``pw.deform_stage`` (``pyramid-warp deform``) once per substep count and repeat, the counts
alternated within every repeat so that the machine's load hits them alike:

* **collision**: ``bench_shot``'s production shot at ``--collision-points`` vertices over
  ``--collision-frames`` frames: a UsdSkel arm and ``/Arm/Pusher``, a closed icosphere mesh collider
  sliding along the upper arm while pressing 0.4 of its radius into the skin and out twice.  Over
  a few frames it moves about its own radius a frame and presses its whole depth in one, so pass 1's
  steps (``collision_substeps``) decide where the skin meets it.  The production preset with
  ``collision_substeps`` in ``--substeps``.
* **dynamics**: a jiggling shot with ``dynamics`` on, the production preset with
  ``dynamics_substeps`` in ``--substeps``: ``arm:N`` is the demo arm (``scenes.write_arm_scene``,
  about N vertices) bending 110 degrees over ``--dynamic-frames`` frames, so the skin swings at the
  elbow; ``CesiumMan`` is the usd-wg character's 48-frame walk (``$PYRAMID_WARP_ASSETS``, else
  ``../shared/assets/usd-wg``), its body mesh, non-manifold vertices frozen.

Every row: ``ms_per_frame`` (the frame loop, read + solve + write, over the solved frames; median of
``--repeats`` runs) and ``solve_ms_per_frame``; the difference of every solved frame from the
reference run's (``error_max`` and ``error_rms`` over the vertices and frames, as shares of each
frame's bounding-box diagonal; the composed preview's world-space points) and ``vertices_off``
(vertex-frames further than ``OFF_SHARE``, 1e-3, of the diagonal from it); ``penetrations`` (output
vertices inside the collider over all the frames, measured on the composed preview against the
collider posed at each frame: exactly, it is convex, ``bench_shot.penetrations``; ``None`` without a
collider) with ``max_penetration_depth``; the skin figures of ``pyramid_warp.quality`` at each
frame's worst (strain, dihedral, volume, folds, new folds and flips against the skinned input);
``rollbacks`` and ``frames_rolled_back``; ``finite`` (every output point of every frame); the
dynamics rows add the run's largest lag behind the input (``max_lag_share``).  Each shot also runs
once, untimed, at twice the reference's substeps: ``reference_change_max`` and ``_rms`` are the
reference's own distance from it, what the errors cannot resolve below.

Rows go to ``--output`` (JSON, with the machine, Warp version, commit and date of
``study.machine``) and beside it as CSV; the Markdown tables of RESULTS.md are printed at the end
(``--table FILE.json`` prints them again from a rows file).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import bench_shot  # noqa: E402  (sets Warp's log level before Warp starts)
import characters  # noqa: E402
import study  # noqa: E402
import warp as wp  # noqa: E402
from pxr import Usd, UsdGeom, UsdSkel  # noqa: E402

import pyramid_warp as pw  # noqa: E402
from pyramid_warp import scenes  # noqa: E402
from pyramid_warp.core.validation import bbox_diagonal  # noqa: E402
from pyramid_warp.quality import bind_quality, frame_quality, summarize_frames  # noqa: E402

HERE = Path(__file__).resolve().parent
SUBSTEPS = (1, 2, 4, 8)
REFERENCE_SUBSTEPS = 16
CESIUM_MAN = ("CesiumMan.usdz", "/CesiumMan/Geom/Z_UP/Armature/Skeleton_torso_joint_1_3/Cesium_Man_2")
#: A vertex this far from the reference's (a share of the diagonal) counts as off in ``vertices_off``.
OFF_SHARE = 1e-3
#: The skin figures a row keeps: each one's worst frame over the shot.
SKIN_FIGURES = ("strain_rms", "strain_p99", "dihedral_rms_deg", "volume_change", "folds", "new_folds",
                "flipped_faces")
#: ``--tiny``: the CI configuration (seconds on one core).
TINY = {"collision_points": 600, "collision_frames": 5, "dynamic_shot": "arm:158", "dynamic_frames": 8,
        "preroll_frames": 0, "substeps": (1, 2, 4), "reference_substeps": 8, "repeats": 1}


class Shot:
    """A generated or real stage, its skin, its collider (or None) and the settings every run adds."""

    def __init__(self, kind: str, label: str, path: Path, skin: str, collider: str | None, setting: str,
                 settings: dict | None = None):
        self.kind, self.label, self.path, self.skin, self.collider = kind, label, path, skin, collider
        self.setting = setting  # the substep setting the rows vary
        self.settings = settings or {}


def collision_shot(folder: Path, points: int, frames: int) -> Shot:
    path = bench_shot.write_shot_scene(folder / "collision_shot.usdc", points, frames)
    return Shot("collision", f"arm + pusher, {frames} frames", path, bench_shot.SKIN, bench_shot.COLLIDER,
                "collision_substeps")


def dynamic_shot(folder: Path, name: str, frames: int, preroll_frames: int | None = None) -> Shot:
    """``arm:N`` (generated, ``frames`` frames) or ``CesiumMan`` (its own 48 frames); ``preroll_frames``
    None keeps the setting's default."""
    settings = {"dynamics": True} if preroll_frames is None else {"dynamics": True, "preroll_frames": preroll_frames}
    kind, _, size = name.partition(":")
    if kind == "arm" and size.isdigit():
        segments = max(int(round(np.sqrt(int(size) - 2))), 6)
        rings = max(int(round((int(size) - 2) / segments)), 3)
        path = scenes.write_arm_scene(folder / "dynamic_shot.usda", frames=frames, rings=rings, segments=segments)
        return Shot("dynamics", f"arm {rings * segments + 2}, {frames} frames", path, "/Arm/Body", None,
                    "dynamics_substeps", settings)
    if name == "CesiumMan":
        path = characters.ASSETS / CESIUM_MAN[0]
        if not path.is_file():
            raise SystemExit(f"--dynamic-shot CesiumMan: {path} not found (set $PYRAMID_WARP_ASSETS)")
        return Shot("dynamics", "CesiumMan walk", path, CESIUM_MAN[1], None, "dynamics_substeps",
                    {**settings, "non_manifold": "freeze"})
    raise SystemExit(f"--dynamic-shot {name!r}: expected arm:N or CesiumMan")


# --- what a run's output is ---------------------------------------------------------------------------


def world_points(stage: Usd.Stage, path: str, times) -> list[np.ndarray]:
    """World-space points of mesh ``path`` at each of ``times`` as a viewer shows them: UsdSkel's own
    skinning where the mesh is bound (the input), else its points through its transform (the preview,
    whose delta blocks the binding)."""
    prim = stage.GetPrimAtPath(path)
    mesh = UsdGeom.Mesh(prim)
    cache = UsdSkel.Cache()
    skinning = None
    for root in (p for p in stage.Traverse() if p.IsA(UsdSkel.Root)):
        cache.Populate(UsdSkel.Root(root), Usd.PrimDefaultPredicate)
        for binding in cache.ComputeSkelBindings(UsdSkel.Root(root), Usd.PrimDefaultPredicate):
            for target in binding.GetSkinningTargets():
                if target.GetPrim().GetPath() == prim.GetPath():
                    skinning = (cache.GetSkelQuery(binding.GetSkeleton()), target)
    result = []
    for t in times:
        points = mesh.GetPointsAttr().Get(t)
        if skinning is not None:
            skel_query, target = skinning
            if not target.ComputeSkinnedPoints(skel_query.ComputeSkinningTransforms(t), points, t):
                raise RuntimeError(f"{path}: UsdSkel could not skin frame {t:g}")
            matrix = np.array(UsdGeom.Xformable(skel_query.GetSkeleton().GetPrim()).ComputeLocalToWorldTransform(t))
        else:
            matrix = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(t))
        result.append(np.asarray(points, np.float64) @ matrix[:3, :3] + matrix[3, :3])
    return result


def inside_collider(stage_path: Path, times) -> tuple[int, float]:
    """Vertices of the collision shot's skin inside its (convex) collider, summed over ``times``, and
    the deepest."""
    inside = bench_shot.penetrations(stage_path, times)
    return inside["count"], inside["max_depth"]


def skin_figures(model, outputs, inputs) -> dict:
    """Each figure of :data:`SKIN_FIGURES` at its worst frame."""
    worst = summarize_frames([frame_quality(model, out, given) for out, given in zip(outputs, inputs)])
    return {name: worst.get(name) for name in SKIN_FIGURES}


# --- the runs ---------------------------------------------------------------------------------------


def deform_once(shot: Shot, substeps: int, folder: Path, device: str) -> dict:
    return pw.deform_stage(shot.path, folder / f"{shot.kind}_{substeps}.usdc", device=device,
                           meshes=(shot.skin,), **{**shot.settings, shot.setting: substeps})


def study_shot(shot: Shot, substeps, reference_substeps: int, device: str, repeats: int, folder: Path,
               log=print) -> dict:
    """The rows of one shot: every count of ``substeps`` and the reference's, ``repeats`` times each,
    alternated."""
    counts = [*substeps, reference_substeps]
    # Warm-up: every kernel the shot uses compiled and loaded outside the timings.
    pw.deform_stage(shot.path, folder / "warmup.usdc", device=device, meshes=(shot.skin,), preview=False,
                    frames=_first_frames(shot.path), **{**shot.settings, shot.setting: max(counts)})
    reports, loop_ms, solve_ms = {}, {n: [] for n in counts}, {n: [] for n in counts}
    for _ in range(repeats):
        for n in counts:
            report = deform_once(shot, n, folder, device)
            s = report["summary"]
            frames = s["frames"]
            loop_ms[n].append(1e3 * (s["read_s"] + s["solve_s"] + s["write_s"]) / frames)
            solve_ms[n].append(1e3 * s["solve_s"] / frames)
            reports[n] = report
    # The reference's own uncertainty: the same shot at twice its substeps, once (untimed).
    reports[2 * reference_substeps] = deform_once(shot, 2 * reference_substeps, folder, device)
    times = [row["time"] for row in reports[reference_substeps]["per_frame"]]
    source = Usd.Stage.Open(str(shot.path))
    inputs = world_points(source, shot.skin, times)
    rest = UsdGeom.Mesh(source.GetPrimAtPath(shot.skin))
    model = bind_quality(np.asarray(rest.GetPointsAttr().Get(), np.float64),
                         np.asarray(rest.GetFaceVertexCountsAttr().Get()),
                         np.asarray(rest.GetFaceVertexIndicesAttr().Get()), device=device)
    outputs = {n: world_points(Usd.Stage.Open(report["preview"]), shot.skin, times) for n, report in reports.items()}
    reference = outputs[reference_substeps]
    diagonals = np.array([bbox_diagonal(points) for points in reference])

    def distances(n) -> np.ndarray:
        """(frames, vertices): each output vertex's distance from the reference's, over the frame's diagonal."""
        return np.stack([np.linalg.norm(out - ref, axis=1) / d for out, ref, d in zip(outputs[n], reference, diagonals)])

    finer = distances(2 * reference_substeps)
    entry = {"shot": shot.label, "kind": shot.kind, "setting": shot.setting, "points": int(len(reference[0])),
             "frames": len(times), "reference_substeps": reference_substeps,
             "reference_change_max": float(finer.max()), "reference_change_rms": float(np.sqrt(np.mean(finer ** 2))),
             "rows": []}
    if shot.collider is not None:
        entry["input_penetrations"], entry["input_max_penetration_depth"] = inside_collider(shot.path, times)
    for n in counts:
        per_frame = [row["meshes"][shot.skin] for row in reports[n]["per_frame"]]
        off = distances(n)
        row = {
            "study": shot.kind, "shot": shot.label, "points": entry["points"], "frames": len(times),
            "setting": shot.setting, "substeps": n, "reference": n == reference_substeps,
            "iterations": int(reports[n]["meshes"][0]["settings"]["iterations"]),
            "ms_per_frame": statistics.median(loop_ms[n]), "solve_ms_per_frame": statistics.median(solve_ms[n]),
            "error_max": float(off.max()), "error_rms": float(np.sqrt(np.mean(off ** 2))),
            "vertices_off": int(np.count_nonzero(off > OFF_SHARE)),
            "penetrations": None, "max_penetration_depth": None,
            **skin_figures(model, outputs[n], inputs),
            "rollbacks": int(sum(r["rollbacks"] for r in per_frame)),
            "frames_rolled_back": sum(1 for r in per_frame if r["rollbacks"]),
            "finite": bool(all(np.isfinite(points).all() for points in outputs[n])),
        }
        if shot.collider is not None:
            row["penetrations"], row["max_penetration_depth"] = inside_collider(Path(reports[n]["preview"]), times)
            row["contacts_per_frame"] = float(np.mean([r["collisions"]["pass1_resolved"]
                                                       + r["collisions"]["pass2_resolved"] for r in per_frame]))
        dynamics = reports[n]["summary"].get("dynamics", {}).get(shot.skin)
        if dynamics:
            row["max_lag_share"] = float(dynamics["max_lag_share"])
        entry["rows"].append(row)
        inside = "" if row["penetrations"] is None else f", {row['penetrations']} inside"
        log(f"  {shot.setting} {n:2d}: {row['ms_per_frame']:8.1f} ms/frame, error {row['error_max']:.2e} max "
            f"{row['error_rms']:.2e} RMS, strain {row['strain_rms']:.4f}{inside}, rollbacks {row['rollbacks']}")
    return entry


def _first_frames(path: Path) -> str:
    stage = Usd.Stage.Open(str(path))
    start = stage.GetStartTimeCode()
    return f"{start:g}:{start + 1:g}"


def run(collision_points: int, collision_frames: int, dynamic_shot_name: str, dynamic_frames: int,
        preroll_frames: int | None = None, parts=("collision", "dynamics"), substeps=SUBSTEPS, reference_substeps: int = REFERENCE_SUBSTEPS,
        device: str = "cpu", repeats: int = 3, output: Path | None = None, log=print) -> dict:
    """Both shots' rows (``parts``), written to ``output`` (JSON, and CSV beside it)."""
    wp.init()
    results = {"machine": study.machine(device), "substeps": list(substeps), "reference_substeps": reference_substeps,
               "repeats": repeats, "shots": {}}
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        for part in parts:
            shot = (collision_shot(folder, collision_points, collision_frames) if part == "collision"
                    else dynamic_shot(folder, dynamic_shot_name, dynamic_frames, preroll_frames))
            log(f"{part}: {shot.label}")
            results["shots"][part] = study_shot(shot, substeps, reference_substeps, device, repeats, folder, log)
    if output is not None:
        output.parent.mkdir(parents=True, exist_ok=True)
        output.write_text(json.dumps(results, indent=1))
        study.write_csv(output.with_suffix(".csv"), [r for shot in results["shots"].values() for r in shot["rows"]])
    return results


def _cell(value, digits: str) -> str:
    return "n/a" if value is None else format(value, digits)


def markdown_tables(results: dict) -> str:
    """One Markdown table per shot (``results`` as :func:`run` returns it)."""
    m = results["machine"]
    lines = [f"{m['device_name']} ({m['device']}), Warp {m['warp']}, commit {m['commit']}, {m['date']}; "
             f"median of {results['repeats']} runs."]
    for shot in results["shots"].values():
        lines += ["", f"**{shot['kind']}**: {shot['shot']}, {shot['points']} vertices; against "
                  f"{shot['reference_substeps']} substeps, which differ from {2 * shot['reference_substeps']} by "
                  f"{shot['reference_change_max']:.1e} max, {shot['reference_change_rms']:.1e} RMS"
                  + (f"; the input has {shot['input_penetrations']} vertex-frames inside the collider (deepest "
                     f"{shot['input_max_penetration_depth']:.2f})" if "input_penetrations" in shot else ""), "",
                  f"| {shot['setting']} | ms / frame | solve ms / frame | error max | error RMS | vertex-frames off "
                  "(> 1e-3) | inside the collider | strain RMS | strain p99 | dihedral RMS ° | volume | new folds "
                  "| flipped | rollbacks | max lag | finite |",
                  "|" + " --- |" * 16]
        for r in shot["rows"]:
            volume = "n/a" if r["volume_change"] is None else f"{100 * r['volume_change']:.2f}%"
            lag = r.get("max_lag_share")
            lines.append(
                f"| {r['substeps']}{' (reference)' if r['reference'] else ''} | {r['ms_per_frame']:.1f} "
                f"| {r['solve_ms_per_frame']:.1f} | {r['error_max']:.1e} | {r['error_rms']:.1e} | {r['vertices_off']} "
                f"| {_cell(r['penetrations'], 'd')} | {r['strain_rms']:.4f} | {r['strain_p99']:.3f} "
                f"| {r['dihedral_rms_deg']:.2f} | {volume} | {r['new_folds']} | {r['flipped_faces']} | {r['rollbacks']} "
                f"| {'n/a' if lag is None else f'{100 * lag:.2f}%'} | {'yes' if r['finite'] else 'NO'} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--parts", nargs="+", choices=["collision", "dynamics"], default=["collision", "dynamics"])
    parser.add_argument("--collision-points", type=int, default=3000, help="vertices of the collision shot's arm")
    parser.add_argument("--collision-frames", type=int, default=6)
    parser.add_argument("--dynamic-shot", default="arm:2000", help="arm:N or CesiumMan")
    parser.add_argument("--dynamic-frames", type=int, default=24, help="frames of a generated dynamic shot")
    parser.add_argument("--preroll-frames", type=int, help="the dynamic shot's preroll_frames (default: the setting's)")
    parser.add_argument("--substeps", type=int, nargs="+", default=list(SUBSTEPS))
    parser.add_argument("--reference-substeps", type=int, default=REFERENCE_SUBSTEPS)
    parser.add_argument("--tiny", action="store_true", help=f"the CI run: {TINY}")
    parser.add_argument("--device", default="cpu", help="cpu or cuda:N")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--output", type=Path, help="JSON rows (default benchmarks/results/study_substeps_<device>.json)")
    parser.add_argument("--table", type=Path, metavar="JSON", help="print the Markdown tables of a rows file and stop")
    args = parser.parse_args(argv)
    if args.table:
        print(markdown_tables(json.loads(args.table.read_text())))
        return 0
    sizes = dict(TINY) if args.tiny else {
        "collision_points": args.collision_points, "collision_frames": args.collision_frames,
        "dynamic_shot": args.dynamic_shot, "dynamic_frames": args.dynamic_frames,
        "preroll_frames": args.preroll_frames, "substeps": tuple(args.substeps),
        "reference_substeps": args.reference_substeps, "repeats": args.repeats}
    if min(sizes["substeps"]) < 1 or sizes["reference_substeps"] <= max(sizes["substeps"]):
        parser.error("--substeps must be at least 1 and below --reference-substeps")
    output = args.output or HERE / "results" / f"study_substeps_{args.device.split(':')[0]}.json"
    results = run(sizes["collision_points"], sizes["collision_frames"], sizes["dynamic_shot"], sizes["dynamic_frames"],
                  sizes["preroll_frames"], tuple(args.parts), sizes["substeps"], sizes["reference_substeps"],
                  args.device, sizes["repeats"], output)
    print(markdown_tables(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
