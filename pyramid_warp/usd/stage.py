"""Opening a stage, its metrics and frame grid, and selecting which meshes deform and which prims
collide."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pxr import Sdf, Tf, Usd, UsdGeom, UsdSkel, UsdUtils

from ..errors import InputError
from .composition import (
    editability_problem,
    meshes_inside_instances,
    prims_inside_instances,
    prototype_problem,
)
from .schema import COLLIDER_ROLE, ROLE_ATTR, SKIN_ROLE

# Times closer than this (in time codes) are the same frame: exporters write 1.0000000521 for 1.
TIME_EPSILON = 1e-6
# An authored sample this close to a grid time (or to another sample) is that time, not a sub-frame:
# exporters accumulate drift (SoC-ElephantWithMonochord's frame 3021 is sampled at 3021.000158).
SAMPLE_TOLERANCE = 1e-3


def open_stage(path: str | os.PathLike) -> Usd.Stage:
    """Open ``path`` read-only in spirit: nothing here ever edits or saves its layers."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"input file not found: {path}")
    try:
        stage = Usd.Stage.Open(str(path))
    except Tf.ErrorException as exc:
        raise InputError(f"cannot open {path} as a USD stage: {tf_message(exc)}") from None
    if stage is None:
        raise InputError(f"cannot open {path} as a USD stage")
    return stage


@dataclass(frozen=True)
class StageMetrics:
    """Stage-level metadata, as the input's root layer supplies it (USD falls back otherwise)."""

    up_axis: str
    meters_per_unit: float
    time_codes_per_second: float
    start: float
    end: float
    has_authored_range: bool
    warnings: tuple[str, ...] = ()


def read_stage_metrics(stage: Usd.Stage) -> StageMetrics:
    warnings = []
    if not UsdGeom.StageHasAuthoredMetersPerUnit(stage):
        warnings.append("the input does not author metersPerUnit (USD falls back to 0.01)")
    if not stage.GetRootLayer().pseudoRoot.HasInfo("upAxis"):
        warnings.append("the input does not author upAxis (USD falls back to Y)")
    return StageMetrics(
        up_axis=str(UsdGeom.GetStageUpAxis(stage)),
        meters_per_unit=float(UsdGeom.GetStageMetersPerUnit(stage)),
        time_codes_per_second=float(stage.GetTimeCodesPerSecond()),
        start=snap_time(stage.GetStartTimeCode()),
        end=snap_time(stage.GetEndTimeCode()),
        has_authored_range=bool(stage.HasAuthoredTimeCodeRange()),
        warnings=tuple(warnings),
    )


def snap_time(t: float) -> float:
    """Round float noise away: times within TIME_EPSILON of a multiple of 1e-6 frames snap to it."""
    return float(round(float(t) * 1e6) / 1e6)


@dataclass(frozen=True)
class FrameGrid:
    """The times to solve, increasing, plus the spacing that sets the dynamics time step."""

    times: np.ndarray
    stride: float
    spec: str

    def __len__(self) -> int:
        return len(self.times)


def make_frame_grid(spec: str | None, start: float, end: float) -> FrameGrid:
    """Expand a USD FrameSpec (``1001:1100``, ``1:48x0.5``, ``12``; inclusive) over [start, end].

    Without ``spec`` the grid is every frame from ``start`` to ``end``.  Raises InputError for a
    spec USD cannot parse, a backward stride, or times outside the stage's range."""
    if spec is not None and str(spec).strip() == "":
        raise InputError("--frames '': empty; give a frame spec (1001:1100, 1:48x0.5, 12) or leave --frames out "
                         "for the stage's whole range")
    if spec is None:
        spec = f"{format_time(start)}:{format_time(end)}"
    spec = str(spec).strip()
    try:
        time_range = UsdUtils.TimeCodeRange.CreateFromFrameSpec(spec)
    except Tf.ErrorException:
        time_range = None
    if time_range is None or not time_range.IsValid():
        raise InputError(f"--frames {spec!r}: not a frame spec (examples: 1001:1100, 1:48x0.5, 12)")
    if time_range.stride <= 0.0:
        raise InputError(f"--frames {spec!r}: the stride must be positive (frames are solved forward in time)")
    times = np.array(sorted({snap_time(tc.GetValue()) for tc in time_range}), dtype=np.float64)
    if len(times) == 0:
        raise InputError(f"--frames {spec!r}: selects no frame")
    if times[0] < start - TIME_EPSILON or times[-1] > end + TIME_EPSILON:
        raise InputError(
            f"--frames {spec!r} ({format_time(times[0])} to {format_time(times[-1])}) is outside the stage's "
            f"frame range {format_time(start)} to {format_time(end)}"
        )
    return FrameGrid(times=times, stride=float(time_range.stride), spec=spec)


def stage_frames(start: float, end: float) -> np.ndarray:
    """The stage's whole frames from start to end (and start/end themselves when fractional)."""
    frames = set(float(f) for f in range(math.ceil(start - TIME_EPSILON), math.floor(end + TIME_EPSILON) + 1))
    frames.update((snap_time(start), snap_time(end)))
    return np.array(sorted(frames), dtype=np.float64)


def output_times(grid: FrameGrid, start: float, end: float, input_samples=(),
                 solve_input_samples: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """All times the delta layer writes, increasing, and a mask of those that are solved.

    Solved: the grid, plus (``solve_input_samples``) the input's authored sample times inside the
    grid's span (sub-frame samples for motion blur).  The strongest layer with any time sample for an
    attribute supplies all of them (usd.md §2.1), so everywhere else the input's own points are
    written: at the stage's whole frames and at the input's sample times outside the solved span
    (those outside the stage range too), so that nothing the input shows there is hidden."""
    samples = np.asarray(input_samples, np.float64)
    first, last = grid.times[0] - SAMPLE_TOLERANCE, grid.times[-1] + SAMPLE_TOLERANCE
    inside = (samples >= first) & (samples <= last)
    solved = _merge(grid.times, samples[inside]) if solve_input_samples else grid.times
    frames = stage_frames(start, end)
    kept = _merge(frames[(frames < first) | (frames > last)], samples[~inside])
    times = np.concatenate([kept, solved])
    mask = np.concatenate([np.zeros(len(kept), bool), np.ones(len(solved), bool)])
    order = np.argsort(times, kind="stable")
    return times[order], mask[order]


def _merge(times: np.ndarray, samples: np.ndarray) -> np.ndarray:
    """``times`` plus those ``samples`` farther than SAMPLE_TOLERANCE from every time already kept
    (``times`` win: a drifting sample of a whole frame is that frame), increasing."""
    kept = sorted(float(t) for t in times)
    for sample in np.sort(np.asarray(samples, np.float64)):
        index = np.searchsorted(kept, sample)
        neighbours = kept[max(index - 1, 0):index + 1]
        if all(abs(sample - t) > SAMPLE_TOLERANCE for t in neighbours):
            kept.insert(int(index), float(sample))
    return np.array(kept, dtype=np.float64)


def format_time(t: float) -> str:
    return f"{t:g}"


def mesh_paths(stage: Usd.Stage) -> list[str]:
    """Every Mesh prim of the stage (the candidates listed when nothing is selected)."""
    return [str(p.GetPath()) for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)]


def _has_role(prim: Usd.Prim, role: str) -> bool:
    attr = prim.GetAttribute(ROLE_ATTR)
    return bool(attr and attr.HasValue() and str(attr.Get()) == role)


def prims_with_role(stage: Usd.Stage, role: str) -> list[Usd.Prim]:
    return [prim for prim in stage.Traverse() if _has_role(prim, role)]


@dataclass(frozen=True)
class SkinSelection:
    """The meshes ``deform`` takes and why: ``how`` is ``"--mesh"``, ``"pyramid:role"`` or
    ``"automatic"`` (no flag and no role: the stage's deforming meshes), ``kinds`` maps each
    automatically chosen prim path to what makes it deform."""

    prims: tuple[Usd.Prim, ...]
    how: str
    kinds: dict
    #: Copies inside instances that the same choice would have taken (no layer can override them).
    left_in_instances: tuple[str, ...] = ()

    def instances_note(self) -> str | None:
        """What was left inside instances and why, in one line (None when nothing was)."""
        if not self.left_in_instances:
            return None
        count = len(self.left_in_instances)
        listed = ", ".join(self.left_in_instances[:3]) + (", ..." if count > 3 else "")
        return (f"left alone {count} mesh prim{'s' if count > 1 else ''} inside instances ({listed}): a layer cannot "
                "override an instance's prims; make an instance editable (instanceable = false) to deform its copy")

    def describe(self) -> str:
        """One line saying which meshes were taken, for the screen and the report."""
        if self.how != "automatic":
            return f"deforming {', '.join(str(p.GetPath()) for p in self.prims)} (selected by {self.how})"
        listed = ", ".join(f"{p.GetPath()} ({self.kinds[str(p.GetPath())]})" for p in self.prims)
        return f"deforming {listed}: chosen automatically (no --mesh and no {ROLE_ATTR} = \"{SKIN_ROLE}\" in the stage)"


def select_skins(stage: Usd.Stage, paths=()) -> SkinSelection:
    """The meshes to deform: ``paths`` (``--mesh``), else prims with ``pyramid:role = "skin"``, else
    every deforming mesh of the stage (UsdSkel-bound, or with time-sampled points) that carries no
    other role.  A mesh that only moves rigidly (animated transform) is never taken automatically.

    Meshes inside instances (instance proxies, prototypes) are refused: no layer can override them.
    Those that the role or the automatic choice would take are named in ``left_in_instances``."""
    kinds = {}
    left = []
    if paths:
        prims, how = [_prim_at(stage, p, "--mesh") for p in paths], "--mesh"
    else:
        prims, how = prims_with_role(stage, SKIN_ROLE), ROLE_ATTR
        left = [p for p in prims_inside_instances(stage, lambda p: _has_role(p, SKIN_ROLE))]
        if not prims:
            found = deforming_meshes(stage, instance_proxies=True)
            kinds = {str(p.GetPath()): kind for p, kind in found if not _has_any_role(p) and not p.IsInstanceProxy()}
            left = [p for p, _ in found if p.IsInstanceProxy() and not _has_any_role(p)]
            prims, how = [stage.GetPrimAtPath(path) for path in kinds], "automatic"
    for prim in prims:
        if not prim.IsA(UsdGeom.Mesh):
            raise InputError(f"prim {prim.GetPath()} is a {prim.GetTypeName() or 'typeless prim'}, not a Mesh; only meshes deform")
        problem = editability_problem(prim)
        if problem:
            raise InputError(problem)
    if not prims:
        raise InputError(_nothing_selected(stage))
    _reject_duplicates(prims, "--mesh")
    return SkinSelection(prims=tuple(prims), how=how, kinds=kinds,
                         left_in_instances=tuple(str(p.GetPath()) for p in left))


def select_skin_prims(stage: Usd.Stage, paths=()) -> list[Usd.Prim]:
    """The prims of :func:`select_skins`."""
    return list(select_skins(stage, paths).prims)


@dataclass
class SkelBinding:
    """A skinned mesh's UsdSkel queries: its skeleton's and its own skinning query."""

    skeleton_query: UsdSkel.SkeletonQuery
    skinning_query: UsdSkel.SkinningQuery


def find_skel_bindings(stage: Usd.Stage, instance_proxies: bool = False) -> dict[Sdf.Path, SkelBinding]:
    """Skinned prim path -> its skeleton and skinning queries, for every SkelRoot of the stage:
    the meshes UsdSkel deforms, by joint influences, blend shapes or both.  With
    ``instance_proxies``, those inside instances too (to list them: no layer can override them)."""
    predicate = Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate) if instance_proxies else Usd.PrimDefaultPredicate
    cache = UsdSkel.Cache()
    bindings = {}
    for prim in stage.Traverse(predicate):
        if not prim.IsA(UsdSkel.Root):
            continue
        root = UsdSkel.Root(prim)
        cache.Populate(root, predicate)
        for binding in cache.ComputeSkelBindings(root, predicate):
            skel_query = cache.GetSkelQuery(binding.GetSkeleton())
            for target in binding.GetSkinningTargets():
                if target.HasJointInfluences() or target.HasBlendShapes():
                    bindings[target.GetPrim().GetPath()] = SkelBinding(skel_query, target)
    return bindings


def deforming_meshes(stage: Usd.Stage, instance_proxies: bool = False) -> list[tuple[Usd.Prim, str]]:
    """Every mesh whose shape changes over time, with why: ``"UsdSkel-bound"`` or ``"animated
    points"``; with ``instance_proxies``, those inside instances too."""
    skinned = find_skel_bindings(stage, instance_proxies)
    found = []
    for prim in stage.Traverse(Usd.TraverseInstanceProxies() if instance_proxies else Usd.PrimDefaultPredicate):
        if not prim.IsA(UsdGeom.Mesh) or (prim.IsInstanceProxy() and not instance_proxies):
            continue
        if prim.GetPath() in skinned:
            found.append((prim, "UsdSkel-bound"))
        elif UsdGeom.Mesh(prim).GetPointsAttr().ValueMightBeTimeVarying():
            found.append((prim, "animated points"))
    return found


def _has_any_role(prim: Usd.Prim) -> bool:
    attr = prim.GetAttribute(ROLE_ATTR)
    return bool(attr and attr.HasValue())


def _nothing_selected(stage: Usd.Stage) -> str:
    """The error for a stage where nothing is selected: its meshes, and those inside instances
    (the plain traversal does not enter instances)."""
    candidates = mesh_paths(stage)
    instanced = meshes_inside_instances(stage)
    roles = [str(p.GetPath()) for p in prims_inside_instances(stage, lambda p: _has_role(p, SKIN_ROLE))]
    lines = candidates + [f"{path} (inside an instance)" for path in instanced]
    listing = "\n  ".join(lines) if lines else "(the stage has no Mesh prim)"
    message = (f"no mesh selected: the stage has no UsdSkel-bound mesh and no mesh with animated points; pass "
               f"--mesh PRIM or author {ROLE_ATTR} = \"{SKIN_ROLE}\" on a mesh; meshes in the stage:\n  {listing}")
    if instanced:
        message += ("\nmeshes inside instances cannot be overridden: make their instance editable "
                    "(instanceable = false)")
    if roles:
        message += f"; {ROLE_ATTR} = \"{SKIN_ROLE}\" is authored inside instances on {', '.join(roles)}"
    return message


def select_collider_prims(stage: Usd.Stage, paths=()) -> list[Usd.Prim]:
    """The colliders: ``paths`` (``--collider``), else prims with ``pyramid:role = "collider"``.
    Their type is checked by the collision pipeline (Mesh, Sphere and Capsule are supported).
    A collider is only read, so one inside an instance is fine; a prototype path is not (it has
    no place in the scene)."""
    prims = [_prim_at(stage, p, "--collider") for p in paths] if paths else prims_with_role(stage, COLLIDER_ROLE)
    for prim in prims:
        if prim.IsInPrototype() or prim.IsPrototype():
            raise InputError(f"--collider: {prototype_problem(prim)}, which has no place in the scene; "
                             "select the collider by its path in an instance")
    _reject_duplicates(prims, "--collider")
    return prims


def _prim_at(stage: Usd.Stage, path: str, flag: str) -> Usd.Prim:
    if not Sdf.Path.IsValidPathString(path) or not Sdf.Path(path).IsAbsolutePath():
        raise InputError(f"{flag} {path!r}: not an absolute prim path (like /Char/Body)")
    prim = stage.GetPrimAtPath(path)
    if not prim or not prim.IsValid():
        raise InputError(f"{flag} {path}: no prim at that path in the input stage")
    return prim


def _reject_duplicates(prims, flag: str) -> None:
    seen = set()
    for prim in prims:
        if prim.GetPath() in seen:
            raise InputError(f"{flag} {prim.GetPath()}: selected twice")
        seen.add(prim.GetPath())


#: pxr's closing words for an error whose cause it reported first (the parser's file:line:column).
_CONSEQUENCES = ("Failed to open layer", "Failed to open stage", "Cannot open layer")


def tf_message(exc: Exception) -> str:
    """The readable part of a USD (Tf) error: each reported error's text after pxr's source
    location, the cause first (a parser's ``shot.usda:6:49: Expected }``); the closing
    "Failed to open layer" is left out when a cause precedes it."""
    entries = [str(arg) for arg in getattr(exc, "args", ())] or [str(exc)]
    messages = []
    for entry in entries:
        for part in entry.split("\n\tError in ") if "\tError in " in entry else [entry]:
            text = part.strip()
            if text.startswith("Error in ") or " in file " in text.partition(" : ")[0]:
                text = text.partition(" : ")[2] or text
            text = text.strip().strip("'").strip()
            if text and text not in messages:
                messages.append(text)
    causes = [m for m in messages if not m.startswith(_CONSEQUENCES)]
    return "; ".join(causes or messages) or str(exc).strip()
