"""``pyramid-warp inspect``: what ``deform`` would do with a stage, without solving."""

from __future__ import annotations

from pathlib import Path

from ..usd.reader import SkinSource, load_skins
from ..usd.schema import (
    REST_POINTS_ATTR,
    read_painted_weights,
    read_prim_settings,
)
from ..usd.stage import (
    make_frame_grid,
    mesh_paths,
    open_stage,
    output_times,
    read_stage_metrics,
    select_collider_prims,
    select_skin_prims,
)
from .frame_loop import frame_range
from .report import stage_row


def inspect(input_path, meshes=(), colliders=(), frames: str | None = None) -> dict:
    """What ``deform`` would do, without solving: metrics, frame grid, skins (input kind, point
    counts, rest pose, painted maps, settings found) and colliders.  Raises InputError like
    ``deform`` does."""
    stage = open_stage(input_path)
    metrics = read_stage_metrics(stage)
    skin_prims = select_skin_prims(stage, meshes)
    collider_prims = select_collider_prims(stage, colliders)
    skins = load_skins(stage, skin_prims, "cpu", reference_time=metrics.start)
    start, end, range_warnings = frame_range(metrics, skins)
    grid = make_frame_grid(frames, start, end)
    input_samples = sorted({float(t) for skin in skins for t in skin.input_sample_times()})
    times, solved = output_times(grid, start, end, input_samples, solve_input_samples=frames is None)
    solved_times = times[solved]
    skin_rows = []
    for skin in skins:
        skin.check_point_counts()
        skin_rows.append({
            "path": str(skin.path),
            "input": skin.kind,
            "points": skin.num_points,
            "faces": len(skin.face_vertex_counts),
            "painted": sorted(read_painted_weights(skin.prim, skin.num_points, grid.times[0])),
            "settings": {k: _plain(v) for k, v in read_prim_settings(skin.prim).items()},
            "rest_pose": _rest_source_name(skin),
            "warnings": skin.warnings,
        })
    collider_rows = []
    if collider_prims:
        from ..usd.colliders import collider_motion  # a stage without colliders never loads collision/

        collider_rows = [{"path": str(p.GetPath()), "type": p.GetTypeName(), **motion}
                         for p, motion in zip(collider_prims, collider_motion(stage, collider_prims))]
    return {
        "input": str(Path(input_path).resolve()),
        "stage": stage_row(metrics),
        "frames": {"spec": grid.spec, "first": float(solved_times[0]), "last": float(solved_times[-1]),
                   "count": len(solved_times), "stride": grid.stride, "written": len(times)},
        "skins": skin_rows,
        "colliders": collider_rows,
        "meshes_in_stage": mesh_paths(stage),
        "warnings": list(metrics.warnings) + range_warnings,
    }


def _rest_source_name(skin: SkinSource) -> str:
    attr = skin.prim.GetAttribute(REST_POINTS_ATTR)
    if attr and attr.HasValue():
        return REST_POINTS_ATTR
    return "UsdSkel bind pose" if skin.skinned else "first solved frame"


def _plain(value):
    if isinstance(value, (bool, int, float, str)):
        return value
    return str(value)


def format_inspect(info: dict) -> str:
    """The human-readable form of :func:`inspect`."""
    s = info["stage"]
    f = info["frames"]
    lines = [
        f"input: {info['input']}",
        f"stage: upAxis {s['upAxis']}, metersPerUnit {s['metersPerUnit']:g}, {s['timeCodesPerSecond']:g} time codes/s, "
        f"range {s['startTimeCode']:g} to {s['endTimeCode']:g}",
        f"frames: {f['spec']} -> {f['count']} frame(s), {f['first']:g} to {f['last']:g}, stride {f['stride']:g}",
        f"skins ({len(info['skins'])}):",
    ]
    for skin in info["skins"]:
        lines.append(f"  {skin['path']}: {skin['input']} input, {skin['points']} points, {skin['faces']} faces, "
                     f"rest pose: {skin['rest_pose']}")
        lines.append(f"    painted maps: {', '.join(skin['painted']) or 'none'}")
        settings = ", ".join(f"{k} = {v}" for k, v in skin["settings"].items())
        lines.append(f"    settings on the prim: {settings or 'none'}")
        lines.extend(f"    warning: {w}" for w in skin["warnings"])
    lines.append(f"colliders ({len(info['colliders'])}):")
    for c in info["colliders"]:
        skinned = ", skinned (UsdSkel)" if c["skinned"] else ""
        lines.append(f"  {c['path']}: {c['type']}{skinned}{', animated' if c['animated'] else ', static'}")
    lines.extend(f"warning: {w}" for w in info["warnings"])
    return "\n".join(lines)
