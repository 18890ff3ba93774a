"""The schema: every ``pyramid:*`` attribute pyramid_warp reads on a prim, in one table, and the
readers of a skin prim's settings and painted maps (the maps' own table: ``core/maps.py``).

One naming convention: USD's own camelCase for names on prims (``pyramid:attractWeight``,
``primvars:pyramid:edgeStrain``), snake_case for the same thing in Python and TOML
(``attract_weight``, ``edge_strain``).  docs/usd_schema.md's tables of attributes and painted maps
are rendered from here (:func:`markdown_table`, :func:`painted_maps_table`) and a test keeps them
equal."""

from __future__ import annotations

import difflib
from dataclasses import dataclass, fields

import numpy as np
from pxr import Usd, UsdGeom

from ..core.maps import MAP_PREFIX, PAINTED_MAPS
from ..core.validation import check_map
from ..errors import InputError
from ..settings import RENAMED_SETTINGS, USD_SETTING_PREFIX, SolverConfig, snake_case, usd_setting_name

SETTING_PREFIX = USD_SETTING_PREFIX
ROLE_ATTR = "pyramid:role"
SKIN_ROLE = "skin"
COLLIDER_ROLE = "collider"
REST_POINTS_ATTR = "pyramid:restPoints"
PRESET_ATTR = "pyramid:preset"


@dataclass(frozen=True)
class UsdName:
    """One name read on a prim: its USD spelling, the Python/TOML name of what it sets, the USD value
    types accepted, which prims carry it and what it means."""

    usd: str
    python: str
    value_type: str
    prim: str
    meaning: str


_USD_TYPES = {"int": "int", "float": "double or float", "str": "string or token", "bool": "bool"}

#: ``pyramid:*`` names on a skin prim that are not settings.
SKIN_ATTRIBUTES = (
    UsdName(ROLE_ATTR, "role", "string or token", "skin, collider",
            f'"{SKIN_ROLE}" deforms the mesh, "{COLLIDER_ROLE}" collides with the skins'),
    UsdName(REST_POINTS_ATTR, "rest_points", "point3f[]", "skin",
            "bind pose in the mesh's local space (else the skeleton's bind pose or --rest-frame)"),
    UsdName(PRESET_ATTR, "preset", "string or token", "skin",
            "the settings preset the prim's settings start from (docs/presets.md); a TOML `preset` or --preset wins"),
)

#: Every SolverConfig field as ``pyramid:<camelCase>`` on the skin prim (meanings: "Solver settings").
SETTING_ATTRIBUTES = tuple(
    UsdName(usd_setting_name(f.name), f.name, _USD_TYPES[type(f.default).__name__], "skin",
            f"the `{f.name}` setting")
    for f in fields(SolverConfig)
)

#: Per-collider settings on a collider prim.
COLLIDER_ATTRIBUTES = (
    UsdName("pyramid:thickness", "thickness", "double or float", "collider",
            "skin keeps this distance from the surface (default 1% of the collider's diagonal)"),
    UsdName("pyramid:frictionStatic", "friction_static", "double or float", "collider",
            "static friction coefficient (default 0)"),
    UsdName("pyramid:frictionKinetic", "friction_kinetic", "double or float", "collider",
            "kinetic friction coefficient (default 0)"),
)

def markdown_table() -> str:
    """The table of every attribute read on a prim (docs/usd_schema.md), rendered from this schema."""
    rows = ["| USD name | Python / TOML | type | on | meaning |", "| --- | --- | --- | --- | --- |"]
    for n in (*SKIN_ATTRIBUTES, *SETTING_ATTRIBUTES, *COLLIDER_ATTRIBUTES):
        rows.append(f"| `{n.usd}` | `{n.python}` | {n.value_type} | {n.prim} | {n.meaning} |")
    return "\n".join(rows) + "\n"


def painted_maps_table() -> str:
    """The table of every painted map on a skin prim (docs/usd_schema.md), rendered from
    ``PAINTED_MAPS``."""
    rows = ["| USD primvar | Python | type | accepts | in `PaintedMaps` | meaning |",
            "| --- | --- | --- | --- | --- | --- |"]
    for m in PAINTED_MAPS:
        rows.append(f"| `{m.usd}` | `{m.keyword}` | {m.value_type} (vertex or constant) | {m.valid.rule()} | "
                    f"{'yes' if m.solve else 'no'} | {m.meaning} |")
    return "\n".join(rows) + "\n"


_SETTING_BY_USD = {n.usd: n.python for n in SETTING_ATTRIBUTES}
#: A setting's or painted map's Python/TOML name -> its USD spelling on the prim.
USD_NAME_OF_SETTING = {n.python: n.usd for n in SETTING_ATTRIBUTES}
USD_NAME_OF_MAP = {m.keyword: m.usd for m in PAINTED_MAPS}
_NON_SETTINGS = {n.usd for n in SKIN_ATTRIBUTES}


def did_you_mean(name: str, known, prefix: str = "") -> str:
    """``did you mean X?`` naming the closest of ``known`` to a misspelt ``name`` (compared after
    their shared ``prefix``, by spelling and ignoring case and underscores), else ''."""
    suffixes = {k[len(prefix):]: k for k in known if k.startswith(prefix)}
    asked = name[len(prefix):] if name.startswith(prefix) else name
    close = difflib.get_close_matches(asked, list(suffixes), n=1, cutoff=0.75)
    if not close:
        folded = asked.replace("_", "").lower()
        close = [k for k in suffixes if k.replace("_", "").lower() == folded]
    return f"did you mean {suffixes[close[0]]}?" if close else ""


def check_painted_map_names(prim: Usd.Prim) -> None:
    """A ``primvars:pyramid:`` name on ``prim`` that is no painted map stops with an error naming
    the prim, as a misspelt setting does: a misspelt map must not be silently ignored."""
    known = [m.usd for m in PAINTED_MAPS]
    for primvar in UsdGeom.PrimvarsAPI(prim).GetPrimvars():
        name = primvar.GetName()
        if name.startswith(MAP_PREFIX) and name not in known:
            hint = did_you_mean(name, known, MAP_PREFIX) or "the painted maps are " + ", ".join(known)
            raise InputError(f"prim {prim.GetPath()}: {name} is not a pyramid_warp painted map; {hint}")


def read_painted_weights(prim: Usd.Prim, num_points: int, t: float) -> dict[str, np.ndarray]:
    """Painted maps found on ``prim`` as ``primvars:pyramid:<name>``, keyed by the consumer's keyword.

    ``vertex`` and ``varying`` interpolation give one value per point; ``constant`` is broadcast.
    Values must be finite and in the map's range (its ``PAINTED_MAPS`` row); a mask (``pinned``) is
    read as bool.  A ``primvars:pyramid:`` name that is no painted map is an error
    (:func:`check_painted_map_names`)."""
    check_painted_map_names(prim)
    primvars = UsdGeom.PrimvarsAPI(prim)
    weights = {}
    for painted in PAINTED_MAPS:
        primvar = primvars.GetPrimvar(f"pyramid:{painted.name}")
        if not primvar or not primvar.HasValue():
            continue
        what = f"prim {prim.GetPath()}: {painted.usd}"
        interpolation = primvar.GetInterpolation()
        if interpolation not in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying, UsdGeom.Tokens.constant):
            raise InputError(f"{what} has {interpolation} interpolation; use vertex (one value per point) or constant")
        if primvar.GetElementSize() != 1:
            raise InputError(f"{what} has elementSize {primvar.GetElementSize()}; a weight map has one value per point")
        raw = primvar.ComputeFlattened(Usd.TimeCode(t))
        values = np.atleast_1d(np.asarray(raw if raw is not None else [], dtype=np.float64)).ravel()
        if interpolation == UsdGeom.Tokens.constant:
            if len(values) != 1:
                raise InputError(f"{what} is constant but has {len(values)} values; expected 1")
            values = np.full(num_points, values[0])
        values = check_map(values, painted.keyword, num_points, what)
        weights[painted.keyword] = values.astype(bool) if painted.boolean else values
    return weights


def read_prim_settings(prim: Usd.Prim) -> dict[str, object]:
    """``pyramid:<setting>`` custom attributes of ``prim`` as setting name -> value, and its
    ``pyramid:preset`` as ``"preset"`` (validated later by
    ``SolverConfig.from_mapping``, which names the prim).  A ``pyramid:`` name that is no setting
    stops with an error naming the prim: a misspelt setting must not pass silently."""
    settings = {}
    preset = prim.GetAttribute(PRESET_ATTR)
    if preset and preset.HasValue():
        settings["preset"] = str(preset.Get())
    for attr in prim.GetAttributes():
        name = attr.GetName()
        if not name.startswith(SETTING_PREFIX) or name in _NON_SETTINGS or not attr.HasValue():
            continue
        field = _SETTING_BY_USD.get(name)
        if field is None:
            spelled = snake_case(name[len(SETTING_PREFIX):])
            camel = usd_setting_name(spelled)
            if spelled in RENAMED_SETTINGS:
                hint = f"it was renamed {usd_setting_name(RENAMED_SETTINGS[spelled])}"
            else:
                hint = (f"did you mean {camel}?" if camel in _SETTING_BY_USD
                        else did_you_mean(name, _SETTING_BY_USD, SETTING_PREFIX) or "see the table of USD names in docs/usd_schema.md")
            raise InputError(f"prim {prim.GetPath()}: {name} is not a pyramid_warp setting; {hint}")
        value = attr.Get()
        if value is None:  # time samples only: settings are not animated; take the first sample
            value = attr.Get(attr.GetTimeSamples()[0])
        settings[field] = value.item() if isinstance(value, np.generic) else value
    return settings
