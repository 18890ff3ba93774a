"""One validator per meaning: points, painted per-vertex maps, and the scale they are measured by.

Every message has one format, naming what was checked (``what``: the prim, frame or argument),
the first bad vertex and its value, and how many more there are, so a user finds the culprit."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputError


def bbox_diagonal(points) -> float:
    """Length of the axis-aligned bounding box's diagonal: the scene scale of tolerances and reports."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return float(np.linalg.norm(np.ptp(points, axis=0))) if len(points) else 0.0


def _more(count: int) -> str:
    return f" (and {count - 1} more)" if count > 1 else ""


def check_finite_points(points, what: str) -> np.ndarray:
    """``points`` as float64 (N, 3), or ``InputError`` naming the first non-finite vertex."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"{what}: points must have shape (N, 3), got {points.shape}")
    # A finite sum proves every entry finite in one pass; only a failure pays for the mask.
    if not math.isfinite(float(points.sum())):
        report_non_finite(points, what)
    return points


def report_non_finite(points, what: str) -> None:
    """Raise ``InputError`` naming the first vertex of ``points`` that is not finite (if any)."""
    points = np.asarray(points, dtype=np.float64).reshape(len(points), -1)
    bad = np.flatnonzero(~np.isfinite(points).all(axis=1))
    if bad.size:
        i = int(bad[0])
        raise InputError(f"{what}: vertex {i} is not finite ({', '.join(f'{v:g}' for v in points[i])})"
                         f"{_more(bad.size)}")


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


#: Every painted map, by its Python keyword (the USD names are in usd/schema.py).
MAP_RANGES = {
    "attract": MapRange(),
    "stiffness": MapRange(upper=1.0),
    "edge_strain": MapRange(),
    "mass": MapRange(lower_inclusive=False),
    "pinned": MapRange(upper=1.0),
    "collision_weight": MapRange(upper=1.0),
    "follow": MapRange(upper=1.0),
    "jiggle_frequency": MapRange(),
    "jiggle_damping": MapRange(),
    "density": MapRange(lower_inclusive=False),
}


def check_map(values, keyword: str, num_points: int, what: str) -> np.ndarray:
    """A painted map ``keyword`` as float64 (N,), or ``InputError`` naming the first bad vertex."""
    values = np.asarray(values, dtype=np.float64)
    if values.shape != (num_points,):
        raise InputError(f"{what} has {values.size} values but the mesh has {num_points} points")
    valid = MAP_RANGES[keyword]
    bad = np.flatnonzero(valid.bad(values))
    if bad.size:
        i = int(bad[0])
        raise InputError(f"{what}: vertex {i} has {values[i]:g}; values must be finite and {valid.rule()}"
                         f"{_more(bad.size)}")
    return values
