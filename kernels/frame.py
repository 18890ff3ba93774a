"""Per-frame data movement on the device, so a frame crosses to the host only once.

* ``weld_collapse``: the mesh's points onto the solver's welded vertices (the mean of each group of
  coincident seam copies, gathered through a CSR list: deterministic, no atomics).
* ``solved_to_output``: the solver's result back to every vertex of the mesh (the seam copies get
  their welded vertex), taken to the mesh's local space by an affine matrix in float64 and written
  as the float32 ``point3f[]`` USD stores, together with each vertex's displacement from its input.
* ``max_reduce``: the largest displacement (strided partial maxima merged by an atomic max).

Matrices are float64 in Warp's column-vector convention (``p' = M p``); the orchestration uploads
the transpose of USD's row-vector matrices.  The solver's float type is generic (float32 or float64);
overloads are instantiated at the bottom of the module, before any launch.
"""

from typing import Any

import warp as wp


@wp.kernel
def weld_collapse(
    points: wp.array(dtype=Any),
    group_offsets: wp.array(dtype=wp.int32),
    group_members: wp.array(dtype=wp.int32),
    welded: wp.array(dtype=Any),
):
    """welded_w = mean of points[m] over the mesh vertices m of welded vertex w."""
    w = wp.tid()
    begin, end = group_offsets[w], group_offsets[w + 1]
    acc = wp.vec3d(0.0, 0.0, 0.0)
    for k in range(begin, end):
        p = points[group_members[k]]
        acc = acc + wp.vec3d(wp.float64(p[0]), wp.float64(p[1]), wp.float64(p[2]))
    acc = acc / wp.float64(end - begin)
    welded[w] = type(welded[w])(type(welded[w][0])(acc[0]), type(welded[w][0])(acc[1]), type(welded[w][0])(acc[2]))


@wp.kernel
def solved_to_output(
    solved: wp.array(dtype=Any),
    target: wp.array(dtype=Any),
    representative: wp.array(dtype=wp.int32),
    to_local: wp.mat44d,
    local: wp.array(dtype=wp.vec3f),
    displacement: wp.array(dtype=wp.float64),
):
    """local_i = to_local * solved[rep_i] (float64, stored float32); displacement_i = |solved[rep_i]
    - target_i| in the solve's own space (``target`` in the mesh's vertex order)."""
    i = wp.tid()
    p = solved[representative[i]]
    q = target[i]
    p64 = wp.vec3d(wp.float64(p[0]), wp.float64(p[1]), wp.float64(p[2]))
    q64 = wp.vec3d(wp.float64(q[0]), wp.float64(q[1]), wp.float64(q[2]))
    out = wp.transform_point(to_local, p64)
    local[i] = wp.vec3f(wp.float32(out[0]), wp.float32(out[1]), wp.float32(out[2]))
    displacement[i] = wp.length(p64 - q64)


@wp.kernel
def max_reduce(values: wp.array(dtype=wp.float64), threads: int, out: wp.array(dtype=wp.float64), slot: int):
    """out[slot] = max(out[slot], max(values)): thread t takes values t, t + threads, ... and merges
    its partial with an atomic max (order-free, so the result is the same on every device and run)."""
    t = wp.tid()
    best = wp.float64(0.0)
    i = t
    while i < values.shape[0]:
        best = wp.max(best, values[i])
        i += threads
    wp.atomic_max(out, slot, best)


def _instantiate() -> None:
    for vec in (wp.vec3f, wp.vec3d):
        wp.overload(weld_collapse, {"points": wp.array(dtype=vec), "welded": wp.array(dtype=vec)})
        for target in (wp.vec3f, wp.vec3d):
            wp.overload(solved_to_output, {"solved": wp.array(dtype=vec), "target": wp.array(dtype=target)})


_instantiate()
