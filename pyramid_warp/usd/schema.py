"""The schema: every ``pyramid:*`` name pyramid_warp reads on a prim, in one table, and the readers
that use it (settings and painted maps on a skin prim).

One naming convention: USD's own camelCase for names on prims (``pyramid:attractWeight``,
``primvars:pyramid:edgeStrain``), snake_case for the same thing in Python and TOML
(``attract_weight``, ``edge_strain``).  The README's table of USD names is rendered from here
(:func:`markdown_table`) and a test keeps the two equal."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
from pxr import Usd, UsdGeom

from ..core.validation import MAP_RANGES, check_map
from ..errors import InputError
from ..settings import SolverConfig

SETTING_PREFIX = "pyramid:"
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


@dataclass(frozen=True)
class PaintedMap:
    """A painted per-vertex map ``primvars:pyramid:<name>`` and its consumer's keyword (its range of
    values is ``MAP_RANGES[keyword]``, shared with the Python API)."""

    name: str
    keyword: str
    value_type: str
    meaning: str

    @property
    def usd(self) -> str:
        return f"primvars:pyramid:{self.name}"


def camel_case(snake: str) -> str:
    """``attract_weight`` -> ``attractWeight``: the USD spelling of a Python/TOML name."""
    head, *rest = snake.split("_")
    return head + "".join(word[:1].upper() + word[1:] for word in rest)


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
    UsdName(SETTING_PREFIX + camel_case(f.name), f.name, _USD_TYPES[type(f.default).__name__], "skin",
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

#: Painted per-vertex maps (Deformer.solve keywords, but collision_weight: CollisionPipeline.resolve_input).
PAINTED_MAPS = (
    PaintedMap("attract", "attract", "float[]", "times `attract_weight`: pull toward the animated input"),
    PaintedMap("stiffness", "stiffness", "float[]", "per-vertex stiffness, used as given (1 freezes the vertex at its input)"),
    PaintedMap("edgeStrain", "edge_strain", "float[]", "times `edge_strain_weight`"),
    PaintedMap("mass", "mass", "float[]", "times `mass` (dynamics)"),
    PaintedMap("pinned", "pinned", "int[] or bool[]", "pinned vertices stay exactly at the input"),
    PaintedMap("collisionWeight", "collision_weight", "float[]", "0 ignores collisions for that vertex"),
    PaintedMap("follow", "follow", "float[]",
               "dynamics: 1 follows the animation exactly, 0 jiggles freely, between blends (replaces `follow`)"),
    PaintedMap("jiggleFrequency", "frequency", "float[]", "times `jiggle_frequency` (dynamics)"),
    PaintedMap("jiggleDamping", "damping", "float[]", "times `jiggle_damping` (dynamics)"),
    PaintedMap("density", "density", "float[]", "times `density` (dynamics, lumped masses when `density` > 0)"),
)


def markdown_table() -> str:
    """The README's table of every USD name read on a prim, rendered from this schema."""
    rows = ["| USD name | Python / TOML | type | on | meaning |", "| --- | --- | --- | --- | --- |"]
    for n in (*SKIN_ATTRIBUTES, *SETTING_ATTRIBUTES, *COLLIDER_ATTRIBUTES):
        rows.append(f"| `{n.usd}` | `{n.python}` | {n.value_type} | {n.prim} | {n.meaning} |")
    for m in PAINTED_MAPS:
        rows.append(f"| `{m.usd}` | `{m.keyword}` | {m.value_type} (vertex or constant) | skin | "
                    f"{MAP_RANGES[m.keyword].rule()}; {m.meaning} |")
    return "\n".join(rows) + "\n"


_SETTING_BY_USD = {n.usd: n.python for n in SETTING_ATTRIBUTES}
#: A setting's or painted map's Python/TOML name -> its USD spelling on the prim.
USD_NAME_OF_SETTING = {n.python: n.usd for n in SETTING_ATTRIBUTES}
USD_NAME_OF_MAP = {m.keyword: m.usd for m in PAINTED_MAPS}
_NON_SETTINGS = {n.usd for n in SKIN_ATTRIBUTES}


def read_painted_weights(prim: Usd.Prim, num_points: int, t: float) -> dict[str, np.ndarray]:
    """Painted maps found on ``prim`` as ``primvars:pyramid:<name>``, keyed by the consumer's keyword.

    ``vertex`` and ``varying`` interpolation give one value per point; ``constant`` is broadcast.
    Values must be finite and >= 0 (stiffness <= 1, mass > 0); ``pinned`` is read as bool."""
    primvars = UsdGeom.PrimvarsAPI(prim)
    weights = {}
    for painted in PAINTED_MAPS:
        name = painted.name
        primvar = primvars.GetPrimvar(f"pyramid:{name}")
        if not primvar or not primvar.HasValue():
            continue
        what = f"prim {prim.GetPath()}: primvars:pyramid:{name}"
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
        weights[painted.keyword] = values.astype(bool) if name == "pinned" else values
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
            suffix = name[len(SETTING_PREFIX):]
            hint = SETTING_PREFIX + camel_case(suffix)
            known = f"did you mean {hint}?" if hint in _SETTING_BY_USD else "see the README's table of USD names"
            raise InputError(f"prim {prim.GetPath()}: {name} is not a pyramid_warp setting; {known}")
        value = attr.Get()
        if value is None:  # time samples only: settings are not animated; take the first sample
            value = attr.Get(attr.GetTimeSamples()[0])
        settings[field] = value.item() if isinstance(value, np.generic) else value
    return settings
