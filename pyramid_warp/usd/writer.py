"""Writing: a usdc layer holding only ``over`` specs for the deformed meshes (points in each mesh's
local space, extent, recomputed velocities, stale normals blocked, ``skel:skeleton`` blocked on
skinned inputs) and the stage metadata it needs (never the input's own subLayers), and a small
preview stage ``[delta, input]``.  Both go to temporary siblings that the run's OutputPlan renames
into place, so a failed run leaves nothing behind."""

from __future__ import annotations

import dataclasses
import errno
import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from pxr import Sdf, Tf, Usd, UsdGeom, UsdSkel, UsdUtils, Vt

from ..errors import InputError
from .clips import author_clip_sets
from .composition import delta_spec_path, spec_path_of_ancestor
from .provenance import stamp_layer
from .stage import StageMetrics
from .vt import new_vec3f_array, vec3f_array

if TYPE_CHECKING:  # the writer process imports this module without Warp
    from .reader import SkinSource

#: Authored attributes that no longer match deformed points; blocked with the input's own type.
STALE_ATTRIBUTES = ("normals", "primvars:normals", "accelerations")
#: Without ``save_every``, the layer is saved once this much sample data is held since the last
#: save: what bounds memory.  Each save of a crate file also rewrites every attribute's table of
#: sample times (16 bytes a sample so far), so saving by bytes rather than by frames keeps that
#: growth a small share of the file on long shots of small meshes.
SAVE_BYTES = 64 << 20
#: At the end, a layer whose saves left more than this share of its file in superseded tables is
#: written afresh (USD's export holds the whole layer in memory, so only up to COMPACT_BYTES of
#: samples); otherwise the saved file itself becomes the output.
COMPACT_WASTE = 0.05
COMPACT_BYTES = 256 << 20


@dataclass
class MeshOutput:
    """What the delta layer overrides on one mesh, and where (``spec_path``: the composed path with
    the variant selections its opinions live in, see :func:`delta_spec_path`)."""

    path: Sdf.Path
    skinned: bool
    spec_path: Sdf.Path | None = None
    stale_attributes: tuple[tuple[str, Sdf.ValueTypeName], ...] = ()  # (name, the input's type), blocked
    stale_extents_hints: tuple[Sdf.Path, ...] = ()  # spec paths of ancestors whose extentsHint is blocked
    velocities: bool = True  # author velocities (SolverConfig.write_velocities)

    def __post_init__(self) -> None:
        if self.spec_path is None:
            self.spec_path = self.path

    @classmethod
    def for_skin(cls, skin: SkinSource) -> "MeshOutput":
        stale = []
        for name in STALE_ATTRIBUTES:
            attr = skin.prim.GetAttribute(name)
            if attr and attr.HasAuthoredValue():
                stale.append((name, attr.GetTypeName()))
        spec_path = delta_spec_path(skin.prim)
        # A model's extentsHint bounds its geometry as the input has it; deformed points may leave it.
        hints = []
        ancestor = skin.prim.GetParent()
        while ancestor and not ancestor.IsPseudoRoot():
            hint = UsdGeom.ModelAPI(ancestor).GetExtentsHintAttr()
            if hint and hint.HasAuthoredValue():
                hints.append(spec_path_of_ancestor(spec_path, ancestor.GetPath()))
            ancestor = ancestor.GetParent()
        return cls(path=skin.path, skinned=skin.skinned, spec_path=spec_path, stale_attributes=tuple(stale),
                   stale_extents_hints=tuple(hints))

    def without_velocities(self, skin: SkinSource) -> "MeshOutput":
        """This mesh authoring no velocities; the input's own, where authored, are blocked (they
        describe the undeformed motion, and motion blur would read them)."""
        stale = self.stale_attributes
        attr = skin.prim.GetAttribute(UsdGeom.Tokens.velocities)
        if attr and attr.HasAuthoredValue():
            stale = (*stale, (UsdGeom.Tokens.velocities, attr.GetTypeName()))
        return dataclasses.replace(self, velocities=False, stale_attributes=stale)

    def to_plain(self) -> dict:
        """This description in strings and bools (what another process is sent; USD's path and type
        objects do not pickle)."""
        return {"path": str(self.path), "skinned": self.skinned, "spec_path": str(self.spec_path),
                "stale_attributes": [(name, str(type_name)) for name, type_name in self.stale_attributes],
                "stale_extents_hints": [str(path) for path in self.stale_extents_hints], "velocities": self.velocities}

    @classmethod
    def from_plain(cls, plain: dict) -> "MeshOutput":
        """The inverse of :meth:`to_plain`."""
        return cls(path=Sdf.Path(plain["path"]), skinned=plain["skinned"], spec_path=Sdf.Path(plain["spec_path"]),
                   stale_attributes=tuple((name, Sdf.ValueTypeNames.Find(type_name))
                                          for name, type_name in plain["stale_attributes"]),
                   stale_extents_hints=tuple(Sdf.Path(path) for path in plain["stale_extents_hints"]),
                   velocities=plain["velocities"])


def check_overrides_win(input_identifier: str, meshes: list[MeshOutput], t: float) -> None:
    """Refuse a stage on which the delta layer's points would not show: composed as the preview
    composes it (the delta over the input), an input opinion stronger than the delta's over (a local
    opinion above the variant that defines the mesh, say) would silently win.  Run before the first
    frame, on a stand-in for the delta holding only its points overs; raises InputError naming the
    prim and where the stronger opinion is."""
    delta = Sdf.Layer.CreateAnonymous("delta_probe.usda")
    for mesh in meshes:
        points = Sdf.AttributeSpec(Sdf.CreatePrimInLayer(delta, mesh.spec_path), "points",
                                   Sdf.ValueTypeNames.Point3fArray)
        delta.SetTimeSample(points.path, t, Vt.Vec3fArray())
    probe = Sdf.Layer.CreateAnonymous("override_probe.usda")
    probe.subLayerPaths.append(delta.identifier)
    probe.subLayerPaths.append(input_identifier)
    # Masked to the deformed meshes: cheap on a big shot.
    stage = Usd.Stage.OpenMasked(probe, Usd.StagePopulationMask([mesh.path for mesh in meshes]))
    for mesh in meshes:
        attr = stage.GetPrimAtPath(mesh.path).GetAttribute("points")
        stack = attr.GetPropertyStack(Usd.TimeCode(t)) if attr else []
        valued = [spec for spec in stack if spec.HasDefaultValue() or spec.layer.GetNumTimeSamplesForPath(spec.path)]
        if valued and valued[0].layer == delta:
            continue
        stronger = valued[0] if valued else None
        where = f" in {stronger.layer.identifier} at {stronger.path}" if stronger else ""
        raise InputError(
            f"prim {mesh.path}: the input has an opinion on points{where} that is stronger than the delta "
            f"layer's over at {mesh.spec_path}, so the deformation would not show; move that opinion into "
            "the variant or reference that defines the mesh"
        )


class DeltaLayerWriter:
    """Writes the deformed points of every frame into a new usdc layer of ``over`` specs.

    Per frame and mesh: points (mesh-local, float32), extent, and (unless the mesh's
    ``MeshOutput.velocities`` is off) velocities in units per second (central differences over the
    written times; each frame's velocity is written once the next frame is known).  The layer is
    saved every ``save_every`` frames (by default, every :data:`SAVE_BYTES` of samples) so that
    memory stays bounded, to ``partial_path`` (by default a working file the run's
    :class:`~pyramid_warp.app.outputs.OutputPlan` reserves beside the output).  :meth:`finish` puts
    the layer into the plan's temporary sibling of the output: the saved file itself (moved, or with
    ``keep_partial`` linked, so that a kept dynamics state still reads it), or, where frequent saves
    left it much larger than one save would, written afresh (see :data:`COMPACT_WASTE`); the preview
    stage beside it, and the plan renames both into place.
    ``input_layer`` is the layer whose metadata the delta copies: the input's root layer, or a layer
    holding a copy of its metadata.  ``provenance`` (``usd.provenance.provenance_record``) says what
    wrote the layer, in its ``customLayerData`` (as ``provenance_role``: "delta", or "clip" for a
    layer of samples that a delta's value clips read) and the preview's.  Whether the overs will
    show is :func:`check_overrides_win`'s to say, before the first frame.
    """

    def __init__(self, output_path, input_path, input_layer: Sdf.Layer, metrics: StageMetrics,
                 meshes: list[MeshOutput], plan, preview_path=None, save_every: int | None = None,
                 provenance: dict | None = None, partial_path=None, keep_partial: bool = False,
                 provenance_role: str = "delta"):
        # Absolute but not resolved: through a symlinked folder, USD anchors the preview's sublayer
        # paths at the folder as given, so the relative paths are computed from it too.
        self.output_path = Path(os.path.abspath(output_path))
        self.input_path = Path(os.path.abspath(input_path))
        self.preview_path = None if preview_path is None else Path(os.path.abspath(preview_path))
        self._plan = plan
        self._metrics = metrics
        self._save_every = None if save_every is None else max(1, int(save_every))
        self._keep_partial = keep_partial
        self._unsaved_bytes = 0  # sample data authored since the last save
        self._data_bytes = 0  # sample data authored in all
        self._saved_bytes = 0  # ... as of the last save
        self.partial_path = Path(partial_path) if partial_path is not None else plan.scratch(self.output_path)
        # Layer.New, not CreateNew: the file is reserved already (O_EXCL), or is a kept state's.
        self._layer = Sdf.Layer.New(Sdf.FileFormat.FindByExtension(self.output_path.suffix[1:]), str(self.partial_path))
        if self._layer is None:
            raise OSError(f"cannot create {self.partial_path}")
        self._copy_metadata(input_layer, self._layer, default_prim=meshes[0].path)
        self._provenance = provenance
        if provenance is not None:
            stamp_layer(self._layer, provenance, provenance_role)
        self._attrs = {}
        # Per mesh, the last frames as (time, points, authored here), for the velocities.
        self._history: dict[Sdf.Path, list[tuple[float, np.ndarray, bool]]] = {}
        self._last_time: dict[Sdf.Path, float] = {}
        for mesh in meshes:
            self._attrs[mesh.path] = self._author_mesh(mesh)
            self._history[mesh.path] = []
        self._meshes = list(meshes)
        self._frames_since_save = 0
        self.times: list[float] = []

    def _copy_metadata(self, source: Sdf.Layer, target: Sdf.Layer, default_prim: Sdf.Path) -> None:
        # Not the input's sublayers (CopyLayerMetadata copies them unless told): the preview would list
        # them above the delta, and the input's opinions would hide the deformation.
        UsdUtils.CopyLayerMetadata(source, target, skipSublayers=True)
        # Author the effective values even where the input relied on fallbacks, so the output's
        # root layer is complete (validators flag missing metrics).
        target.pseudoRoot.SetInfo("upAxis", self._metrics.up_axis)
        target.pseudoRoot.SetInfo("metersPerUnit", self._metrics.meters_per_unit)
        target.timeCodesPerSecond = self._metrics.time_codes_per_second
        if not target.defaultPrim:
            target.defaultPrim = default_prim.GetPrefixes()[0].name

    def _author_mesh(self, mesh: MeshOutput) -> dict[str, Sdf.AttributeSpec]:
        spec = Sdf.CreatePrimInLayer(self._layer, mesh.spec_path)
        attrs = {
            "points": Sdf.AttributeSpec(spec, "points", Sdf.ValueTypeNames.Point3fArray),
            "extent": Sdf.AttributeSpec(spec, "extent", Sdf.ValueTypeNames.Float3Array),
        }
        if mesh.velocities:
            attrs["velocities"] = Sdf.AttributeSpec(spec, "velocities", Sdf.ValueTypeNames.Vector3fArray)
        for name, type_name in mesh.stale_attributes:
            Sdf.AttributeSpec(spec, name, type_name).default = Sdf.ValueBlock()
        for path in mesh.stale_extents_hints:
            model = Sdf.CreatePrimInLayer(self._layer, path)
            if UsdGeom.Tokens.extentsHint not in model.attributes:
                hint = Sdf.AttributeSpec(model, UsdGeom.Tokens.extentsHint, Sdf.ValueTypeNames.Float3Array)
                hint.default = Sdf.ValueBlock()
        if mesh.skinned:
            # An explicit empty target list also overrides a binding inherited from an ancestor.
            relationship = Sdf.RelationshipSpec(spec, UsdSkel.Tokens.skelSkeleton, custom=False)
            relationship.targetPathList.ClearEditsAndMakeExplicit()
        return attrs

    def write(self, path: Sdf.Path, t: float, local_points: np.ndarray, extent: np.ndarray | None = None,
              author: bool = True) -> None:
        """Author ``local_points`` (N,3, mesh-local) for mesh ``path`` at time ``t`` with their
        ``extent`` ((2, 3) min and max corners, computed here when not given); times must increase
        per mesh.  ``author`` False: a neighbouring frame another layer holds, used only for the
        velocities of the frames beside it (a clip layer's borders, app/writer_pool.py)."""
        last = self._last_time.get(path)
        if last is not None and t <= last:
            raise ValueError(f"{path}: time {t} written after {last}")
        self._last_time[path] = t
        if not author:
            if "velocities" in self._attrs[path]:
                self._add_to_history(path, (t, np.array(local_points, dtype=np.float32), False))
            return
        attrs = self._attrs[path]
        vt_points = vec3f_array(local_points)
        # The velocity history reads the authored copy (never written again), not the caller's
        # reused buffer.
        points = np.asarray(vt_points)
        self._layer.SetTimeSample(attrs["points"].path, t, vt_points)
        vt_extent = (UsdGeom.PointBased.ComputeExtent(vt_points) if extent is None
                     else Vt.Vec3fArray.FromNumpy(np.asarray(extent, dtype=np.float32)))
        self._layer.SetTimeSample(attrs["extent"].path, t, vt_extent)
        velocities = "velocities" in attrs
        written = (2 if velocities else 1) * points.nbytes + 24  # points, velocities (a frame later), extent
        self._unsaved_bytes += written
        self._data_bytes += written
        if velocities:
            self._add_to_history(path, (t, points, True))

    def _add_to_history(self, path, entry) -> None:
        """Keep the last frames of ``path`` and author the velocity of the one before ``entry``
        (central differences: it needs the frames on both sides)."""
        history = self._history[path]
        history.append(entry)
        if len(history) >= 2 and history[-2][2]:
            self._write_velocity(path, history[-2], history[-3] if len(history) >= 3 else history[-2], history[-1])
        if len(history) > 2:
            history.pop(0)

    def begin_run(self) -> None:
        """Start a run of frames that does not continue the frames written so far (the next block
        of a clip layer, app/writer_pool.py): the last frame written gets its velocity from the
        frames before it, and no velocity differences across the gap."""
        self._finish_velocities()

    def _finish_velocities(self) -> None:
        for path, history in self._history.items():
            if "velocities" in self._attrs[path] and history and history[-1][2]:
                if len(history) == 1:  # a single frame does not move
                    self._layer.SetTimeSample(self._attrs[path]["velocities"].path, history[0][0],
                                              Vt.Vec3fArray.FromNumpy(np.zeros_like(history[0][1])))
                else:
                    self._write_velocity(path, history[-1], history[-2], history[-1])
            history.clear()

    def end_frame(self, t: float, author: bool = True) -> None:
        """Call after every mesh of frame ``t`` is written (``author``: as they were); saves
        periodically."""
        if not author:
            return
        self.times.append(float(t))
        self._frames_since_save += 1
        due = (self._unsaved_bytes >= SAVE_BYTES if self._save_every is None
               else self._frames_since_save >= self._save_every)
        if due:
            self.save()

    def save(self) -> None:
        """Save the frames written so far to ``partial_path`` (where a kept dynamics state reads
        them back, and what bounds memory)."""
        write_layer(self._layer.Save, self.partial_path)
        self._frames_since_save = self._unsaved_bytes = 0
        self._saved_bytes = self._data_bytes

    def _write_velocity(self, path, current, before, after) -> None:
        dt = after[0] - before[0]
        # float32 throughout (what is authored): the difference of two nearby float32 points is
        # exact.  Computed straight into the new array's storage: this runs for every frame.
        array, storage = new_vec3f_array(len(after[1]))
        velocity = np.subtract(after[1], before[1], out=storage)
        velocity *= np.float32(self._metrics.time_codes_per_second / dt)
        if storage is None:
            array = vec3f_array(velocity)
        self._layer.SetTimeSample(self._attrs[path]["velocities"].path, current[0], array)

    def author_clips(self, clips: dict, times: list[float]) -> None:
        """Make this layer, which holds no samples itself, read them from value clips: ``clips``
        (:func:`~pyramid_warp.usd.clips.clip_set`) on every root prim, and the frame range of
        ``times`` (app/writer_pool.py)."""
        author_clip_sets(self._layer, clips)
        self.times = [float(t) for t in times]

    def finish(self) -> None:
        """Finish velocities and metadata and write the layer, and the preview stage when one is
        planned, to their temporary siblings; the run's OutputPlan renames them."""
        self._finish_velocities()
        if self.times:
            self._layer.startTimeCode, self._layer.endTimeCode = self.times[0], self.times[-1]
        output = self._plan.temporary(self.output_path)
        if self._superseded_share() > COMPACT_WASTE and self._data_bytes <= COMPACT_BYTES:
            write_layer(lambda: self._layer.Export(str(output)), output)
        else:
            self.save()
            place_file(self.partial_path, output, keep=self._keep_partial)
        if self.preview_path is not None:
            preview = self._build_preview()
            preview_temp = self._plan.temporary(self.preview_path)
            write_layer(lambda: preview.Export(str(preview_temp)), preview_temp)
        self._layer = None

    def _superseded_share(self) -> float:
        """The share of the partial file that its saves' superseded tables take (0 before a save)."""
        if not self._saved_bytes:
            return 0.0
        size = os.stat(self.partial_path).st_size
        return max(0.0, size - self._saved_bytes) / size

    def _build_preview(self) -> Sdf.Layer:
        """``[delta, input]``, both relative to the preview's own folder."""
        preview = Sdf.Layer.CreateAnonymous("preview.usda")
        UsdUtils.CopyLayerMetadata(self._layer, preview, skipSublayers=True)
        if self._provenance is not None:
            stamp_layer(preview, self._provenance, "preview")
        folder = self.preview_path.parent
        preview.subLayerPaths.append(_relative_asset_path(self.output_path, folder))
        preview.subLayerPaths.append(_relative_asset_path(self.input_path, folder))
        return preview

    def abort(self) -> None:
        """Drop the layer (the run's OutputPlan removes the temporary files)."""
        self._layer = None

    def __enter__(self) -> "DeltaLayerWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()


def estimated_delta_bytes(num_points: list[int], frames: int, velocities: list[bool] | None = None) -> int:
    """About the size of the delta layer of ``frames`` frames of meshes of ``num_points`` points
    (a little under it): float32 points and (per mesh, where ``velocities`` says so; every mesh when
    not given) velocities, extent, sample-time tables.  Less where the animation repeats itself (a
    held pose, a steady motion's velocities): a crate file stores a repeated array once."""
    velocities = [True] * len(num_points) if velocities is None else velocities
    per_frame = sum((2 if moving else 1) * 12 * count + 24 + (3 if moving else 2) * 16
                    for count, moving in zip(num_points, velocities))
    return frames * per_frame + 2048


def write_layer(write, path) -> None:
    """Run ``write`` (a layer's Save or Export to ``path``), turning USD's failure into one OSError
    naming ``path``: ENOSPC for a full disk (USD reports each failed chunk, and may read the
    truncated file back, as a pile of errors), else the first error USD gave."""
    try:
        written = write()
    except Tf.ErrorException as exc:
        text = str(exc)
        if "No space left on device" in text:
            raise OSError(errno.ENOSPC, "No space left on device", str(path)) from None
        messages = re.findall(r"Error in .*? : '(.*)'", text)
        raise OSError(errno.EIO, messages[0] if messages else text.strip(), str(path)) from None
    if not written:
        raise OSError(errno.EIO, "USD could not write the layer", str(path))


def place_file(source: Path, target: Path, keep: bool) -> None:
    """Put ``source``'s content at ``target`` (replacing it): renamed, or (``keep``) hard-linked, or
    copied where the filesystem has no hard links, so that ``source`` stays."""
    if not keep:
        os.replace(source, target)
        return
    head, partial, tail = target.name.rpartition(".partial")
    link = target.with_name(f"{head}-link{partial}{tail}")  # still named as a partial file of this run
    try:
        os.link(source, link)
    except OSError:
        shutil.copyfile(source, link)
    os.replace(link, target)


def preview_path_for(output_path: Path) -> Path:
    """``shot_deform.usdc`` -> ``shot_deform.preview.usda`` beside it."""
    return output_path.with_name(output_path.stem + ".preview.usda")


def _relative_asset_path(target: Path, folder: Path) -> str:
    try:
        return Path(os.path.relpath(target, folder)).as_posix()
    except ValueError:  # another drive on Windows
        return target.as_posix()
