"""The USD names pyramid_warp reads and writes (roles, rest points, settings, painted primvars) and
their readers on a prim."""

from __future__ import annotations

import math

import numpy as np
from pxr import Usd, UsdGeom

from ..errors import InputError

ROLE_ATTR = "pyramid:role"
SKIN_ROLE = "skin"
COLLIDER_ROLE = "collider"
REST_POINTS_ATTR = "pyramid:restPoints"
SETTING_PREFIX = "pyramid:"
# pyramid:* attributes on a skin prim that are not SolverConfig fields.
NON_SETTING_ATTRS = (ROLE_ATTR, REST_POINTS_ATTR)
# Painted per-vertex maps: primvar name (under primvars:pyramid:) -> keyword of the consumer
# (Deformer.solve for all but collisionWeight, which goes to CollisionPipeline.resolve_input).
WEIGHT_PRIMVARS = {
    "attract": "attract",
    "stiffness": "stiffness",
    "edgeStrain": "edge_strain",
    "mass": "mass",
    "pinned": "pinned",
    "collisionWeight": "collision_weight",
}


def read_painted_weights(prim: Usd.Prim, num_points: int, t: float) -> dict[str, np.ndarray]:
    """Painted maps found on ``prim`` as ``primvars:pyramid:<name>``, keyed by the consumer's keyword.

    ``vertex`` and ``varying`` interpolation give one value per point; ``constant`` is broadcast.
    Values must be finite and >= 0 (stiffness <= 1, mass > 0); ``pinned`` is read as bool."""
    primvars = UsdGeom.PrimvarsAPI(prim)
    weights = {}
    for name, keyword in WEIGHT_PRIMVARS.items():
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
        elif len(values) != num_points:
            raise InputError(f"{what} has {len(values)} values but the mesh has {num_points} points")
        _check_weight_range(values, name, what)
        weights[keyword] = values.astype(bool) if name == "pinned" else values
    return weights


def _check_weight_range(values: np.ndarray, name: str, what: str) -> None:
    lower, upper, allow_lower = 0.0, math.inf, True
    if name in ("stiffness", "collisionWeight"):
        upper = 1.0
    if name == "mass":
        allow_lower = False
    bad = ~np.isfinite(values) | (values < lower) | (values > upper) | (~allow_lower & (values == lower))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        rule = {"stiffness": "in [0, 1]", "collisionWeight": "in [0, 1]", "mass": "> 0"}.get(name, ">= 0")
        raise InputError(f"{what}: vertex {i} has {values[i]:g}; values must be finite and {rule}")


def read_prim_settings(prim: Usd.Prim) -> dict[str, object]:
    """``pyramid:<SolverConfig field>`` custom attributes of ``prim`` as field name -> value
    (validated later by ``SolverConfig.from_mapping``, which names the prim)."""
    settings = {}
    for attr in prim.GetAttributes():
        name = attr.GetName()
        if not name.startswith(SETTING_PREFIX) or name in NON_SETTING_ATTRS or not attr.HasValue():
            continue
        value = attr.Get()
        if value is None:  # time samples only: settings are not animated; take the first sample
            value = attr.Get(attr.GetTimeSamples()[0])
        settings[name[len(SETTING_PREFIX):]] = value.item() if isinstance(value, np.generic) else value
    return settings
