"""What wrote a delta layer, recorded in the layer itself, and the deltas an input already holds.

Every delta layer (and its preview) carries, in its ``customLayerData``, a ``creator`` string and a
:data:`PROVENANCE_KEY` dictionary: the tool and its version, the input it was made from, the frames,
preset and device, the colliders, and each mesh's resolved settings (``SolverConfig`` fields by
their Python names); its ``documentation`` says the same in a sentence.  :func:`find_deltas` reads
it back from every layer a stage uses, so that a run over a previous run's preview (or over a stage
that sublayers or references a delta) is caught before the deformation silently compounds."""

from __future__ import annotations

from dataclasses import dataclass

from pxr import Sdf, Usd, Vt

#: The ``customLayerData`` key of a pyramid-warp layer's record.
PROVENANCE_KEY = "pyramidWarp"
TOOL = "pyramid-warp"


def provenance_record(*, version: str, input_path: str, frames: str, preset: str, device: str,
                      settings: dict[str, dict], colliders: list[str], stacked_on: list[str]) -> dict:
    """The record a delta layer carries (plain values; :func:`stamp_layer` makes it USD's).
    ``settings``: mesh path -> its resolved settings; ``stacked_on``: the deltas the input already
    held (deformed on top of with ``--allow-stacked``)."""
    return {"tool": TOOL, "version": version, "layer": "delta", "input": input_path, "frames": frames,
            "preset": preset, "device": device, "colliders": list(colliders),
            "settings": {path: dict(values) for path, values in settings.items()}, "stacked_on": list(stacked_on)}


def stamp_layer(layer: Sdf.Layer, record: dict, role: str) -> None:
    """Author ``record`` (see :func:`provenance_record`) on ``layer`` as its ``role`` ("delta",
    "preview", or a delta's value "clip" or clip "manifest", app/writer_pool.py):
    ``customLayerData`` (``creator`` and :data:`PROVENANCE_KEY`) and ``documentation``, replacing
    what was copied from the input's metadata."""
    data = dict(layer.customLayerData)
    data["creator"] = f"{TOOL} {record['version']}"
    data[PROVENANCE_KEY] = _usd_values({**record, "layer": role})
    layer.customLayerData = data
    what = {"delta": "deformed points (over specs)", "preview": "the deformation layered over its input",
            "clip": "deformed points of some frames, a value clip of the delta beside it",
            "manifest": "the attributes the delta's value clips hold"}[role]
    layer.documentation = f"{what}, written by {TOOL} {record['version']} from {record['input']}"


def _usd_values(value):
    """Lists as VtStringArray (what crate files store), dictionaries recursively."""
    if isinstance(value, dict):
        return {key: _usd_values(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return Vt.StringArray([str(item) for item in value])
    return value


@dataclass(frozen=True)
class FoundDelta:
    """A pyramid-warp layer found among the layers a stage uses."""

    layer: str  # its path (or identifier, when it is not a file)
    role: str  # "delta" or "preview"
    version: str
    input: str  # the input it was made from


def find_deltas(stage: Usd.Stage) -> list[FoundDelta]:
    """Every layer ``stage`` uses (root, sublayers, references, payloads) that pyramid-warp wrote,
    deltas first.  A preview is listed only when the delta it layers is not found itself."""
    found = []
    for layer in stage.GetUsedLayers():
        record = layer.customLayerData.get(PROVENANCE_KEY)
        if not isinstance(record, dict) or record.get("tool") != TOOL:
            continue
        found.append(FoundDelta(layer=layer.realPath or layer.identifier, role=str(record.get("layer", "delta")),
                                version=str(record.get("version", "?")), input=str(record.get("input", "?"))))
    deltas = sorted((d for d in found if d.role == "delta"), key=lambda d: d.layer)
    return deltas or sorted(found, key=lambda d: d.layer)


def stacked_message(input_path, deltas: list[FoundDelta]) -> str:
    """Why a run over ``deltas`` stops, and what to do instead."""
    first = deltas[0]
    more = f" (and {len(deltas) - 1} more)" if len(deltas) > 1 else ""
    return (f"the input {input_path} already holds a pyramid-warp delta, {first.layer}{more} (written by "
            f"{TOOL} {first.version} from {first.input}): deforming it again would compound the deformation; "
            f"deform {first.input} instead, or pass --allow-stacked to deform on top of it")
