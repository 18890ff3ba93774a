"""The bending constraint: the bend angle of every interior edge (hinge) kept between its rest angle
and the input's.

A hinge is an edge (a, b) with its two triangles (a, b, c) and (b, a, d) (``core/hinges.py``).  Its
projection moves the four corners the least distance that brings the bend angle into the allowed
band (one Gauss-Newton step along the angle's gradient, Bridson et al. 2003): corner m moves by
g_m (goal - theta) / sum |g|^2 (``hinge_projection``).  Each vertex adds its hinges' moves, times
each hinge's weight, in the order of its slots (an edge end or a wing of each), and its hinges'
total weight, fixed per weight set, so the global step stays a weighted mean of projections, as for
every other constraint, and nothing is accumulated by atomics.  ``hinge_projections`` computes every
hinge once per iteration (one thread a hinge, writing its four corners' moves into their vertices'
slots) and the sweep adds its slots (``add_bending``).  Projecting each vertex's hinges inside the
sweep instead saves writing and reading back the moves but projects every hinge four times: it
measured 2.6x slower on an H100 and 3x on the CPU (benchmarks/RESULTS.md, "third round").

The band is [rest + min(d, 0), rest + max(d, 0)] with d the input's change of the angle
(``bending_band``, once per solve): the skin may bend as far as its input bends at a joint, and no
further, nor the other way.  Angles are unwrapped about the rest angle, so a crease is never
mistaken for its mirror image.  The band and the projections measure the angle with the same
function from the same corner, and the band is widened by the angle's round-off, so the rest pose
or a rigid motion of it (every hinge at its input's angle) is left exactly where it is.
"""

from typing import Any

import warp as wp

def _bundle_type(scalar, vec):
    class BendingTerm:
        """Hinges of the mesh and, per vertex, the hinges it belongs to (CSR over ``offsets``)."""

        offsets: wp.array(dtype=wp.int32)  # per vertex: its slots (one per hinge it is a corner of)
        corner_slot: wp.array(dtype=wp.int32)  # per hinge corner 4 h + corner (separate path): its slot
        vertices: wp.array(dtype=wp.vec4i)  # per hinge: edge a, b; wings c, d
        weight: wp.array(dtype=scalar)  # per hinge: the setting times the hinge's angle sensitivity
        slot_weight: wp.array(dtype=scalar)  # per slot (separate path): its hinge's weight (for the energy)
        vertex_weight: wp.array(dtype=scalar)  # per vertex: the sum of its slots' weights
        rest_angle: wp.array(dtype=scalar)
        band_low: wp.array(dtype=scalar)  # per hinge: allowed change below the rest angle (<= 0)
        band_high: wp.array(dtype=scalar)  # per hinge: allowed change above it (>= 0)
        moves: wp.array(dtype=vec)  # per slot (separate path): its hinge's weight times its vertex's move

    BendingTerm.__name__ = BendingTerm.__qualname__ = f"BendingTerm_{scalar.__name__}"
    return wp.struct(BendingTerm)


#: The bending bundle per float type.
BENDING_BUNDLES = {scalar: _bundle_type(scalar, vec) for scalar, vec in ((wp.float32, wp.vec3f), (wp.float64, wp.vec3d))}


@wp.func
def wrap_angle(angle: Any):
    """The angle moved into [-pi, pi]."""
    pi = type(angle)(3.14159265358979323846)
    if angle > pi:
        angle = angle - type(angle)(2.0) * pi
    elif angle < -pi:
        angle = angle + type(angle)(2.0) * pi
    return angle


@wp.func
def hinge_frame(x: wp.array(dtype=Any), corners: wp.vec4i):
    """The hinge (a, b) between triangles (a, b, c) and (b, a, d) seen from corner a, so that
    far-off scenes keep their digits: the edge b - a, the triangles' normals n1 = (b - a) x (c - a)
    and n2 = (d - a) x (b - a), and the wings c - a, d - a."""
    origin = x[corners[0]]
    pb = x[corners[1]] - origin
    pc = x[corners[2]] - origin
    pd = x[corners[3]] - origin
    return pb, pc, pd, wp.cross(pb, pc), wp.cross(pd, pb)


@wp.func
def hinge_angle(pb: Any, n1: Any, n2: Any):
    """Signed bend angle of the hinge of :func:`hinge_frame`: 0 when flat, positive when the wings
    fold toward the normals' side.  Returns (angle, valid); a hinge with a collapsed edge or
    triangle has none.  The band and the projection both measure with it, so an input's angle is
    the same number in both.  The angle between the unit normals about the unit edge, with both of
    atan2's arguments multiplied by |n1| |n2| |b - a| (which does not change it): one square root instead of three."""
    zero = pb[0] - pb[0]
    length_sq = wp.length_sq(pb)
    if length_sq <= zero or wp.length_sq(n1) <= zero or wp.length_sq(n2) <= zero:
        return zero, 0
    return wp.atan2(wp.dot(wp.cross(n2, n1), pb), wp.sqrt(length_sq) * wp.dot(n1, n2)), 1


@wp.func
def hinge_projection(bending: Any, x: wp.array(dtype=Any), h: int):
    """Hinge h's projection at the iterate x: the angle's gradients g_a, g_b, g_c, g_d at its four
    corners (Bridson et al. 2003; they sum to zero) and the step s = w (goal - theta) / sum |g|^2,
    so that corner m moves by w times its projection's move, g_m s; everything zero where the angle
    is inside its band, the hinge has collapsed or its weight w is 0.  Returns (g_a, g_b, g_c, g_d,
    s)."""
    corners = bending.vertices[h]
    pb, pc, pd, n1, n2 = hinge_frame(x, corners)
    zero = pb[0] - pb[0]
    ga = pb - pb
    gb = ga
    gc = ga
    gd = ga
    step = zero
    theta, valid = hinge_angle(pb, n1, n2)
    weight = bending.weight[h]
    if weight > zero and valid != 0:
        bent = wrap_angle(theta - bending.rest_angle[h])
        goal = wp.clamp(bent, bending.band_low[h], bending.band_high[h])
        if goal != bent:
            length = wp.length(pb)
            unit = pb / length
            q1 = wp.length_sq(n1)
            q2 = wp.length_sq(n2)
            gc = n1 * (length / q1)
            gd = n2 * (length / q2)
            ga = n1 * (wp.dot(pc - pb, unit) / q1) + n2 * (wp.dot(pd - pb, unit) / q2)
            gb = -(n1 * (wp.dot(pc, unit) / q1) + n2 * (wp.dot(pd, unit) / q2))
            norm = wp.length_sq(ga) + wp.length_sq(gb) + wp.length_sq(gc) + wp.length_sq(gd)
            step = weight * (goal - bent) / norm
    return ga, gb, gc, gd, step


@wp.kernel
def hinge_projections(first: int, bending: Any, x_curr: wp.array(dtype=Any)):
    """Per hinge ``first + tid``: the move of each of its vertices that brings the bend angle into
    its band (zero where it is inside, or where the hinge has collapsed), times the hinge's weight,
    into its vertex's slot (``add_bending`` adds them up)."""
    h = wp.tid() + first
    ga, gb, gc, gd, step = hinge_projection(bending, x_curr, h)
    bending.moves[bending.corner_slot[4 * h]] = ga * step
    bending.moves[bending.corner_slot[4 * h + 1]] = gb * step
    bending.moves[bending.corner_slot[4 * h + 2]] = gc * step
    bending.moves[bending.corner_slot[4 * h + 3]] = gd * step


@wp.func
def add_bending(bending: Any, i: int, x: Any, numerator: Any, denominator: Any, energy: Any, measure: int):
    """The projections of the hinges vertex i belongs to (``hinge_projections`` of this iterate)
    join the weighted mean of the global step, each with its hinge's weight, and on measuring
    iterations the projective energy (each corner carries its own share, w |m|^2 = |w m|^2 / w).
    The numerator sums moves from x (see ``pyramid_iteration``)."""
    zero = x[0] - x[0]
    begin = bending.offsets[i]
    end = bending.offsets[i + 1]
    for slot in range(begin, end):
        numerator += bending.moves[slot]
    denominator += bending.vertex_weight[i]
    if measure != 0:
        for slot in range(begin, end):
            w = bending.slot_weight[slot]
            if w > zero:
                energy += wp.length_sq(bending.moves[slot]) / w
    return numerator, denominator, energy


@wp.kernel
def bending_band(bending: Any, target: wp.array(dtype=Any), dead_band: wp.float64):
    """Per hinge: the band its angle may take in this solve, between the rest angle and the input's,
    widened on both sides by ``dead_band`` (the round-off of an angle in the solve's float type): a
    hinge the input satisfies moves nothing, whatever the rounding of its angle."""
    h = wp.tid()
    pb, pc, pd, n1, n2 = hinge_frame(target, bending.vertices[h])
    theta, valid = hinge_angle(pb, n1, n2)
    change = theta - theta
    if valid != 0:
        change = wrap_angle(theta - bending.rest_angle[h])
    slack = type(change)(dead_band)
    bending.band_low[h] = wp.min(change, type(change)(0.0)) - slack
    bending.band_high[h] = wp.max(change, type(change)(0.0)) + slack


@wp.kernel
def slot_weight_sum(first: int, offsets: wp.array(dtype=wp.int32), slot_hinge: wp.array(dtype=wp.int32),
                    hinge_weight: wp.array(dtype=wp.float64), vertex_sum: wp.array(dtype=wp.float64)):
    """Per vertex: the float64 sum of its slots' hinge weights (slot s belongs to hinge
    ``slot_hinge[s]``), added in slot order, so every device rounds it alike."""
    i = first + wp.tid()
    total = wp.float64(0.0)
    for s in range(offsets[i], offsets[i + 1]):
        total += hinge_weight[slot_hinge[s]]
    vertex_sum[i] = total


@wp.kernel
def hinge_slot_weights(bending: Any):
    """Per hinge corner 4 h + m: its slot's weight, the hinge's."""
    k = wp.tid()
    bending.slot_weight[bending.corner_slot[k]] = bending.weight[k // 4]


for _scalar, _vec in ((wp.float32, wp.vec3f), (wp.float64, wp.vec3d)):
    wp.overload(bending_band, {"bending": BENDING_BUNDLES[_scalar], "target": wp.array(dtype=_vec)})
    wp.overload(hinge_projections, {"bending": BENDING_BUNDLES[_scalar], "x_curr": wp.array(dtype=_vec)})
    wp.overload(hinge_slot_weights, {"bending": BENDING_BUNDLES[_scalar]})
