"""A plain one-ring Laplacian smoothing sweep: the cost of one Delta Mush iteration, the baseline the
solver's per-iteration cost is compared against in benchmarks."""

from typing import Any

import warp as wp


@wp.kernel
def laplacian_sweep(
    ring_offsets: wp.array(dtype=wp.int32),
    ring_neighbors: wp.array(dtype=wp.int32),
    x_curr: wp.array(dtype=Any),
    x_next: wp.array(dtype=Any),
):
    """x_next[i] = mean of x_curr over the one-ring of i (uniform weights)."""
    i = wp.tid()
    begin = ring_offsets[i]
    end = ring_offsets[i + 1]
    x = x_curr[i]
    acc = x - x
    for s in range(begin, end):
        acc += x_curr[ring_neighbors[s]]
    if end > begin:
        x = acc / type(x[0])(end - begin)
    x_next[i] = x


for _vec in (wp.vec3f, wp.vec3d):
    wp.overload(laplacian_sweep, {"x_curr": wp.array(dtype=_vec), "x_next": wp.array(dtype=_vec)})
