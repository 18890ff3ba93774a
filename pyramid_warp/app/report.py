"""The run report: the JSON report of a run (its stage, mesh, frame and summary rows), and the summary
lines printed at the end."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

from ..settings import preset_overrides
from ..usd.stage import StageMetrics
from .job import SkinJob
from .options import DeformOptions
from .outputs import OutputPlan
from .run_setup import RunSetup
from .settle import SETTLE_RESIDUAL

SCENE_UNITS = "scene units (times the stage's metersPerUnit: metres)"
SHARE_OF_DIAGONAL = "share of the input's bounding-box diagonal (1 = the whole diagonal)"
SHARE_OF_REST_DIAGONAL = "share of the rest pose's bounding-box diagonal"
EDGE_STRAIN = "edge strain: |length / rest length - 1|, dimensionless (0.01 = 1% stretch or squash)"
ENERGY = "mass x (scene units / second)^2, masses as the mass setting and maps give them"

#: The unit of every measured figure of the report, by key (a key means the same wherever it occurs:
#: per frame, per mesh or in the summary; ``*_s`` and ``*_frame`` stand for every key ending so),
#: written into the report as its ``units`` table.
REPORT_UNITS = {
    "time": "time code (the stage's frame number)",
    "seconds": "seconds: time / timeCodesPerSecond",
    "*_frame": "time code of the frame on which the figure of the same name was largest",
    "*_s": "seconds of wall time",
    "residual": f"{SHARE_OF_DIAGONAL}: RMS of the last un-accelerated update",
    "remaining_estimate": f"{SHARE_OF_DIAGONAL}: estimated RMS distance from the converged result",
    "residual_max": SHARE_OF_DIAGONAL,
    "max_displacement": f"{SCENE_UNITS}: largest distance of an output vertex from its input",
    "strain_rms": f"{EDGE_STRAIN}, RMS",
    "input_strain_rms": f"{EDGE_STRAIN}, RMS, of the input",
    "strain_rms_max": f"{EDGE_STRAIN}, RMS",
    "input_strain_rms_at_max": f"{EDGE_STRAIN}, RMS, of the input",
    "strain_p99": f"{EDGE_STRAIN}, 99th percentile",
    "dihedral_rms_deg": "degrees: RMS change of the angle between neighbouring faces from the rest pose",
    "volume_change": "fraction of the rest volume (-0.01 = 1% lost)",
    "folds": "triangles (count) turned inside out against their rest neighbourhood",
    "new_folds": "triangles (count) turned inside out in the output but not in the input",
    "flipped_faces": "triangles (count) whose normal points against the input's",
    "distance_rms": f"{SHARE_OF_REST_DIAGONAL}: RMS distance from the input",
    "distance_max": f"{SHARE_OF_REST_DIAGONAL}: largest distance from the input",
    "lag": f"{SCENE_UNITS}: distance behind the input",
    "max_lag": SCENE_UNITS,
    "lag_share": SHARE_OF_DIAGONAL,
    "max_lag_share": SHARE_OF_DIAGONAL,
    "lag_warning": SHARE_OF_DIAGONAL,
    "input_motion": f"{SHARE_OF_DIAGONAL}: largest input displacement over the frame",
    "kinetic_energy": ENERGY,
    "jiggle_energy": f"{ENERGY}: the energy of the motion about the input",
    "max_jiggle_energy": ENERGY,
    "noise_energy": f"{ENERGY}: what a round-off wobble carries",
    "max_penetration": f"{SCENE_UNITS}: deepest intrusion left inside a collider",
    "solve_ms": "milliseconds of wall time",
    "total_s": "seconds of wall time: setup_s + compile_s + bind_s + read_s + solve_s + write_s + other_s "
               "(authoring_s overlaps them)",
    "output_bytes": "bytes",
    "preview_bytes": "bytes",
    "settled": f"true: the solve converged (final residual <= {SETTLE_RESIDUAL:g}, no rollback kept, no collapse)",
    "iteration_cap_reached": "true: every configured iteration ran (the tolerance, when set, was not reached first)",
}


def stage_row(metrics: StageMetrics) -> dict:
    return {
        "upAxis": metrics.up_axis,
        "metersPerUnit": metrics.meters_per_unit,
        "timeCodesPerSecond": metrics.time_codes_per_second,
        "startTimeCode": metrics.start,
        "endTimeCode": metrics.end,
    }


def mesh_row(job: SkinJob, colliders: list[str]) -> dict:
    return {
        "path": str(job.skin.path),
        "points": job.skin.num_points,
        "faces": len(job.skin.face_vertex_counts),
        "input": job.skin.kind,
        "rest_pose": job.rest_source,
        "painted": sorted(job.weights),
        "colliders": colliders,
        "settings": dataclasses.asdict(job.config),
        # Which preset ran and the settings that differ from it (docs/presets.md).
        "preset": job.preset,
        "overrides": preset_overrides(job.config, job.preset),
        "height_mode": job.deformer.height_mode,
        "height_probe": job.deformer.height_probe,
    }


#: Where the summary says USD authoring ran (``summary["authoring"]``; background_writer says why).
AUTHORING_PLACES = {"thread": "on the writer thread, overlapped",
                    "inline": "between launching a frame and waiting for it, overlapped",
                    "process": "in the writer process, overlapped"}


def report_summary_lines(report: dict, startup_s: float | None = None) -> list[str]:
    """The end-of-run results the CLI prints on stdout: what was solved and written, where, and the
    figures (warnings and notes are :func:`report_warning_lines`, for stderr).  ``startup_s``: the
    command's time before the run (imports, Warp's start), said beside the run's own."""
    s = report["summary"]
    f = report["frames"]
    startup = "" if startup_s is None else f", after {startup_s:.2f} s of start-up (imports, Warp's start)"
    return [
        f"solved {f['solved_count']} frame(s) {f['solved'][0]:g} to {f['solved'][1]:g} on {s['device']} "
        f"in {s['total_s']:.2f} s ({timing_breakdown(s)}; "
        f"USD authoring {s['authoring_s']:.2f} s {AUTHORING_PLACES[s['authoring']]}){startup}",
        f"wrote {report['output']} ({s['output_bytes'] / 1e6:.2f} MB, frames {f['written'][0]:g} to {f['written'][1]:g})",
    ] + ([f"its samples, by {s['writers']} writer processes, are in the value-clip layers "
          f"{Path(report['clip_layers'][0]).name} to {Path(report['clip_layers'][-1]).name} and "
          f"{Path(report['clip_manifest']).name} beside it"] if report.get("clip_layers") else []) + (
        [f"preview: {report['preview']}"] if report["preview"] else []) + (
        [f"report: {report['report']}"] if report.get("report") else []) + [
        f"largest displacement from the input: {s['max_displacement']:.4g} scene units"
        + (f" ({s['max_displacement_mesh']}, frame {s['max_displacement_frame']:g})" if s["max_displacement_mesh"] else ""),
    ] + [f"{mesh}: worst strain RMS {q['strain_rms']:.3g} (frame {q['strain_rms_frame']}), "
         f"p99 {q['strain_p99']:.3g}" + (f", volume {100 * q['volume_change']:+.2f}%" if q.get("volume_change") is not None else "")
         + f", new folds {q.get('new_folds', 0)}" for mesh, q in s.get("quality", {}).items()
    ] + _dynamics_lines(s.get("dynamics", {})) + (
        [f"resumed: frames up to {f['resumed_after']:g} come from the saved state, the rest were solved"]
        if f.get("resumed_after") is not None else []
    )


#: The summary's time parts, in the order printed; with "other" they add up to ``total_s``.
TIMING_PARTS = (("setup_s", "set-up"), ("bind_s", "bind"), ("compile_s", "kernels compile/load"),
                ("read_s", "read"), ("solve_s", "solve"), ("write_s", "write"), ("other_s", "other"))


def timing_breakdown(summary: dict) -> str:
    """``set-up 0.40 s, bind 0.20 s, ...``: where the run's time went, the parts adding up to the total."""
    return ", ".join(f"{label} {summary[key]:.2f} s" for key, label in TIMING_PARTS if key in summary)


def report_warning_lines(report: dict) -> list[str]:
    """The warnings and notes the CLI prints on stderr at the end of a run: frames that did not
    settle (and the setting measured to help, where one is), frames strained by contact or
    constraints, the run's warnings and the frames' (aggregated), each saying where the figures are."""
    s = report["summary"]
    figures = ("each frame's figures are in the report" if report.get("report")
               else "--report FILE.json records each frame's figures")
    lines = []
    for u in s.get("unsettled", []):
        frames = frame_ranges(u["frames"])
        if u["try"] and u["try"].startswith("--set height_mode"):
            lines.append(f"warning: {u['mesh']} did not settle on frame(s) {frames}: absolute heights collapse the skin "
                         f"(edge strain up to {u['strain_rms_max']:.2g} against the input's "
                         f"{u['input_strain_rms_at_max']:.2g}); try {u['try']}")
            continue
        residual = "" if u["residual_max"] is None else f" (final residual up to {u['residual_max']:.2g})"
        if u["try"]:
            stuck = ("; on some of them the residual stopped falling or the safeguard rolled back, which more "
                     "iterations do not mend" if u["not_converging"] else "")
            lines.append(f"warning: {u['mesh']} did not settle on frame(s) {frames}{residual}; try {u['try']} "
                         f"(measured from how fast the residual falls){stuck}")
        elif u.get("iterations_needed") and not u["not_converging"]:
            lines.append(f"warning: {u['mesh']} did not settle on frame(s) {frames}{residual}: at the rate its residual "
                         f"falls it needs about {u['iterations_needed']} iterations, more than --iterations takes; "
                         "loosen the tightest constraints there (docs/troubleshooting.md)")
        else:
            lines.append(f"warning: {u['mesh']} did not settle on frame(s) {frames}{residual}: the residual stopped "
                         "falling or the safeguard rolled back, so more iterations will not help; lower the "
                         "conflicting weights or check the input on those frames (docs/troubleshooting.md)")
    for held in s.get("strained", []):
        strain = (f"edge strain up to {held['strain_rms_max']:.2g} against the input's "
                  f"{held['input_strain_rms_at_max']:.2g}")
        cause = ("contact with the colliders strains the skin (the dent)" if held["held_by"] == "contact"
                 else "pins, stiffness or conflicting weights hold the skin strained")
        lines.append(f"note: {held['mesh']}: {cause} on frame(s) {frame_ranges(held['frames'])} ({strain}); "
                     "the solve converged there, this is its result")
    lines += [f"warning: {w}" for w in aggregate_messages(s["warnings"])]
    lines += _dynamics_warning_lines(s.get("dynamics", {}))
    return lines + frame_warning_lines(report["per_frame"], figures)


def frame_ranges(times: list[float]) -> str:
    """``1, 4-9, 12``: runs of consecutive frames (step 1) written as ranges; more than 12 runs end
    in ``and N more``."""
    runs: list[list[float]] = []
    for t in times:
        if runs and abs(t - runs[-1][-1] - 1.0) < 1e-9:
            runs[-1].append(t)
        else:
            runs.append([t])
    shown = ", ".join(f"{r[0]:g}" if len(r) == 1 else f"{r[0]:g}-{r[-1]:g}" for r in runs[:12])
    return shown + (f" and {len(runs) - 12} more" if len(runs) > 12 else "")


# A number in a message (1, 0.051, 1.3e-07, -2), not a digit inside a name such as /Bone_3.
_NUMBER = re.compile(r"(?<![\w./])[-+]?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")


def _aggregate(messages: list[str]) -> dict[str, tuple[list[str], list[list[str]]]]:
    """Messages grouped by their text with the numbers taken out: template -> (its parts between
    the numbers, the numbers of each occurrence)."""
    groups: dict[str, tuple[list[str], list[list[str]]]] = {}
    for message in messages:
        template = _NUMBER.sub("#", message)
        parts, numbers = groups.setdefault(template, (_NUMBER.split(message), []))
        numbers.append(_NUMBER.findall(message))
    return groups


def _join(parts: list[str], numbers: list[list[str]]) -> str:
    """The message with each number slot written as its range over the occurrences (``0.051 to 0.057``)."""
    text = parts[0]
    for slot, part in enumerate(parts[1:]):
        values = sorted({row[slot] for row in numbers}, key=float)
        text += values[0] if len(values) == 1 else f"{values[0]} to {values[-1]}"
        text += part
    return text


def aggregate_messages(messages: list[str]) -> list[str]:
    """Messages that differ only in their numbers, as one line: the numbers as ranges, with the count."""
    lines = []
    for parts, numbers in _aggregate(messages).values():
        lines.append(_join(parts, numbers) + (f" ({len(numbers)} times)" if len(numbers) > 1 else ""))
    return lines


def frame_warning_lines(frame_rows: list[dict], figures: str = "each frame's figures are in the report") -> list[str]:
    """One line per kind of frame warning: messages that differ only in their numbers are one line,
    the numbers shown as their range, with the count of frames and which (``figures`` says where
    each frame's own figures are)."""
    occurrences: dict[str, list[tuple[float, str]]] = {}
    for row in frame_rows:
        for warning in row.get("warnings", ()):
            occurrences.setdefault(_NUMBER.sub("#", warning), []).append((row["time"], warning))
    lines = []
    for found in occurrences.values():
        ((parts, numbers),) = _aggregate([w for _, w in found]).values()
        frames = sorted({t for t, _ in found})
        if len(frames) == 1:
            lines.append(f"warning: frame {frames[0]:g}: {_join(parts, numbers)}")
        else:
            lines.append(f"warning: {len(frames)} frames ({frame_ranges(frames)}): {_join(parts, numbers)} ({figures})")
    return lines


def dynamics_summary(jobs: list[SkinJob], frame_rows: list[dict]) -> dict:
    """Per dynamic skin: the largest lag (and its frame), the frames over ``lag_warning`` and those
    whose jiggle energy grew while the input stood still."""
    summary = {}
    for job in jobs:
        if not job.config.dynamics:
            continue
        path = str(job.skin.path)
        rows = [(row["time"], row["meshes"][path]["dynamics"]) for row in frame_rows if path in row["meshes"]]
        worst = max(rows, key=lambda r: r[1]["lag_share"], default=(None, {"lag_share": 0.0, "lag": 0.0}))
        summary[path] = {
            "max_lag": worst[1]["lag"],
            "max_lag_share": worst[1]["lag_share"],
            "max_lag_frame": worst[0],
            "lag_warning": job.config.lag_warning,
            "frames_over_lag_warning": [t for t, d in rows if d["lag_share"] > job.config.lag_warning],
            "frames_energy_grew": [t for t, d in rows if d["energy_grew"]],
            "max_jiggle_energy": max((d["jiggle_energy"] for _, d in rows), default=0.0),
        }
    return summary


def _dynamics_lines(summary: dict) -> list[str]:
    return [f"dynamics {path}: largest lag behind the input {d['max_lag']:.4g} scene units "
            f"({d['max_lag_share']:.2%} of the diagonal)"
            + (f" at frame {d['max_lag_frame']:g}" if d["max_lag_frame"] is not None else "")
            for path, d in summary.items()]


def _dynamics_warning_lines(summary: dict) -> list[str]:
    lines = []
    for path, d in summary.items():
        if d["frames_over_lag_warning"]:
            frames = d["frames_over_lag_warning"]
            lines.append(f"warning: {path} lags more than lag_warning = {d['lag_warning']:.2%} of the diagonal on "
                         f"{len(frames)} frame(s), {frames[0]:g} to {frames[-1]:g}")
        if d["frames_energy_grew"]:
            frames = d["frames_energy_grew"]
            lines.append(f"warning: {path}: the jiggle energy grew while the input stood still on {len(frames)} "
                         f"frame(s) from {frames[0]:g} (raise iterations or dynamics_substeps)")
    return lines


def run_report(options: DeformOptions, run: RunSetup, device: str, preview_path: Path | None,
               report_path: Path | None, plan: OutputPlan, total_s: float, t_begin: float, *, read_s: float,
               solve_s: float, write_s: float, write_finish_s: float, frame_rows: list[dict], worst: dict,
               warning_frames: list[float], authoring, chunk_description: dict | None) -> dict:
    """The JSON report of a run set up as ``run`` on ``device`` that took ``total_s`` from
    ``t_begin``: what was read, solved and written, ``frame_rows`` (a row per solved frame), where
    the time went (the frame loop's ``read_s``, ``solve_s`` and ``write_s``, of which
    ``write_finish_s`` after the last frame), the ``worst`` displacement, the frames with warnings,
    and every skin's unsettled, strained and quality account; ``authoring``: the frame loop's
    hand-over; ``chunk_description``: a --chunk run's (``ChunkRun.finish``)."""
    setup_s = run.t_bind - t_begin - run.compile_s
    report = {
        "tool": "pyramid-warp",
        "input": str(Path(options.input).resolve()),
        "output": str(run.output_path),
        "preview": None if preview_path is None else str(preview_path),
        "report": None if report_path is None else str(report_path),
        "device": device,
        # What each figure is measured in (docs/troubleshooting.md, "The report").
        "units": REPORT_UNITS,
        "selection": {"how": run.selection.how, "kinds": run.selection.kinds, "summary": run.selection.describe()},
        "stage": stage_row(run.metrics),
        "frames": {
            "spec": run.grid.spec,
            "stride": run.grid.stride,
            "solved": [float(run.times[run.solved][0]), float(run.times[run.solved][-1])],
            "solved_count": int(run.solved.sum()),
            "written": [float(run.times[0]), float(run.times[-1])],
            "written_count": len(run.times),
        },
        "meshes": [mesh_row(job, [str(p.GetPath()) for p in run.collider_prims]) for job in run.jobs],
        "per_frame": frame_rows,
        "summary": {
            "frames": int(run.solved.sum()),
            "device": device,
            "total_s": total_s,
            # Where the time went; the parts add up to total_s.
            "setup_s": setup_s,  # checking the outputs, opening the stage, reading the skins and settings
            "compile_s": run.compile_s,  # compiling (first run) or loading the kernels
            "bind_s": run.bind_s,  # building each skin's solver (rest pose, coordinates, probes)
            "read_s": read_s,
            "solve_s": solve_s,
            "write_s": write_s,  # the frame loop's share: handing frames over, and the last ones at the end
            "write_finish_s": write_finish_s,  # the part of write_s after the last frame: the last frames, the saves
            "other_s": max(0.0, total_s - setup_s - run.compile_s - run.bind_s - read_s - solve_s - write_s),
            "authoring_s": authoring.busy_s,  # USD authoring, overlapped with the loop or its device work
            "authoring": authoring.mode,  # where it ran: "inline", "thread" or "process"
            "writers": run.writers,  # USD writer processes (several: the samples are in value-clip layers)
            "output_bytes": sum(plan.size(path) for path in [run.output_path, *run.pool_paths]),
            "preview_bytes": 0 if preview_path is None else plan.size(preview_path),
            "max_displacement": worst["displacement"],
            "max_displacement_frame": worst["time"],
            "max_displacement_mesh": worst["mesh"],
            "frames_with_warnings": warning_frames,
            "warnings": run.warnings,
            "unsettled": [r for r in (job.settle_report() for job in run.jobs) if r is not None],
            "strained": [r for job in run.jobs for r in job.strain_report()],
            "quality": {str(job.skin.path): job.quality_summary() for job in run.jobs if job.quality_rows},
        },
    }
    if run.chunk is not None:
        report["chunk"] = {**chunk_description, "status": "solved"}
        report["frames"]["written"] = [chunk_description["times"][0], chunk_description["times"][-1]]
        report["frames"]["written_count"] = len(chunk_description["times"])
    if run.dynamic:
        report["summary"]["dynamics"] = dynamics_summary(run.jobs, frame_rows)
        report["frames"]["resumed_after"] = run.resume_time
        if run.chunk is not None:
            report["state"] = None if run.chunk.state_path is None else str(run.chunk.state_path)
        else:
            report["state"] = str(run.state_files.state) if options.state_every > 0 else None
    if run.pool_paths:
        report["clip_layers"] = [str(path) for path in run.pool_paths[:-1]]
        report["clip_manifest"] = str(run.pool_paths[-1])
    return report
