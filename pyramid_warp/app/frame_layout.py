"""How a ring of handed-over frames lies in the memory the frame loop and its writer processes map:
one layout, read by the writer process (which starts without Warp) and the frame loop's
:class:`~pyramid_warp.app.frame_ring.FrameRing` alike."""

from __future__ import annotations

import numpy as np

_VEC3F_BYTES = 12


def frame_views(memory, num_points: dict[str, int], slots: int) -> dict[str, np.ndarray]:
    """Each mesh's ring in the shared memory: (slots, num_points + 2, 3) float32, its points followed
    by their extent's min and max corners.  Both processes lay it out with this function."""
    views, offset = {}, 0
    for path, count in num_points.items():
        views[path] = np.ndarray((slots, count + 2, 3), dtype=np.float32, buffer=memory, offset=offset)
        offset += slots * (count + 2) * _VEC3F_BYTES
    return views


def ring_bytes(num_points: dict[str, int], slots: int) -> int:
    """The bytes of the frames' memory laid out by :func:`frame_views`."""
    return max(1, sum(slots * (count + 2) * _VEC3F_BYTES for count in num_points.values()))
