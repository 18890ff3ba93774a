"""The painted per-vertex maps, in one table (:data:`PAINTED_MAPS`): each map's Python keyword, its
primvar on the skin prim, the USD value types read, the values it accepts, what it means and
whether the solve takes it.  The USD reader, the validator (``check_map``), docs/usd_schema.md and
:class:`PaintedMaps`, the one object the solve takes them in, all follow from it."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Iterator, Mapping

import numpy as np
from numpy.typing import ArrayLike

#: The namespace of painted maps on a skin prim: ``primvars:pyramid:<camelCase name>``.
MAP_PREFIX = "primvars:pyramid:"


@dataclass(frozen=True)
class MapRange:
    """The values a painted per-vertex map accepts."""

    lower: float = 0.0
    upper: float = math.inf
    lower_inclusive: bool = True

    def rule(self) -> str:
        if self.upper < math.inf:
            return f"in [{self.lower:g}, {self.upper:g}]"
        return f"{'>=' if self.lower_inclusive else '>'} {self.lower:g}"

    def bad(self, values: np.ndarray) -> np.ndarray:
        below = values < self.lower if self.lower_inclusive else values <= self.lower
        return ~np.isfinite(values) | below | (values > self.upper)


@dataclass(frozen=True)
class PaintedMap:
    """One painted map: its Python keyword, its primvar's name (``primvars:pyramid:<name>``), the
    USD value types read, the values it accepts, what it means, whether it is read as a mask
    (``boolean``) and whether the solve takes it (``solve``: a field of :class:`PaintedMaps`; the
    others have their own consumer)."""

    keyword: str
    name: str
    value_type: str
    valid: MapRange
    meaning: str
    boolean: bool = False
    solve: bool = True

    @property
    def usd(self) -> str:
        return MAP_PREFIX + self.name


_AT_LEAST_0 = MapRange()
_ABOVE_0 = MapRange(lower_inclusive=False)
_SHARE = MapRange(upper=1.0)

#: Every painted map, in the order the reference lists them.
PAINTED_MAPS = (
    PaintedMap("attract", "attract", "float[]", _AT_LEAST_0,
               "times `attract_weight`: pull toward the animated input"),
    PaintedMap("stiffness", "stiffness", "float[]", _SHARE,
               "per-vertex stiffness, used as given (1 freezes the vertex at its input)"),
    PaintedMap("edge_strain", "edgeStrain", "float[]", _AT_LEAST_0, "times `edge_strain_weight`"),
    PaintedMap("mass", "mass", "float[]", _ABOVE_0, "times `mass` (dynamics)"),
    PaintedMap("pinned", "pinned", "int[] or bool[]", _SHARE, "pinned vertices stay exactly at the input",
               boolean=True),
    PaintedMap("collision_weight", "collisionWeight", "float[]", _SHARE,
               "0 ignores collisions for that vertex (the collision pipeline's: "
               "`CollisionPipeline.resolve_input`)", solve=False),
    PaintedMap("follow", "follow", "float[]", _SHARE,
               "dynamics: 1 follows the animation exactly, 0 jiggles freely, between blends (replaces `follow`)"),
    PaintedMap("jiggle_frequency", "jiggleFrequency", "float[]", _AT_LEAST_0,
               "times the `jiggle_frequency` setting (dynamics)"),
    PaintedMap("jiggle_damping", "jiggleDamping", "float[]", _AT_LEAST_0,
               "times the `jiggle_damping` setting (dynamics)"),
    PaintedMap("density", "density", "float[]", _ABOVE_0,
               "times `density` (dynamics, lumped masses when `density` > 0)"),
)
MAP_BY_KEYWORD = {m.keyword: m for m in PAINTED_MAPS}
#: The maps the solve takes, the fields of :class:`PaintedMaps`.
SOLVE_MAPS = tuple(m.keyword for m in PAINTED_MAPS if m.solve)


@dataclass(frozen=True, eq=False)
class PaintedMaps:
    """The painted maps of one solve (``Deformer.solve(points, maps=PaintedMaps(attract=...))``):
    each an optional (N,) numpy array or ``wp.array`` in the mesh's vertex order, None when not
    painted.  What each accepts and means: :data:`PAINTED_MAPS` (docs/usd_schema.md).  The values
    are validated when solved; a deformer reuses its weights while the arrays hold the same values.
    ``collision_weight`` is no field: the collision pipeline takes it."""

    attract: ArrayLike | None = None
    stiffness: ArrayLike | None = None
    edge_strain: ArrayLike | None = None
    mass: ArrayLike | None = None
    pinned: ArrayLike | None = None
    follow: ArrayLike | None = None
    jiggle_frequency: ArrayLike | None = None
    jiggle_damping: ArrayLike | None = None
    density: ArrayLike | None = None

    @classmethod
    def of(cls, painted: Mapping[str, ArrayLike]) -> PaintedMaps:
        """The solve's maps among ``painted`` (keyword -> values: a skin's maps as the USD reader
        returns them); those of other consumers (``collision_weight``) are left out."""
        unknown = sorted(set(painted) - set(MAP_BY_KEYWORD))
        if unknown:
            raise ValueError(f"{', '.join(unknown)}: not a painted map; the maps are {', '.join(MAP_BY_KEYWORD)}")
        return cls(**{k: v for k, v in painted.items() if MAP_BY_KEYWORD[k].solve})

    def items(self) -> Iterator[tuple[str, ArrayLike | None]]:
        """(keyword, values) of every map, None for those not painted, in the table's order."""
        return ((k, getattr(self, k)) for k in SOLVE_MAPS)


# A field the table does not list (or a solve map with no field) would have no range or meaning.
_FIELDS = tuple(f.name for f in fields(PaintedMaps))
if _FIELDS != SOLVE_MAPS:
    raise TypeError(f"PaintedMaps fields {_FIELDS} must be the solve's maps of PAINTED_MAPS, in order: {SOLVE_MAPS}")
