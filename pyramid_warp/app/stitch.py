"""``pyramid-warp stitch``: the chunk layers of one shot (``deform --chunk``, app/chunks.py) assembled
into one result with USD value clips.

The result layer holds the chunks' over specs without their samples (the blocked normals, the
emptied ``skel:skeleton``: what clips cannot carry) and, on each root prim, a clip set whose clips
are the chunk layers, one active over each chunk's frames, with a manifest layer beside it
(``<OUTPUT stem>.manifest.usda``).  Clip and manifest paths are relative to the output's folder, so
the folder (with the chunks, where they lie inside it) can move.  A preview stage ``[result, input]``
is written beside it, as ``deform`` does.

Chunks of different inputs, settings or shots, overlapping chunks and missing frames are refused
with an InputError naming the chunks; nothing is written then.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from pxr import Sdf

from ..errors import InputError
from ..settings import OUTPUT_SUFFIXES
from ..usd.clips import author_clip_sets, clip_manifest, clip_set, manifest_path_for
from ..usd.stage import TIME_EPSILON
from ..usd.writer import preview_path_for
from .chunks import CHUNK_DATA_KEY, read_chunk_metadata, time_sampled_paths
from .outputs import OutputPlan, input_files

#: The stitched result's customLayerData key: what was stitched (a JSON string).
STITCH_DATA_KEY = "pyramidWarpStitched"


@dataclass(frozen=True)
class Chunk:
    path: Path
    given: Path
    meta: dict

    @property
    def first(self) -> float:
        return self.meta["times"][0]

    @property
    def last(self) -> float:
        return self.meta["times"][-1]

    def describe(self) -> str:
        return f"chunk {self.given} (frames {self.first:g} to {self.last:g})"


def stitch(chunk_paths, output, preview=None, write_preview: bool = True, report=None) -> dict:
    """Stitch ``chunk_paths`` into ``output`` (and its manifest and preview); returns the report
    (also written to ``report`` when given).  Raises InputError, with nothing written, for chunks
    that do not make one whole shot."""
    if not chunk_paths:
        raise InputError("stitch: no chunk given")
    plan = OutputPlan()
    with plan:
        output_path = plan.add("-o", output, suffixes=OUTPUT_SUFFIXES)
        manifest_path = plan.add("the clip manifest", manifest_path_for(output_path),
                                 hint=" (named after -o; choose another -o)")
        preview_path = None
        if write_preview:
            preview_path = plan.add("--preview" if preview is not None else "the preview",
                                    preview if preview is not None else preview_path_for(output_path),
                                    suffixes=OUTPUT_SUFFIXES)
        report_path = None if report is None else plan.add("--report", report)
        chunks = order_chunks([_read_chunk(path) for path in chunk_paths])
        input_path = Path(chunks[0].meta["input"])
        read = {chunk.path: f"the chunk {chunk.given}" for chunk in chunks}
        if input_path.exists():
            read.update(input_files(input_path))
        plan.check_inputs(read)

        folder = output_path.parent
        result = _result_layer(chunks, output_path, manifest_path)
        manifest = _manifest_layer(chunks, result)
        _export(manifest, plan.temporary(manifest_path))
        _export(result, plan.temporary(output_path))
        if preview_path is not None:
            preview_layer = Sdf.Layer.CreateAnonymous("preview.usda")
            preview_layer.TransferContent(_metadata_only(result))
            preview_layer.subLayerPaths.append(_relative(output_path, preview_path.parent))
            preview_layer.subLayerPaths.append(_relative(input_path, preview_path.parent))
            _export(preview_layer, plan.temporary(preview_path))
        summary = {
            "tool": "pyramid-warp", "input": str(input_path), "output": str(output_path),
            "manifest": str(manifest_path), "preview": None if preview_path is None else str(preview_path),
            "key": chunks[0].meta["key"], "mode": _modes(chunks),
            "frames": [chunks[0].first, chunks[-1].last],
            "frame_count": sum(len(chunk.meta["times"]) for chunk in chunks),
            "chunks": [{"path": str(chunk.path), "clip": _relative(chunk.path, folder), "frames": [chunk.first, chunk.last],
                        "mode": chunk.meta["mode"], "overlap": chunk.meta.get("overlap", 0)} for chunk in chunks],
        }
        if report_path is not None:
            plan.write_bytes(report_path, (json.dumps(summary, indent=2) + "\n").encode())
        plan.commit()
    return summary


def _modes(chunks: list[Chunk]) -> str:
    """How the chunks were started: one mode, or (a shot re-solved in parts) their modes joined."""
    return "+".join(sorted({chunk.meta["mode"] for chunk in chunks}))


def _read_chunk(path) -> Chunk:
    given = Path(path)
    absolute = Path(os.path.abspath(given))
    if not absolute.is_file():
        raise InputError(f"chunk {given}: no such file")
    meta = read_chunk_metadata(absolute)
    if meta is None:
        raise InputError(f"chunk {given} is not a chunk layer (one written by deform --chunk)")
    return Chunk(absolute, given, meta)


def order_chunks(chunks: list[Chunk]) -> list[Chunk]:
    """The chunks in frame order, refused (InputError naming them) unless they are all of one input,
    settings and shot, and cover the shot's frames exactly once."""
    reference = chunks[0]
    for chunk in chunks[1:]:
        _check_same_shot(reference, chunk)
    ordered = sorted(chunks, key=lambda chunk: chunk.first)
    shot = reference.meta["shot_range"]
    if ordered[0].meta["previous"] is not None:
        raise InputError(f"frames {shot[0]:g} to {ordered[0].meta['previous']:g} of the shot are missing: the first "
                         f"chunk given is {ordered[0].describe()}")
    for before, after in zip(ordered, ordered[1:]):
        if after.first <= before.last + TIME_EPSILON:
            what = "is given twice" if after.path == before.path else f"and {after.describe()} overlap"
            raise InputError(f"{before.describe()} {what} (frames {after.first:g} to "
                             f"{min(before.last, after.last):g}); give each frame once")
        if before.meta["next"] is None or abs(before.meta["next"] - after.first) > TIME_EPSILON:
            raise InputError(f"frames {before.meta['next']:g} to {after.meta['previous']:g} are missing between "
                             f"{before.describe()} and {after.describe()}")
    if ordered[-1].meta["next"] is not None:
        raise InputError(f"frames {ordered[-1].meta['next']:g} to {shot[1]:g} of the shot are missing: the last "
                         f"chunk given is {ordered[-1].describe()}")
    return ordered


def _check_same_shot(reference: Chunk, chunk: Chunk) -> None:
    a, b = reference.meta, chunk.meta
    if a["input"] != b["input"]:
        raise InputError(f"{chunk.describe()} is of input {b['input']}, {reference.describe()} of {a['input']}; "
                         "stitch the chunks of one shot")
    if a["key"] == b["key"]:
        return
    why = _settings_difference(a["settings"], b["settings"])
    if why is None:
        why = (f"shot {b['shot']!r} against {a['shot']!r}" if a["shot"] != b["shot"]
               else "the input's files changed between them, or the colliders or rest frame differ")
    raise InputError(f"{chunk.describe()} and {reference.describe()} were made with different settings ({why}); "
                     "solve every chunk of a shot with the same settings")


def _settings_difference(a: dict, b: dict) -> str | None:
    for mesh in sorted(set(a) | set(b)):
        if mesh not in a or mesh not in b:
            return f"mesh {mesh} is deformed in one only"
        for name in sorted(set(a[mesh]) | set(b[mesh])):
            if a[mesh].get(name) != b[mesh].get(name):
                return f"{mesh} {name}: {b[mesh].get(name)!r} against {a[mesh].get(name)!r}"
    return None


def _result_layer(chunks: list[Chunk], output_path: Path, manifest_path: Path) -> Sdf.Layer:
    """The chunks' specs without samples, and a clip set on each root prim."""
    folder = output_path.parent
    result = Sdf.Layer.CreateAnonymous(output_path.name)
    result.TransferContent(Sdf.Layer.FindOrOpen(str(chunks[0].path)))
    for spec_path in time_sampled_paths(result):
        for t in result.ListTimeSamplesForPath(spec_path):
            result.EraseTimeSample(spec_path, t)
    result.startTimeCode, result.endTimeCode = chunks[0].first, chunks[-1].last
    data = {k: v for k, v in dict(result.customLayerData).items() if k != CHUNK_DATA_KEY}
    data[STITCH_DATA_KEY] = json.dumps({
        "input": chunks[0].meta["input"], "key": chunks[0].meta["key"], "mode": _modes(chunks),
        "shot": chunks[0].meta["shot"], "chunks": [[_relative(c.path, folder), c.first, c.last] for c in chunks]})
    result.customLayerData = data
    # Stage time is clip time; a pair at each clip's start keeps the mapping exact at the switches.
    clips = clip_set([_relative(chunk.path, folder) for chunk in chunks],
                     [(chunk.first, k) for k, chunk in enumerate(chunks)],
                     [chunk.first for chunk in chunks] + [chunks[-1].last], _relative(manifest_path, folder))
    author_clip_sets(result, clips)
    return result


def _manifest_layer(chunks: list[Chunk], result: Sdf.Layer) -> Sdf.Layer:
    """Which attributes the clips hold values for, under every root prim."""
    layers = [Sdf.Layer.FindOrOpen(str(chunk.path)) for chunk in chunks]
    return clip_manifest(layers, [root.path for root in result.rootPrims])


def _metadata_only(layer: Sdf.Layer) -> Sdf.Layer:
    copy = Sdf.Layer.CreateAnonymous("metadata.usda")
    copy.TransferContent(layer)
    for root in list(copy.rootPrims):
        del copy.rootPrims[root.name]
    return copy


def _export(layer: Sdf.Layer, path: Path) -> None:
    if not layer.Export(str(path)):
        raise OSError(f"cannot write {path}")


def _relative(target: Path, folder: Path) -> str:
    try:
        return Path(os.path.relpath(target, folder)).as_posix()
    except ValueError:  # another drive on Windows
        return Path(target).as_posix()
