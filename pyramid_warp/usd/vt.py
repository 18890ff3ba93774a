"""Vt arrays from numpy in one copy (the writer's points and velocities, the reader's skinning)."""

from __future__ import annotations

import ctypes

import numpy as np
from pxr import Vt


def _storage_is_shared_with_numpy() -> bool:
    probe = Vt.Vec3fArray(1)
    source = np.array([[1.0, 2.0, 3.0]], dtype=np.float32)
    ctypes.memmove(np.asarray(probe).ctypes.data, source.ctypes.data, source.nbytes)
    return tuple(probe[0]) == (1.0, 2.0, 3.0)


#: Whether numpy's view of a VtArray is its storage (it is in usd-core; checked once, not assumed).
_VT_VIEW_IS_STORAGE = _storage_is_shared_with_numpy()


def vec3f_array(values: np.ndarray) -> Vt.Vec3fArray:
    """A new ``Vt.Vec3fArray`` holding ``values`` ((N, 3) float32).

    ``FromNumpy`` converts element by element: 1 ms per 100k points, 10x a copy, holding the GIL (the
    frame loop's, while the writer thread authors a frame).  A VtArray exports its storage read-only
    because copies of it share that storage until written; a new one shares it with nothing yet, so
    filling it with one memcpy before handing it out is safe."""
    values = np.ascontiguousarray(values, dtype=np.float32)
    if not _VT_VIEW_IS_STORAGE or values.ndim != 2 or values.shape[1] != 3:
        return Vt.Vec3fArray.FromNumpy(values)
    array = Vt.Vec3fArray(len(values))
    if len(values):
        ctypes.memmove(np.asarray(array).ctypes.data, values.ctypes.data, values.nbytes)
    return array
