"""The frame loop: read -> [collisions, pass 1] -> Deformer.solve -> write, plus inspect and the report.

One ``SkinJob`` per deformed mesh owns its Deformer, painted maps and (only when colliders are
selected) its CollisionPipeline; ``deform`` walks every output time once, in increasing order.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import warp as wp
from pxr import Usd, UsdGeom

from .config import SolverConfig
from .usd_io import (
    DeltaLayerWriter,
    InputError,
    REST_POINTS_ATTR,
    MeshOutput,
    SkinSource,
    StageMetrics,
    load_skins,
    make_frame_grid,
    mesh_paths,
    open_stage,
    output_times,
    read_painted_weights,
    read_prim_settings,
    read_stage_metrics,
    select_collider_prims,
    select_skin_prims,
    world_to_local,
    write_file_atomically,
)

OUTPUT_SUFFIXES = (".usd", ".usdc", ".usda")
SOLVE_WEIGHTS = ("attract", "stiffness", "edge_strain", "mass", "pinned")
UP_VECTORS = {"Y": (0.0, 1.0, 0.0), "Z": (0.0, 0.0, 1.0)}


@dataclass
class DeformOptions:
    """Everything ``deform`` needs; the CLI fills it from its flags."""

    input: Path
    output: Path
    meshes: tuple[str, ...] = ()
    colliders: tuple[str, ...] = ()
    frames: str | None = None
    device: str | None = None  # None: the first CUDA device if there is one, else the CPU
    settings: dict = field(default_factory=dict)  # command-line SolverConfig overrides
    config_file: Path | None = None
    report: Path | None = None
    rest_frame: float | None = None
    save_every: int = 25
    collision_substeps: int = 4


# ------------------------------------------------------------------------------------------------
# Settings


def resolve_device(name: str | None) -> str:
    """``None``/``"auto"`` -> ``cuda:0`` when Warp sees a GPU, else ``cpu``; otherwise validated."""
    if name is None or name == "auto":
        return "cuda:0" if wp.get_cuda_device_count() > 0 else "cpu"
    try:
        return str(wp.get_device(name))
    except (RuntimeError, ValueError):
        available = ", ".join(str(d) for d in wp.get_devices())
        raise InputError(f"--device {name!r}: no such device (available: {available})") from None


def load_config_file(path: Path | None) -> tuple[dict, dict]:
    """A TOML file of SolverConfig fields, with optional ``[mesh."/prim/path"]`` tables.

    Returns (settings for every mesh, prim path -> settings for that mesh)."""
    if path is None:
        return {}, {}
    try:
        import tomllib
    except ModuleNotFoundError:  # Python < 3.11
        import tomli as tomllib
    path = Path(path)
    try:
        with open(path, "rb") as stream:
            table = tomllib.load(stream)
    except FileNotFoundError:
        raise InputError(f"--config {path}: file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"--config {path}: not valid TOML: {exc}") from None
    per_mesh = table.pop("mesh", {})
    if not isinstance(per_mesh, dict) or not all(isinstance(v, dict) for v in per_mesh.values()):
        raise InputError(f'--config {path}: "mesh" must hold tables like [mesh."/Char/Body"]')
    return table, per_mesh


def skin_config(prim_settings: dict, file_settings: dict, mesh_settings: dict, cli_settings: dict,
                prim_path: str, config_path: Path | None) -> SolverConfig:
    """Defaults < ``pyramid:*`` attributes on the prim < the TOML file < its mesh table < flags."""
    config = SolverConfig.from_mapping(prim_settings, source=f"prim {prim_path}")
    if file_settings:
        config = config.updated(file_settings, source=f"--config {config_path}")
    if mesh_settings:
        config = config.updated(mesh_settings, source=f'--config {config_path} [mesh."{prim_path}"]')
    if cli_settings:
        config = config.updated(cli_settings, source="command line")
    return config


# ------------------------------------------------------------------------------------------------
# Per-mesh state


class SkinJob:
    """A skin being deformed: its Deformer, painted maps, collisions and per-frame statistics."""

    def __init__(self, skin: SkinSource, config: SolverConfig, rest: np.ndarray, rest_source: str,
                 weights: dict, device: str, time_step: float, up_axis: str = "Y"):
        import pyramid_warp as pw

        self.skin = skin
        self.config = config
        self.rest_source = rest_source
        self.weights = weights
        self.time_step = time_step
        self.output = MeshOutput.for_skin(skin)
        self.collisions = None
        self.collision_weight = None
        self.previous_output = None
        self.previous_time = None
        try:
            self.deformer = pw.Deformer(rest, skin.face_vertex_counts, skin.face_vertex_indices, config=config,
                                        device=device, up_axis=UP_VECTORS[up_axis])
        except ValueError as exc:
            raise InputError(f"prim {skin.path}: {exc}") from None
        self._solve_weights = {k: weights[k] for k in SOLVE_WEIGHTS if k in weights}

    def attach_colliders(self, stage: Usd.Stage, collider_paths: list[str], device: str, substeps: int) -> None:
        # Imported here so that a stage without colliders never needs the collision module.
        from .collision import CollisionPipeline

        # Collisions act on the solver's (welded) vertices, like the solve they feed.
        self.collisions = CollisionPipeline.from_stage(stage, collider_paths,
                                                       num_skin_points=self.deformer.num_solver_points,
                                                       device=device, substeps=substeps)
        if "collision_weight" in self.weights:
            welded_weight = self.deformer.to_solver(self.weights["collision_weight"])
            self.collision_weight = wp.array(welded_weight.astype(np.float32), dtype=wp.float32, device=device)

    def solve(self, t: float, target: wp.array) -> tuple[np.ndarray, dict]:
        """Deform frame ``t`` from its world-space input ``target``; returns (world points, stats)."""
        contacts = None
        solve_input = target
        if self.collisions is not None:
            self.collisions.begin_frame(self.previous_time, t)
            welded_target = target
            if not self.deformer.welding.is_identity:
                welded_target = wp.array(self.deformer.to_solver(target.numpy()), dtype=wp.vec3, device=target.device)
            solve_input = self.collisions.resolve_input(self.previous_output, welded_target,
                                                        collision_weight=self.collision_weight)
            contacts = self.collisions
        try:
            out = self.deformer.solve(solve_input, contacts=contacts, time_step=self.time_step,
                                      **self._solve_weights)
        except ValueError as exc:
            raise InputError(f"prim {self.skin.path}, frame {t:g}: {exc}") from None
        stats = self.deformer.stats
        history = np.asarray(stats.residual_history)
        row = {
            "iterations": int(stats.iterations),
            "residual": float(history[-1]) if history.size else 0.0,
            "solve_ms": float(stats.solve_ms),
            "converged": bool(stats.converged),
            "rollbacks": int(stats.rollbacks),
            "frozen_vertices": int(np.asarray(stats.frozen_vertices).size),
        }
        if self.collisions is not None:
            row["collisions"] = {k: (float(v) if k == "max_penetration" else int(v))
                                 for k, v in self.collisions.frame_report().items()}
            self.previous_output = wp.array(out, dtype=wp.vec3, device=target.device)
            out = self.deformer.from_solver(out)
        self.previous_time = t
        return out, row

    def frame_warnings(self, row: dict) -> list[str]:
        warnings = []
        if row["rollbacks"]:
            warnings.append(f"{self.skin.path}: the safeguard rolled back {row['rollbacks']} time(s)")
        if self.config.tolerance > 0.0 and not row["converged"]:
            warnings.append(f"{self.skin.path}: not converged after {row['iterations']} iterations")
        pinched = row.get("collisions", {}).get("pinched", 0)
        if pinched:
            warnings.append(f"{self.skin.path}: {pinched} pinched vertex(es) resolved softly")
        return warnings


# ------------------------------------------------------------------------------------------------
# Progress


class Progress:
    """A bar on a terminal, else one flushed line per solved frame; optional ``ALF_PROGRESS NN%``
    lines on stdout for render-farm queues (Tractor, Deadline)."""

    def __init__(self, stream=None, quiet: bool = False, alf: bool = False, bar: bool | None = None,
                 alf_stream=None):
        self.total = 1
        self.stream = stream if stream is not None else sys.stderr
        self.alf_stream = alf_stream if alf_stream is not None else sys.stdout
        self.quiet = quiet
        self.alf = alf
        self.bar = self.stream.isatty() if bar is None else bar
        self._start = time.perf_counter()
        self._last_percent = -1
        self.done = 0

    def start(self, total: int) -> None:
        """Begin counting ``total`` solved frames."""
        self.total = max(int(total), 1)
        self.done = 0
        self._start = time.perf_counter()

    def frame(self, t: float, iterations: int, residual: float, ms: float) -> None:
        self.done += 1
        elapsed = time.perf_counter() - self._start
        eta = elapsed / self.done * (self.total - self.done)
        text = (f"frame {t:g} ({self.done}/{self.total})  iterations {iterations}  residual {residual:.3g}  "
                f"{ms:.1f} ms  ETA {_clock(eta)}")
        if not self.quiet:
            if self.bar:
                width = 24
                filled = int(width * self.done / self.total)
                end = "\n" if self.done == self.total else ""
                self.stream.write(f"\r[{'#' * filled}{'-' * (width - filled)}] {text}\x1b[K{end}")
            else:
                self.stream.write(text + "\n")
            self.stream.flush()
        percent = int(100 * self.done / self.total)
        if self.alf and percent != self._last_percent:
            self.alf_stream.write(f"ALF_PROGRESS {percent}%\n")
            self.alf_stream.flush()
            self._last_percent = percent


def _clock(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


# ------------------------------------------------------------------------------------------------
# deform


def _check_output_paths(options: DeformOptions) -> None:
    output = Path(options.output)
    if output.suffix not in OUTPUT_SUFFIXES:
        raise InputError(f"-o {output}: the output must end in {', '.join(OUTPUT_SUFFIXES)} (.usdc recommended)")
    if not output.parent.resolve().is_dir():
        raise InputError(f"-o {output}: folder {output.parent} does not exist")
    if output.resolve() == Path(options.input).resolve():
        raise InputError(f"-o {output}: the output would overwrite the input")
    if options.report is not None and not Path(options.report).parent.resolve().is_dir():
        raise InputError(f"--report {options.report}: folder {Path(options.report).parent} does not exist")


def _frame_range(metrics: StageMetrics, skins: list[SkinSource]) -> tuple[float, float, list[str]]:
    """The stage's range, or (when none is authored) the span of the skins' own time samples."""
    if metrics.has_authored_range:
        return metrics.start, metrics.end, []
    spans = [s for s in (skin.time_sample_range() for skin in skins) if s is not None]
    if not spans:
        return metrics.start, metrics.end, []
    start, end = min(s[0] for s in spans), max(s[1] for s in spans)
    return start, end, [f"the input authors no start/end time codes; using the skins' samples, {start:g} to {end:g}"]


def deform(options: DeformOptions, progress: Progress | None = None) -> dict:
    """Deform the selected skins of ``options.input`` and write the delta layer, its preview stage and
    (``options.report``) a JSON report.  Returns the report.  Raises InputError for bad input, with
    nothing written."""
    t_begin = time.perf_counter()
    _check_output_paths(options)
    device = resolve_device(options.device)
    stage = open_stage(options.input)
    metrics = read_stage_metrics(stage)
    skin_prims = select_skin_prims(stage, options.meshes)
    collider_prims = select_collider_prims(stage, options.colliders)
    overlap = {p.GetPath() for p in skin_prims} & {p.GetPath() for p in collider_prims}
    if overlap:
        raise InputError(f"prim {sorted(overlap)[0]} is selected both as a skin and as a collider")
    skins = load_skins(stage, skin_prims, device, reference_time=metrics.start)
    start, end, range_warnings = _frame_range(metrics, skins)
    grid = make_frame_grid(options.frames, start, end)
    file_settings, mesh_tables = load_config_file(options.config_file)
    unknown = set(mesh_tables) - {str(s.path) for s in skins}
    if unknown:
        raise InputError(f'--config {options.config_file}: [mesh."{sorted(unknown)[0]}"] is not a deformed mesh')

    warnings = list(metrics.warnings) + range_warnings
    jobs = []
    for skin in skins:
        config = skin_config(read_prim_settings(skin.prim), file_settings, mesh_tables.get(str(skin.path), {}),
                             options.settings, str(skin.path), options.config_file)
        weights = read_painted_weights(skin.prim, skin.num_points, grid.times[0])
        rest, rest_source = skin.rest_points(options.rest_frame, grid.times[0])
        time_step = config.time_step if config.time_step > 0.0 else grid.stride / metrics.time_codes_per_second
        job = SkinJob(skin, config, rest, rest_source, weights, device, time_step, metrics.up_axis)
        if collider_prims:
            job.attach_colliders(stage, [str(p.GetPath()) for p in collider_prims], device, options.collision_substeps)
        jobs.append(job)
        warnings.extend(skin.warnings)

    times, solved = output_times(grid, start, end)
    progress = progress or Progress(quiet=True)
    progress.start(len(grid))
    read_s = solve_s = write_s = 0.0
    frame_rows = []
    worst = {"displacement": 0.0, "time": None, "mesh": None}
    warning_frames = []
    writer = DeltaLayerWriter(options.output, options.input, stage, metrics, [job.output for job in jobs],
                              save_every=options.save_every)
    with writer:
        for t, is_solved in zip(times, solved):
            t = float(t)
            if not is_solved:
                t0 = time.perf_counter()
                locals_ = [job.skin.input_local_points(t) for job in jobs]
                t1 = time.perf_counter()
                for job, local in zip(jobs, locals_):
                    writer.write(job.skin.path, t, local)
                writer.end_frame(t)
                read_s += t1 - t0
                write_s += time.perf_counter() - t1
                continue
            row = {"time": t, "seconds": t / metrics.time_codes_per_second, "meshes": {}}
            frame_warnings = []
            for job in jobs:
                t0 = time.perf_counter()
                target = job.skin.world_points(t)
                wp.synchronize_device(target.device)  # honest read/solve split on asynchronous devices
                t1 = time.perf_counter()
                out, stats = job.solve(t, target)
                t2 = time.perf_counter()
                displacement = float(np.linalg.norm(out - target.numpy(), axis=1).max())
                writer.write(job.skin.path, t, world_to_local(out, job.skin.local_to_world(t)))
                t3 = time.perf_counter()
                read_s += t1 - t0
                solve_s += t2 - t1
                write_s += t3 - t2
                stats["max_displacement"] = displacement
                row["meshes"][str(job.skin.path)] = stats
                if displacement > worst["displacement"]:
                    worst = {"displacement": displacement, "time": t, "mesh": str(job.skin.path)}
                frame_warnings.extend(job.frame_warnings(stats))
            t4 = time.perf_counter()
            writer.end_frame(t)
            write_s += time.perf_counter() - t4
            mesh_rows = list(row["meshes"].values())
            row["iterations"] = max(r["iterations"] for r in mesh_rows)
            row["residual"] = max(r["residual"] for r in mesh_rows)
            row["solve_ms"] = sum(r["solve_ms"] for r in mesh_rows)
            if frame_warnings:
                row["warnings"] = frame_warnings
                warning_frames.append(t)
            frame_rows.append(row)
            progress.frame(t, row["iterations"], row["residual"], row["solve_ms"])
        t5 = time.perf_counter()
        output_path, preview_path = writer.commit()
        write_s += time.perf_counter() - t5

    report = {
        "tool": "pyramid-warp",
        "input": str(Path(options.input).resolve()),
        "output": str(output_path),
        "preview": str(preview_path),
        "device": device,
        "stage": _stage_row(metrics),
        "frames": {
            "spec": grid.spec,
            "stride": grid.stride,
            "solved": [float(grid.times[0]), float(grid.times[-1])],
            "solved_count": len(grid),
            "written": [float(times[0]), float(times[-1])],
            "written_count": len(times),
        },
        "meshes": [_mesh_row(job, [str(p.GetPath()) for p in collider_prims]) for job in jobs],
        "per_frame": frame_rows,
        "summary": {
            "frames": len(grid),
            "device": device,
            "total_s": time.perf_counter() - t_begin,
            "read_s": read_s,
            "solve_s": solve_s,
            "write_s": write_s,
            "output_bytes": output_path.stat().st_size,
            "preview_bytes": preview_path.stat().st_size,
            "max_displacement": worst["displacement"],
            "max_displacement_frame": worst["time"],
            "max_displacement_mesh": worst["mesh"],
            "frames_with_warnings": warning_frames,
            "warnings": warnings,
        },
    }
    if options.report is not None:
        write_file_atomically(Path(options.report), (json.dumps(report, indent=2) + "\n").encode())
    return report


def _stage_row(metrics: StageMetrics) -> dict:
    return {
        "upAxis": metrics.up_axis,
        "metersPerUnit": metrics.meters_per_unit,
        "timeCodesPerSecond": metrics.time_codes_per_second,
        "startTimeCode": metrics.start,
        "endTimeCode": metrics.end,
    }


def _mesh_row(job: SkinJob, colliders: list[str]) -> dict:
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


# ------------------------------------------------------------------------------------------------
# inspect


def inspect(input_path, meshes=(), colliders=(), frames: str | None = None) -> dict:
    """What ``deform`` would do, without solving: metrics, frame grid, skins (input kind, point
    counts, rest pose, painted maps, settings found) and colliders.  Raises InputError like
    ``deform`` does."""
    stage = open_stage(input_path)
    metrics = read_stage_metrics(stage)
    skin_prims = select_skin_prims(stage, meshes)
    collider_prims = select_collider_prims(stage, colliders)
    skins = load_skins(stage, skin_prims, "cpu", reference_time=metrics.start)
    start, end, range_warnings = _frame_range(metrics, skins)
    grid = make_frame_grid(frames, start, end)
    skin_rows = []
    for skin in skins:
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
    collider_rows = [{
        "path": str(p.GetPath()),
        "type": p.GetTypeName(),
        "animated": bool(UsdGeom.Xformable(p).TransformMightBeTimeVarying()
                         or (p.IsA(UsdGeom.Mesh) and UsdGeom.Mesh(p).GetPointsAttr().ValueMightBeTimeVarying())),
    } for p in collider_prims]
    return {
        "input": str(Path(input_path).resolve()),
        "stage": _stage_row(metrics),
        "frames": {"spec": grid.spec, "first": float(grid.times[0]), "last": float(grid.times[-1]),
                   "count": len(grid), "stride": grid.stride},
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
        lines.append(f"  {c['path']}: {c['type']}{', animated' if c['animated'] else ', static'}")
    lines.extend(f"warning: {w}" for w in info["warnings"])
    return "\n".join(lines)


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
    ] + [f"warning: {w}" for w in s["warnings"]] + (
        [f"frames with warnings: {', '.join(f'{t:g}' for t in s['frames_with_warnings'])}"]
        if s["frames_with_warnings"] else [])


__all__ = ["DeformOptions", "Progress", "SkinJob", "deform", "format_inspect", "inspect", "load_config_file",
           "report_summary_lines", "resolve_device", "skin_config"]
