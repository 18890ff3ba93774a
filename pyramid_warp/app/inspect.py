"""``pyramid-warp inspect``: what ``deform`` would do with a stage, without solving.

Every mesh of the stage is listed with its kind (UsdSkel-bound, animated points, animated
transform, static), its counts and what ``deform`` would do with it: deform it (and how it was
selected), collide with it, leave it alone (and why), or refuse it (and why: the checks ``deform``
makes before the first frame, run here without binding)."""

from __future__ import annotations

from pathlib import Path

from pxr import Usd, UsdGeom

from ..core.topology import weld_vertices
from ..core.validation import bbox_diagonal, check_finite_points
from ..errors import InputError
from ..settings import skin_config
from ..usd.reader import SkinSource, load_skins, world_transform_might_vary
from ..usd.schema import (
    REST_POINTS_ATTR,
    ROLE_ATTR,
    USD_NAME_OF_MAP,
    USD_NAME_OF_SETTING,
    check_painted_map_names,
    read_painted_weights,
    read_prim_settings,
)
from ..usd.provenance import find_deltas, stacked_message
from ..usd.stage import (
    deforming_meshes,
    make_frame_grid,
    open_stage,
    output_times,
    read_stage_metrics,
    select_collider_prims,
    select_skins,
)
from ..usd.writer import MeshOutput, check_overrides_win
from .report import stage_row
from .run_setup import frame_range


def inspect(input_path, meshes=(), colliders=(), frames: str | None = None, allow_stacked: bool = False) -> dict:
    """What ``deform`` would do, without solving: metrics, frame range, every mesh (kind, counts,
    what deform would do and why), the skins it would deform (rest pose, painted maps, settings),
    the colliders and the pyramid-warp deltas the input already holds (``allow_stacked``: as
    ``deform --allow-stacked`` would take them).  A stage deform would refuse is described, not
    raised; flags that name missing prims raise InputError like ``deform`` does."""
    stage = open_stage(input_path)
    metrics = read_stage_metrics(stage)
    deltas = find_deltas(stage)
    collider_prims = select_collider_prims(stage, colliders)
    try:
        selection = select_skins(stage, meshes)
    except InputError as exc:
        if meshes:  # a --mesh that names nothing usable is a usage error here too
            raise
        selection, stopped = None, str(exc).split(";")[0]
    else:
        stopped = None
    selected = {str(p.GetPath()) for p in selection.prims} if selection else set()

    skins, refusals = [], {}
    for prim in selection.prims if selection else ():
        try:
            skins.append(_checked_skin(stage, prim, metrics.start))
        except ValueError as exc:
            refusals[str(prim.GetPath())] = str(exc)
    start, end, range_warnings = frame_range(metrics, skins)
    grid = make_frame_grid(frames, start, end)
    input_samples = sorted({float(t) for skin in skins for t in skin.input_sample_times()})
    times, solved = output_times(grid, start, end, input_samples, solve_input_samples=frames is None)
    solved_times = times[solved]
    for skin in list(skins):
        try:
            _check_animation(skin, solved_times)
        except ValueError as exc:
            refusals[str(skin.path)] = str(exc)
            skins.remove(skin)
    if deltas and not allow_stacked:  # deform stops here first
        stopped = stacked_message(input_path, deltas)
    if refusals and stopped is None:
        refused = [str(p.GetPath()) for p in selection.prims if str(p.GetPath()) in refusals]
        stopped = (f"prim{'s' if len(refused) > 1 else ''} {', '.join(refused)} would be refused"
                   + (" (pass --mesh to deform the others)" if len(selected) > len(refused) else ""))

    skin_rows = [{
        "path": str(skin.path),
        "input": skin.kind,
        "points": skin.num_points,
        "faces": len(skin.face_vertex_counts),
        "painted": sorted(read_painted_weights(skin.prim, skin.num_points, solved_times[0])),
        "settings": {k: _plain(v) for k, v in read_prim_settings(skin.prim).items()},
        "rest_pose": _rest_source_name(skin),
        "warnings": skin.warnings,
    } for skin in skins]
    collider_paths = {str(p.GetPath()) for p in collider_prims}
    collider_rows = []
    if collider_prims:
        from ..usd.colliders import (
            collider_motion,  # a stage without colliders never loads collision/
        )

        collider_rows = [{"path": str(p.GetPath()), "type": p.GetTypeName(), **motion}
                         for p, motion in zip(collider_prims, collider_motion(stage, collider_prims))]
    mesh_rows = [_mesh_row(prim, kind, selection, selected, collider_paths, refusals)
                 for prim, kind in _meshes_with_kinds(stage)]
    return {
        "input": str(Path(input_path).resolve()),
        "stage": stage_row(metrics),
        "frames": {"spec": grid.spec, "first": float(solved_times[0]), "last": float(solved_times[-1]),
                   "count": len(solved_times), "stride": grid.stride, "written": len(times), "range": [start, end]},
        "selection": None if selection is None else {"how": selection.how, "summary": selection.describe()},
        "deform_would": "stop: " + stopped if stopped else "run",
        "meshes": mesh_rows,
        "skins": skin_rows,
        "colliders": collider_rows,
        "deltas": [{"layer": d.layer, "role": d.role, "version": d.version, "input": d.input} for d in deltas],
        "warnings": list(metrics.warnings) + range_warnings + ([selection.instances_note()]
                                                               if selection and selection.instances_note() else []),
    }


def _meshes_with_kinds(stage: Usd.Stage) -> list[tuple[Usd.Prim, str]]:
    """Every mesh, those inside instances included, with its kind."""
    deforming = {prim.GetPath(): kind for prim, kind in deforming_meshes(stage, instance_proxies=True)}
    found = []
    for prim in stage.Traverse(Usd.TraverseInstanceProxies()):
        if prim.IsA(UsdGeom.Mesh):
            kind = deforming.get(prim.GetPath())
            if kind is None:
                kind = "animated transform" if world_transform_might_vary(prim) else "static"
            found.append((prim, kind))
    return found


def _mesh_row(prim, kind, selection, selected, colliders, refusals) -> dict:
    path = str(prim.GetPath())
    mesh = UsdGeom.Mesh(prim)
    points = mesh.GetPointsAttr().Get(Usd.TimeCode.EarliestTime())
    counts = mesh.GetFaceVertexCountsAttr().Get(Usd.TimeCode.EarliestTime())
    role = prim.GetAttribute(ROLE_ATTR)
    row = {"path": path, "kind": kind, "points": 0 if points is None else len(points),
           "faces": 0 if counts is None else len(counts), "role": str(role.Get()) if role and role.HasValue() else None}
    if path in refusals:
        row["deform_would"], row["why"] = "refuse", refusals[path]
    elif path in selected:
        row["deform_would"], row["why"] = "deform", ("chosen automatically: it deforms and no mesh is selected by "
                                                     f"--mesh or {ROLE_ATTR}" if selection.how == "automatic"
                                                     else f"selected by {selection.how}")
    elif path in colliders:
        row["deform_would"], row["why"] = "collide", "a collider"
    elif prim.IsInstanceProxy():
        row["deform_would"], row["why"] = "leave", ("inside an instance, where a layer cannot override it; make its "
                                                    "instance editable (instanceable = false) to deform it")
    elif selection is not None and selection.how != "automatic" and kind in ("UsdSkel-bound", "animated points"):
        row["deform_would"], row["why"] = "leave", f"not selected ({selection.how} chose others)"
    elif kind == "animated transform":
        row["deform_would"], row["why"] = "leave", "it only moves rigidly; pass --mesh to deform it anyway"
    elif kind == "static":
        row["deform_would"], row["why"] = "leave", "nothing animates it"
    else:
        row["deform_would"], row["why"] = "leave", f"its {ROLE_ATTR} is {row['role']!r}"
    return row


def _checked_skin(stage: Usd.Stage, prim: Usd.Prim, reference_time: float) -> SkinSource:
    """The checks deform makes on a mesh before its first frame, without binding it: readable
    topology and animation, valid settings, a finite rest pose, and a mesh the solver accepts (after
    welding, with its non_manifold policy), and overs of the delta that would show.  Raises
    ValueError naming the culprit."""
    (skin,) = load_skins(stage, [prim], "cpu", reference_time=reference_time)
    skin.check_point_counts()
    config = skin_config(read_prim_settings(prim), {}, {}, {}, str(skin.path), None)
    check_painted_map_names(prim)
    rest, _ = skin.rest_points(None, reference_time)
    try:
        rest = check_finite_points(rest, "rest points")
        diagonal = bbox_diagonal(rest)
        welding = weld_vertices(rest, skin.face_vertex_counts, skin.face_vertex_indices,
                                config.weld_tolerance * diagonal)
        welding.topology(config.non_manifold)
    except ValueError as exc:
        raise InputError(f"prim {skin.path}: {exc}") from None
    check_overrides_win(stage.GetRootLayer().identifier, [MeshOutput.for_skin(skin)], reference_time)
    return skin


def _check_animation(skin: SkinSource, times) -> None:
    """Time-sampled points are read at every frame deform would solve (NaN, changing counts)."""
    if skin.kind != "points":
        skin.world_points(float(times[0]))
        return
    for t in times:
        skin.authored_points(float(t))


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
        f"meshes ({len(info['meshes'])}):",
    ]
    for mesh in info["meshes"]:
        lines.append(f"  {mesh['path']}: {mesh['kind']}, {mesh['points']} points, {mesh['faces']} faces -> "
                     f"{mesh['deform_would']}: {mesh['why']}")
    lines.append(f"skins ({len(info['skins'])}):")
    for skin in info["skins"]:
        lines.append(f"  {skin['path']}: {skin['input']} input, {skin['points']} points, {skin['faces']} faces, "
                     f"rest pose: {skin['rest_pose']}")
        # The text names what is on the prim as it is spelt there; --json uses the Python/TOML names.
        lines.append(f"    painted maps: {', '.join(USD_NAME_OF_MAP[k] for k in skin['painted']) or 'none'}")
        settings = ", ".join(f"{USD_NAME_OF_SETTING[k]} = {v}" for k, v in skin["settings"].items())
        lines.append(f"    settings on the prim: {settings or 'none'}")
        lines.extend(f"    warning: {w}" for w in skin["warnings"])
    lines.append(f"colliders ({len(info['colliders'])}):")
    for c in info["colliders"]:
        skinned = ", skinned (UsdSkel)" if c["skinned"] else ""
        lines.append(f"  {c['path']}: {c['type']}{skinned}{', animated' if c['animated'] else ', static'}")
    for delta in info["deltas"]:
        lines.append(f"pyramid-warp {delta['role']} in the input: {delta['layer']} (written by pyramid-warp "
                     f"{delta['version']} from {delta['input']})")
    lines.append(f"deform would {info['deform_would']}")
    lines.extend(f"warning: {w}" for w in info["warnings"])
    return "\n".join(lines)
