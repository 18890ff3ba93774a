"""The run report: stage and mesh rows for the JSON report, and the summary lines printed at the end."""

from __future__ import annotations

import dataclasses
import re

from ..settings import preset_overrides
from ..usd.stage import StageMetrics
from .job import SkinJob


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


def frame_ranges(times: list[float]) -> str:
    """``1, 4-9, 12``: runs of consecutive frames (step 1) written as ranges."""
    runs: list[list[float]] = []
    for t in times:
        if runs and abs(t - runs[-1][-1] - 1.0) < 1e-9:
            runs[-1].append(t)
        else:
            runs.append([t])
    return ", ".join(f"{r[0]:g}" if len(r) == 1 else f"{r[0]:g}-{r[-1]:g}" for r in runs)


#: Where the summary says USD authoring ran (``summary["authoring"]``; background_writer says why).
AUTHORING_PLACES = {"thread": "on the writer thread, overlapped",
                    "inline": "between launching a frame and waiting for it, overlapped",
                    "process": "in the writer process, overlapped"}


def report_summary_lines(report: dict) -> list[str]:
    """The end-of-run summary printed by the CLI."""
    s = report["summary"]
    f = report["frames"]
    selection = report["selection"]
    chosen = [selection["summary"]] if selection["how"] == "automatic" else []  # say what was taken
    return chosen + [
        f"solved {f['solved_count']} frame(s) {f['solved'][0]:g} to {f['solved'][1]:g} on {s['device']} "
        f"in {s['total_s']:.2f} s (read {s['read_s']:.2f} s, solve {s['solve_s']:.2f} s, write {s['write_s']:.2f} s; "
        f"USD authoring {s['authoring_s']:.2f} s {AUTHORING_PLACES[s['authoring']]})",
        f"wrote {report['output']} ({s['output_bytes'] / 1e6:.2f} MB, frames {f['written'][0]:g} to {f['written'][1]:g})",
    ] + ([f"preview: {report['preview']}"] if report["preview"] else []) + [
        f"largest displacement from the input: {s['max_displacement']:.4g}"
        + (f" ({s['max_displacement_mesh']}, frame {s['max_displacement_frame']:g})" if s["max_displacement_mesh"] else ""),
    ] + [f"{mesh}: worst strain RMS {q['strain_rms']:.3g} (frame {q['strain_rms_frame']}), "
         f"p99 {q['strain_p99']:.3g}" + (f", volume {100 * q['volume_change']:+.2f}%" if q.get("volume_change") is not None else "")
         + f", new folds {q.get('new_folds', 0)}" for mesh, q in s.get("quality", {}).items()
    ] + [f"warning: {u['mesh']} did not settle on frame(s) {frame_ranges(u['frames'])}; try {u['try']}"
         for u in s.get("unsettled", [])] + _dynamics_lines(s.get("dynamics", {})) + (
        [f"resumed: frames up to {f['resumed_after']:g} come from the saved state, the rest were solved"]
        if f.get("resumed_after") is not None else []
    ) + [f"warning: {w}" for w in s["warnings"]] + frame_warning_lines(report["per_frame"])


def frame_warning_lines(frame_rows: list[dict]) -> list[str]:
    """One line per kind of frame warning, with the frames it occurred on (the figures in a warning
    vary per frame; the first is shown and the report has them all)."""
    kinds: dict[str, tuple[str, list[float]]] = {}
    for row in frame_rows:
        for warning in row.get("warnings", ()):
            _, frames = kinds.setdefault(re.sub(r"\d+", "#", warning), (warning, []))
            if not frames or frames[-1] != row["time"]:
                frames.append(row["time"])
    lines = []
    for first, frames in kinds.values():
        shown = ", ".join(f"{t:g}" for t in frames[:12]) + (f" and {len(frames) - 12} more" if len(frames) > 12 else "")
        lines.append(f"warning: frame{'s' if len(frames) > 1 else ''} {shown}: {first}"
                     + (" (first of them; each frame's figures are in the report)" if len(frames) > 1 else ""))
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
    lines = []
    for path, d in summary.items():
        at = f" at frame {d['max_lag_frame']:g}" if d["max_lag_frame"] is not None else ""
        lines.append(f"dynamics {path}: largest lag behind the input {d['max_lag']:.4g} "
                     f"({d['max_lag_share']:.2%} of the diagonal){at}")
        if d["frames_over_lag_warning"]:
            frames = d["frames_over_lag_warning"]
            lines.append(f"warning: {path} lags more than lag_warning = {d['lag_warning']:.2%} of the diagonal on "
                         f"{len(frames)} frame(s), {frames[0]:g} to {frames[-1]:g}")
        if d["frames_energy_grew"]:
            frames = d["frames_energy_grew"]
            lines.append(f"warning: {path}: the jiggle energy grew while the input stood still on {len(frames)} "
                         f"frame(s) from {frames[0]:g} (raise iterations or substeps)")
    return lines
