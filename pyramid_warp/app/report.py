"""The run report: stage and mesh rows for the JSON report, and the summary lines printed at the end."""

from __future__ import annotations

import dataclasses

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
    }


def report_summary_lines(report: dict) -> list[str]:
    """The end-of-run summary printed by the CLI."""
    s = report["summary"]
    f = report["frames"]
    return [
        f"solved {f['solved_count']} frame(s) {f['solved'][0]:g} to {f['solved'][1]:g} on {s['device']} "
        f"in {s['total_s']:.2f} s (read {s['read_s']:.2f} s, solve {s['solve_s']:.2f} s, write {s['write_s']:.2f} s)",
        f"wrote {report['output']} ({s['output_bytes'] / 1e6:.2f} MB, frames {f['written'][0]:g} to {f['written'][1]:g})",
        f"preview: {report['preview']}",
        f"largest displacement from the input: {s['max_displacement']:.4g}"
        + (f" ({s['max_displacement_mesh']}, frame {s['max_displacement_frame']:g})" if s["max_displacement_mesh"] else ""),
    ] + [f"warning: {w}" for w in s["warnings"]] + _frame_warning_lines(report["per_frame"]) + (
        [f"frames with warnings: {', '.join(f'{t:g}' for t in s['frames_with_warnings'])}"]
        if s["frames_with_warnings"] else [])


#: Per-frame warnings printed in the summary before the rest is only counted.
MAX_FRAME_WARNING_LINES = 20


def _frame_warning_lines(rows: list[dict]) -> list[str]:
    """What went wrong on which frame (a rollback and its fallback, pinched vertices, ...)."""
    lines = [f"warning: frame {row['time']:g}: {w}" for row in rows for w in row.get("warnings", ())]
    if len(lines) > MAX_FRAME_WARNING_LINES:
        more = len(lines) - MAX_FRAME_WARNING_LINES
        lines = lines[:MAX_FRAME_WARNING_LINES] + [f"warning: ... and {more} more (see the report's per_frame rows)"]
    return lines
