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


def new_vec3f_array(count: int) -> tuple[Vt.Vec3fArray, np.ndarray | None]:
    """A new ``Vt.Vec3fArray`` of ``count`` points and a writable (count, 3) float32 view of its
    storage to fill before handing the array out (None where numpy's view is not the storage).

    A VtArray exports its storage read-only because copies of it share that storage until
    written; a new one shares it with nothing yet, so writing it in place is safe."""
    array = Vt.Vec3fArray(count)
    if not _VT_VIEW_IS_STORAGE:
        return array, None
    if count == 0:
        return array, np.zeros((0, 3), dtype=np.float32)
    storage = ctypes.cast(np.asarray(array).ctypes.data, ctypes.POINTER(ctypes.c_float))
    return array, np.ctypeslib.as_array(storage, shape=(count, 3))


def vec3f_array(values: np.ndarray) -> Vt.Vec3fArray:
    """A new ``Vt.Vec3fArray`` holding ``values`` ((N, 3) float32), in one copy.

    ``FromNumpy`` converts element by element, many times slower than a copy, holding the GIL (the
    frame loop's, while the writer thread authors a frame)."""
    values = np.ascontiguousarray(values, dtype=np.float32)
    if values.ndim != 2 or values.shape[1] != 3:
        return Vt.Vec3fArray.FromNumpy(values)
    array, storage = new_vec3f_array(len(values))
    if storage is None:
        return Vt.Vec3fArray.FromNumpy(values)
    storage[:] = values
    return array
