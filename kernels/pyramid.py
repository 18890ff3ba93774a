"""The pyramid-coordinate local/global iteration and its device-side control.

One thread per vertex, gather only (no atomics): every kernel reads the current iterate and writes
only its own vertex, so results are deterministic and identical between runs.  Kernels are generic
over the float type (``float32`` by default, ``float64`` for reference runs); the overloads are
instantiated at the bottom of the module, before any launch.

Iteration k (``pyramid_iteration``) fuses three steps per vertex i:

1. local step: every constraint's projection, one ``@wp.func`` each (ShapeOp's projection and
   weight): ``pyramid_projection`` (Algorithm 1 from the ring of x_k), closeness to the input and to
   the inertial prediction (``add_projection``), ``add_edge_strain``, ``add_bending`` (the hinges'
   bend angles, ``bending.py``), ``volume_projection``;
2. global step: the weighted mean of the projections (a direct assignment when only per-vertex
   constraints are active, one matrix-free Jacobi sweep once edge strain or bending couples vertices), damped by
   the StretchMesh stiffness;
3. Chebyshev semi-iterative mixing with x_{k-1} (Wang 2015), omega read from a device-side schedule
   (``chebyshev_schedule``: the closed form of the recurrence, rewritten only after a rollback).

The sweep reads its inputs as ``wp.struct`` bundles (``BUNDLES``, one set per float type): the
static ring data (``PyramidCoordinates``), the per-solve painted weights, pins and input
(``VertexTerms``) and the optional coupled terms (``InertiaTerm``, ``EdgeStrainTerm``, and
``BendingTerm`` from ``bending.py``).

Convergence checks, divergence rollback and the tolerance stop all run on the device
(``reduce_measures`` -> ``finalize_check`` -> ``apply_checkpoint``), so the host never synchronises
inside the loop and the whole loop can be captured in a CUDA graph.  The deterministic reductions
(``reduce_measures``, ``merge_bounds``) are strided: a fixed summation order on every device.
"""

from typing import Any

import warp as wp

from .bending import BENDING_BUNDLES, add_bending

#: Columns of the per-vertex measure array filled on measuring iterations.
MEASURE_RESIDUAL = wp.constant(0)  # |x_hat - x|^2 of the un-accelerated update (free vertices only)
MEASURE_ENERGY = wp.constant(1)  # the vertex's share of the projective energy sum_c w_c/2 |x - p_c|^2
MEASURE_VOLUME = wp.constant(2)  # x_i . grad_i V, whose sum is 3 V (the enclosed volume)
MEASURE_GRAD2 = wp.constant(3)  # |grad_i V|^2
NUM_MEASURES = wp.constant(4)

ACTION_NONE = wp.constant(0)
ACTION_ROLLBACK = wp.constant(1)
ACTION_SAVE = wp.constant(2)

#: The least divergence ratio of unaccelerated sweeps (see ``finalize_check``).
PLAIN_DIVERGENCE_RATIO = wp.constant(10.0)
#: Iterations without a check improving on the checkpoint after which an accelerated solve has
#: stalled or is diverging (``finalize_check``'s ``stall_iterations`` in a solve; the probes pass 0).
STALL_ITERATIONS = 64
#: After this many rollbacks in one solve the solver stops at the last good checkpoint.
MAX_ROLLBACKS = wp.constant(10)


@wp.struct
class LoopControl:
    """Device-resident iteration state (one element), written only by ``finalize_check``."""

    rho: wp.float64  # current Chebyshev spectral-radius estimate (lowered after a rollback)
    gamma: wp.float64  # current under-relaxation
    checkpoint_residual: wp.float64  # residual of the checkpoint (the lowest seen so far)
    checkpoint_iteration: wp.int32  # the check that saved it (or the rollback that restarted from it)
    restart_iteration: wp.int32  # Chebyshev counts its delay from here
    stop_iteration: wp.int32  # iterations after this index are skipped (tolerance reached)
    rollbacks: wp.int32
    action: wp.int32  # what apply_checkpoint does after the current check
    diagonal: wp.float64  # bounding-box diagonal of the input (residual normalisation)
    num_free: wp.float64  # vertices that are neither locked nor fully stiff (residual normalisation)
    input_finite: wp.int32  # 0 when the input holds a NaN or an infinity (found by the bounds pass)
    volume_lambda: wp.float64  # multiplier of the volume projection at the current iterate
    rest_volume: wp.float64


@wp.func
def chebyshev_omega(accelerated_step: int, rho: wp.float64):
    """omega_{m+1} = 2 T_m(1/rho) / (rho T_{m+1}(1/rho)) for m >= 1 (m = 1 gives 2/(2 - rho^2)),
    written with decaying exponentials so it never overflows; 1 before acceleration starts."""
    if accelerated_step < 1 or rho <= wp.float64(0.0):
        return wp.float64(1.0)
    inv = wp.float64(1.0) / rho
    a = wp.log(inv + wp.sqrt(inv * inv - wp.float64(1.0)))  # acosh(1/rho)
    m = wp.float64(accelerated_step)
    ratio = wp.exp(-a) * (wp.float64(1.0) + wp.exp(wp.float64(-2.0) * m * a)) / (
        wp.float64(1.0) + wp.exp(wp.float64(-2.0) * (m + wp.float64(1.0)) * a)
    )
    return wp.float64(2.0) * ratio / rho


def _bundle_types(scalar, vec):
    """The ``wp.struct`` bundles the sweep reads, for one float type (structs are not generic)."""

    class PyramidCoordinates:
        """Bind-time ring data of every vertex (static for a shot)."""

        ring_offsets: wp.array(dtype=wp.int32)  # CSR offsets of the ordered one-rings
        ring_neighbors: wp.array(dtype=wp.int32)
        mvc_weights: wp.array(dtype=scalar)  # per ring slot: mean-value weight of the projection
        slopes: wp.array(dtype=scalar)  # per ring slot: scale-safe height slope
        heights: wp.array(dtype=scalar)  # per vertex: absolute height over the ring's plane
        scale_safe: wp.array(dtype=wp.uint8)  # per vertex: rebuild the height from the slopes
        fan_offsets: wp.array(dtype=wp.int32)  # CSR offsets of each vertex's incident triangles
        fan_corners: wp.array(dtype=wp.int32)  # per incident triangle: its next and previous corner

    class VertexTerms:
        """Per-vertex constraints of one solve: painted weights, pins and the animated input."""

        pyramid_weight: wp.array(dtype=scalar)
        attract_weight: wp.array(dtype=scalar)
        stiffness: wp.array(dtype=scalar)  # StretchMesh damping of each update, in [0, 1]
        locked: wp.array(dtype=wp.uint8)  # pinned or frozen at bind: takes the target exactly
        target: wp.array(dtype=vec)  # the animated input (the attraction's projection)

    class InertiaTerm:
        """Closeness to the inertial prediction (dynamics: mass / h^2)."""

        enabled: int
        weight: wp.array(dtype=scalar)
        target: wp.array(dtype=vec)

    class EdgeStrainTerm:
        """ShapeOp edge strain: every ring edge's length clamped to [min, max] x its rest length."""

        enabled: int
        weight: wp.array(dtype=scalar)  # per ring slot
        rest_length: wp.array(dtype=scalar)  # per ring slot
        strain_min: wp.float64
        strain_max: wp.float64

    types = []
    for cls in (PyramidCoordinates, VertexTerms, InertiaTerm, EdgeStrainTerm):
        cls.__name__ = cls.__qualname__ = f"{cls.__name__}_{scalar.__name__}"
        types.append(wp.struct(cls))
    return types


#: The bundles per float type: ``BUNDLES[wp.float32] = (PyramidCoordinates, VertexTerms,
#: InertiaTerm, EdgeStrainTerm)``.
BUNDLES = {scalar: _bundle_types(scalar, vec) for scalar, vec in ((wp.float32, wp.vec3f), (wp.float64, wp.vec3d))}


@wp.func
def pyramid_projection(coords: Any, x_curr: wp.array(dtype=Any), i: int, x: Any, w_pyr: Any):
    """The pyramid projection z_i of Algorithm 1 from the ring of the current iterate, in one pass
    over the ring for absolute heights and two for scale-safe ones.  Returns (z, valid): valid = 0
    where the ring has no normal (fewer than three neighbours, or collapsed at run time: the vertex
    keeps its place).

    With U = sum_s w_s u_s and W = sum_s w_s, the mean-value position of the projected ring is
    y = U - (n . (U - W c)) n, since every projection removes the neighbour's height n . (u_s - c)
    along n.  Positions are relative to x so that far-off scenes keep their digits."""
    zero = x[0] - x[0]
    begin = coords.ring_offsets[i]
    end = coords.ring_offsets[i + 1]
    k = end - begin
    z = x
    area_vec = x - x
    valid = 0
    if k >= 3 and w_pyr > zero:
        centroid = x - x
        weighted = x - x
        weight_sum = zero
        sum_sq = zero
        last = x_curr[coords.ring_neighbors[end - 1]] - x
        for s in range(begin, end):
            u = x_curr[coords.ring_neighbors[s]] - x
            w = coords.mvc_weights[s]
            centroid += u
            sum_sq += wp.dot(u, u)
            area_vec += wp.cross(last, u)
            weighted += w * u
            weight_sum += w
            last = u
        centroid = centroid / type(zero)(k)
        spread = sum_sq - type(zero)(k) * wp.dot(centroid, centroid)
        area = wp.length(area_vec)
        if area > type(zero)(1.0e-6) * spread and area > zero:
            normal = area_vec / area
            mean_height = wp.dot(normal, weighted - weight_sum * centroid)
            y = weighted - mean_height * normal
            height = mean_height
            if coords.scale_safe[i] == wp.uint8(0):
                height = coords.heights[i]
            else:
                for s in range(begin, end):
                    u = x_curr[coords.ring_neighbors[s]] - x
                    p = u - wp.dot(u - centroid, normal) * normal
                    height += coords.mvc_weights[s] * coords.slopes[s] * wp.length(y - p)
            z = x + y + height * normal
            valid = 1
    return z, valid


@wp.func
def add_projection(numerator: Any, denominator: Any, energy: Any, p: Any, w: Any, x: Any):
    """One per-vertex constraint (projection p, weight w) joins the weighted mean of the global
    step and the projective energy w |x - p|^2 (halved by the caller)."""
    return numerator + w * p, denominator + w, energy + w * wp.length_sq(x - p)


@wp.func
def add_edge_strain(edges: Any, coords: Any, x_curr: wp.array(dtype=Any), i: int, x: Any,
                    numerator: Any, denominator: Any, energy: Any):
    """The ring's edge-strain constraints: each edge vector clamped to [min, max] x its rest length,
    seen from the neighbour's current position (a Jacobi sweep of the coupled system).  Every edge is
    shared by its two vertices, so each carries half of its energy."""
    zero = x[0] - x[0]
    for s in range(coords.ring_offsets[i], coords.ring_offsets[i + 1]):
        w_e = edges.weight[s]
        if w_e > zero:
            u = x_curr[coords.ring_neighbors[s]]
            e = x - u
            length = wp.length(e)
            rest = edges.rest_length[s]
            allowed = wp.clamp(length, rest * type(zero)(edges.strain_min), rest * type(zero)(edges.strain_max))
            projected = x - x
            if length > zero:
                projected = e * (allowed / length)
            numerator += w_e * (u + projected)
            denominator += w_e
            energy += type(zero)(0.5) * w_e * wp.length_sq(e - projected)
    return numerator, denominator, energy


@wp.func
def volume_gradient(fan_offsets: wp.array(dtype=wp.int32), fan_corners: wp.array(dtype=wp.int32),
                    x_curr: wp.array(dtype=Any), i: int, x: Any):
    """grad_i V of the enclosed volume V = (1/6) sum over triangles of x_a . (x_b x x_c): a sixth of
    the cross products over the vertex's incident triangles of the triangulated mesh (relative to x,
    which a closed fan does not change).  Over the triangles, not the ring: a quad vertex's ring
    holds only its four edge neighbours, whose fan is not the surface."""
    grad = x - x
    for s in range(fan_offsets[i], fan_offsets[i + 1]):
        grad += wp.cross(x_curr[fan_corners[2 * s]] - x, x_curr[fan_corners[2 * s + 1]] - x)
    return grad * type(x[0])(1.0 / 6.0)


@wp.func
def volume_projection(x: Any, grad: Any, volume_lambda: wp.float64):
    """The linearised volume projection x + lambda grad_i V (lambda from ``finalize_volume`` at this
    iterate)."""
    return x + type(x[0])(volume_lambda) * grad


@wp.kernel
def pyramid_iteration(
    iteration: int,
    first: int,
    coords: Any,
    terms: Any,
    inertia: Any,
    edges: Any,
    bending: Any,
    volume_weight: wp.float64,
    omega_schedule: wp.array(dtype=wp.float64),
    x_prev: wp.array(dtype=Any),
    x_curr: wp.array(dtype=Any),
    x_next: wp.array(dtype=Any),
    control: wp.array(dtype=LoopControl),
    measure: int,
    measures: wp.array2d(dtype=wp.float64),
):
    """Iteration k for vertex ``first + tid``: the local step (every constraint's projection), the
    global step (their weighted mean, damped by the stiffness) and the Chebyshev mixing.  ``first``
    lets a CPU launch be split into contiguous ranges run side by side."""
    i = wp.tid() + first
    ctl = control[0]
    if iteration > ctl.stop_iteration:
        return
    t = terms.target[i]
    x = x_curr[i]
    zero = x[0] - x[0]
    one = zero + type(zero)(1.0)
    # Per-vertex loads issued before the ring's dependent gathers, so that they overlap.
    w_pyr = terms.pyramid_weight[i]
    w_att = terms.attract_weight[i]
    s_i = terms.stiffness[i]
    omega = omega_schedule[iteration]
    xp = x
    if omega != wp.float64(1.0):  # x_{k-1} is only read once acceleration is on
        xp = x_prev[i]

    if terms.locked[i] != wp.uint8(0):
        x_next[i] = t
        if measure != 0:
            measures[i, MEASURE_RESIDUAL] = wp.float64(0.0)
            measures[i, MEASURE_ENERGY] = wp.float64(0.0)
        return

    # Local step: the projections; global step: their weighted mean (a direct assignment while only
    # per-vertex constraints are on, one Jacobi sweep once edge strain couples vertices).
    z, has_pyramid = pyramid_projection(coords, x_curr, i, x, w_pyr)
    numerator = x - x
    denominator = zero
    energy = zero
    if has_pyramid != 0:
        numerator, denominator, energy = add_projection(numerator, denominator, energy, z, w_pyr, x)
    numerator, denominator, energy = add_projection(numerator, denominator, energy, t, w_att, x)
    if inertia.enabled != 0:
        numerator, denominator, energy = add_projection(numerator, denominator, energy, inertia.target[i], inertia.weight[i], x)
    if edges.enabled != 0:
        numerator, denominator, energy = add_edge_strain(edges, coords, x_curr, i, x, numerator, denominator, energy)
    if bending.enabled != 0:
        numerator, denominator, energy = add_bending(bending, i, x, numerator, denominator, energy)
    if volume_weight > wp.float64(0.0) and coords.fan_offsets[i + 1] > coords.fan_offsets[i]:
        w_vol = type(zero)(volume_weight)
        grad = volume_gradient(coords.fan_offsets, coords.fan_corners, x_curr, i, x)
        numerator += w_vol * volume_projection(x, grad, ctl.volume_lambda)
        denominator += w_vol

    x_hat = x
    if denominator > zero:
        x_hat = numerator / denominator
    step = x_hat - x
    x_hat = x + (one - s_i) * step

    # Chebyshev: x_{k+1} = omega (gamma (x_hat - x_k) + x_k - x_{k-1}) + x_{k-1}; omega = 1 is the
    # plain (under-relaxed) sweep.
    relaxed = x + type(zero)(ctl.gamma) * (x_hat - x)
    x_next[i] = type(zero)(omega) * (relaxed - xp) + xp

    if measure != 0:
        free = wp.float64(0.0)
        if s_i < one:
            free = wp.float64(1.0)
        measures[i, MEASURE_RESIDUAL] = free * wp.float64(wp.length_sq(step))
        measures[i, MEASURE_ENERGY] = wp.float64(0.5) * wp.float64(energy)


@wp.kernel
def chebyshev_schedule(
    control: wp.array(dtype=LoopControl),
    chebyshev: int,
    delay: int,
    force: int,
    omega_schedule: wp.array(dtype=wp.float64),
):
    """omega for every iteration index from the current restart point and rho, so the sweep reads
    one value instead of evaluating the recurrence.  Rewritten only at the start (``force``) and
    after a rollback changed rho and the restart point."""
    j = wp.tid()
    ctl = control[0]
    if force == 0 and ctl.action != ACTION_ROLLBACK:
        return
    omega = wp.float64(1.0)
    if chebyshev != 0 and j >= ctl.restart_iteration:
        omega = chebyshev_omega(j - ctl.restart_iteration - delay + 1, ctl.rho)
    omega_schedule[j] = omega


@wp.kernel
def reduce_measures(
    measures: wp.array2d(dtype=wp.float64),
    first_column: int,
    num_columns: int,
    partials: wp.array2d(dtype=wp.float64),
):
    """Strided partial sums of columns [first_column, first_column + num_columns): thread p adds
    rows p, p + P, p + 2P, ...  (P = len(partials)); the fixed order keeps the sums deterministic."""
    p = wp.tid()
    num_partials = partials.shape[0]
    n = measures.shape[0]
    for c in range(first_column, first_column + num_columns):
        acc = wp.float64(0.0)
        row = p
        while row < n:
            acc += measures[row, c]
            row += num_partials
        partials[p, c] = acc


@wp.func
def column_sum(partials: wp.array2d(dtype=wp.float64), column: int):
    """Sum of one column of the last reduction level, in a fixed order (one thread)."""
    total = wp.float64(0.0)
    for p in range(partials.shape[0]):
        total += partials[p, column]
    return total


@wp.kernel
def start_loop_control(
    control: wp.array(dtype=LoopControl),
    rho: wp.float64,
    gamma: wp.float64,
    stop_iteration: int,
    num_free: wp.float64,
    rest_volume: wp.float64,
):
    """Single thread: the control block at the start of a solve (a kernel rather than a copy from
    the host, so that a solve captured in a CUDA graph replays it)."""
    ctl = LoopControl()
    ctl.rho = rho
    ctl.gamma = gamma
    ctl.checkpoint_residual = wp.float64(-1.0)
    ctl.checkpoint_iteration = 0
    ctl.restart_iteration = 0
    ctl.stop_iteration = stop_iteration
    ctl.rollbacks = 0
    ctl.action = ACTION_NONE
    ctl.diagonal = wp.float64(1.0)
    ctl.num_free = num_free
    ctl.input_finite = 1
    ctl.volume_lambda = wp.float64(0.0)
    ctl.rest_volume = rest_volume
    control[0] = ctl


@wp.kernel
def finalize_check(
    iteration: int,
    partials: wp.array2d(dtype=wp.float64),
    tolerance: float,
    divergence_ratio: float,
    stall_iterations: int,
    residual_floor: float,
    control: wp.array(dtype=LoopControl),
    residual_history: wp.array(dtype=wp.float64),
    energy_history: wp.array(dtype=wp.float64),
):
    """Single thread: turn the partial sums of iteration ``iteration`` into its residual and energy
    and decide rollback / checkpoint / stop (``stall_iterations`` 0: no stall test)."""
    ctl = control[0]
    if iteration > ctl.stop_iteration:
        return
    residual2 = column_sum(partials, MEASURE_RESIDUAL)
    energy = column_sum(partials, MEASURE_ENERGY)
    ctl.action = ACTION_NONE
    residual = wp.sqrt(residual2 / wp.max(ctl.num_free, wp.float64(1.0))) / ctl.diagonal
    residual_history[iteration] = residual
    energy_history[iteration] = energy
    finite = wp.isfinite(residual) and wp.isfinite(energy)
    # The merit is the residual (the update of the un-accelerated sweep, i.e. the projective
    # energy's preconditioned gradient), not the energy itself: the pyramid projection depends on
    # the neighbours, so the iteration is not a descent on the energy and the energy may rise on
    # the way to the fixed point, while the residual of a convergent sweep shrinks.  The
    # checkpoint is the lowest-residual iterate seen, so slow growth cannot ratchet it upward, and
    # a late rollback loses nothing.
    # A single check cannot tell divergence from a transient: with edge strain, constraints
    # switching on as edges leave their band lift the residual several fold for a few iterations
    # (up to 7.4x the checkpoint's on a 100k-point elbow), and it then decays.  So a check rolls
    # back at once only on a rise no such transient reaches (``divergence_ratio``, 10 by default).
    # Short of that, an accelerated solve is read on the envelope of its residual: diverging
    # (swinging or not), stalled or ringing without converging when no check has improved on the
    # checkpoint for ``stall_iterations`` (STALL_ITERATIONS; the 100k elbow's transient is back
    # below it within 33).  Plain sweeps of a bound mesh are stable (the bind's stability probe
    # froze the vertices whose sweep grows) and may take a hundred iterations to come back below
    # the checkpoint after such a rise: they are read on the rise alone, at least tenfold.
    # Fluctuations below the round-off floor of the precision are not divergence.
    ratio = wp.float64(divergence_ratio)
    accelerated = ctl.rho > wp.float64(0.0)
    if not accelerated:
        ratio = wp.max(ratio, wp.float64(PLAIN_DIVERGENCE_RATIO))
    above_floor = residual > wp.float64(residual_floor)
    jumped = residual > ratio * ctl.checkpoint_residual
    stalled = (accelerated and stall_iterations > 0 and residual > ctl.checkpoint_residual
               and iteration - ctl.checkpoint_iteration >= stall_iterations)
    if not finite or (ctl.checkpoint_residual >= wp.float64(0.0) and above_floor and (jumped or stalled)):
        # Diverging: go back to the checkpoint and restart Chebyshev more cautiously: a ten times
        # wider gap 1 - rho (erring low is safe), or, once unaccelerated, a shorter step.  The
        # restarted solve has ``stall_iterations`` from here to improve on the checkpoint.
        ctl.action = ACTION_ROLLBACK
        ctl.rollbacks = ctl.rollbacks + 1
        ctl.restart_iteration = iteration + 1
        ctl.checkpoint_iteration = iteration
        if accelerated:
            ctl.rho = wp.float64(1.0) - wp.float64(10.0) * (wp.float64(1.0) - ctl.rho)
            if ctl.rho < wp.float64(0.5):
                ctl.rho = wp.float64(0.0)
        else:
            ctl.gamma = ctl.gamma * wp.float64(0.7)
        if ctl.rollbacks >= MAX_ROLLBACKS:
            ctl.stop_iteration = iteration
    else:
        if ctl.checkpoint_residual < wp.float64(0.0) or residual <= ctl.checkpoint_residual:
            ctl.action = ACTION_SAVE
            ctl.checkpoint_residual = residual
            ctl.checkpoint_iteration = iteration
        if residual <= wp.float64(tolerance):
            ctl.stop_iteration = iteration
    control[0] = ctl


@wp.kernel
def volume_measures(
    fan_offsets: wp.array(dtype=wp.int32),
    fan_corners: wp.array(dtype=wp.int32),
    x_curr: wp.array(dtype=Any),
    control: wp.array(dtype=LoopControl),
    iteration: int,
    measures: wp.array2d(dtype=wp.float64),
):
    """Per-vertex terms of the enclosed volume V = sum_i x_i . g_i / 3 and of sum_i |g_i|^2, with
    g_i its gradient (``volume_gradient``), at the current iterate."""
    i = wp.tid()
    if iteration > control[0].stop_iteration:
        return
    x = x_curr[i]
    grad = volume_gradient(fan_offsets, fan_corners, x_curr, i, x)
    measures[i, MEASURE_VOLUME] = wp.float64(wp.dot(x, grad))
    measures[i, MEASURE_GRAD2] = wp.float64(wp.length_sq(grad))


@wp.kernel
def finalize_volume(iteration: int, partials: wp.array2d(dtype=wp.float64), control: wp.array(dtype=LoopControl)):
    """Single thread: the multiplier of the linearised volume projection, x_i -> x_i + lambda g_i
    with lambda = (V_rest - V) / sum |g|^2, for this iteration's sweep."""
    ctl = control[0]
    if iteration > ctl.stop_iteration:
        return
    volume3 = column_sum(partials, MEASURE_VOLUME)
    grad2 = column_sum(partials, MEASURE_GRAD2)
    ctl.volume_lambda = wp.float64(0.0)
    if grad2 > wp.float64(0.0):
        ctl.volume_lambda = (ctl.rest_volume - volume3 / wp.float64(3.0)) / grad2
    control[0] = ctl


@wp.kernel
def apply_checkpoint(
    control: wp.array(dtype=LoopControl),
    x_curr: wp.array(dtype=Any),
    x_next: wp.array(dtype=Any),
    checkpoint: wp.array(dtype=Any),
):
    """After a check: save x_k as the checkpoint, or roll x_k and x_{k+1} back to it."""
    i = wp.tid()
    action = control[0].action
    if action == ACTION_SAVE:
        checkpoint[i] = x_curr[i]
    elif action == ACTION_ROLLBACK:
        x_curr[i] = checkpoint[i]
        x_next[i] = checkpoint[i]


@wp.kernel
def bounds_partials(points: wp.array(dtype=Any), lower: wp.array(dtype=wp.vec3d), upper: wp.array(dtype=wp.vec3d)):
    """Strided per-thread bounding boxes of ``points`` (merged by ``merge_bounds``)."""
    p = wp.tid()
    num_partials = lower.shape[0]
    big = wp.float64(1.0e300)
    lo = wp.vec3d(big, big, big)
    hi = wp.vec3d(-big, -big, -big)
    row = p
    while row < points.shape[0]:
        q = points[row]
        for c in range(3):
            v = wp.float64(q[c])
            lo[c] = wp.min(lo[c], v)
            hi[c] = wp.max(hi[c], v)
            if not wp.isfinite(v):  # min/max drop a NaN: make the box infinite so the input is flagged
                hi[c] = big * big
        row += num_partials
    lower[p] = lo
    upper[p] = hi


@wp.kernel
def merge_bounds(lower: wp.array(dtype=wp.vec3d), upper: wp.array(dtype=wp.vec3d),
                 merged_lower: wp.array(dtype=wp.vec3d), merged_upper: wp.array(dtype=wp.vec3d)):
    """Second level of the bounding box: strided merge of the partial boxes."""
    p = wp.tid()
    num_partials = merged_lower.shape[0]
    lo = lower[p]
    hi = upper[p]
    row = p + num_partials
    while row < lower.shape[0]:
        lo = wp.min(lo, lower[row])
        hi = wp.max(hi, upper[row])
        row += num_partials
    merged_lower[p] = lo
    merged_upper[p] = hi


@wp.kernel
def finalize_bounds(lower: wp.array(dtype=wp.vec3d), upper: wp.array(dtype=wp.vec3d), control: wp.array(dtype=LoopControl)):
    """Single thread: store the input's bounding-box diagonal (at least a tiny positive value)."""
    big = wp.float64(1.0e300)
    lo = wp.vec3d(big, big, big)
    hi = wp.vec3d(-big, -big, -big)
    for p in range(lower.shape[0]):
        for c in range(3):
            lo[c] = wp.min(lo[c], lower[p][c])
            hi[c] = wp.max(hi[c], upper[p][c])
    ctl = control[0]
    diagonal = wp.length(hi - lo)
    ctl.input_finite = 1
    if not wp.isfinite(diagonal):
        ctl.input_finite = 0
    if not wp.isfinite(diagonal) or diagonal <= wp.float64(1.0e-300):
        diagonal = wp.float64(1.0)
    ctl.diagonal = diagonal
    control[0] = ctl


@wp.kernel
def select_result(
    control: wp.array(dtype=LoopControl),
    iterations: int,
    x0: wp.array(dtype=Any),
    x1: wp.array(dtype=Any),
    x2: wp.array(dtype=Any),
    result: wp.array(dtype=Any),
):
    """result = the iterate the loop ended on, x_run with run = min(stop_iteration + 1, iterations),
    chosen on the device so the host never reads the control block to find it."""
    i = wp.tid()
    k = wp.min(control[0].stop_iteration + 1, iterations) % 3
    if k == 0:
        result[i] = x0[i]
    elif k == 1:
        result[i] = x1[i]
    else:
        result[i] = x2[i]


@wp.kernel
def initial_iterate(
    locked: wp.array(dtype=wp.uint8),
    target: wp.array(dtype=Any),
    start: wp.array(dtype=Any),
    x_prev: wp.array(dtype=Any),
    x_curr: wp.array(dtype=Any),
    checkpoint: wp.array(dtype=Any),
):
    """x_0 = x_{-1} = checkpoint = start (the input, or the inertial prediction), locked at target."""
    i = wp.tid()
    x = start[i]
    if locked[i] != wp.uint8(0):
        x = target[i]
    x_prev[i] = x
    x_curr[i] = x
    checkpoint[i] = x


def _instantiate() -> None:
    """Float32 and float64 overloads of every generic kernel, compiled as one module."""
    for scalar, vec in ((wp.float32, wp.vec3f), (wp.float64, wp.vec3d)):
        coords, terms, inertia, edges = BUNDLES[scalar]
        wp.overload(pyramid_iteration, {"coords": coords, "terms": terms, "inertia": inertia, "edges": edges,
                                        "bending": BENDING_BUNDLES[scalar],
                                        "x_prev": wp.array(dtype=vec), "x_curr": wp.array(dtype=vec),
                                        "x_next": wp.array(dtype=vec)})
        wp.overload(volume_measures, {"x_curr": wp.array(dtype=vec)})
        wp.overload(apply_checkpoint, {"x_curr": wp.array(dtype=vec), "x_next": wp.array(dtype=vec), "checkpoint": wp.array(dtype=vec)})
        wp.overload(bounds_partials, {"points": wp.array(dtype=vec)})
        wp.overload(select_result, {"x0": wp.array(dtype=vec), "x1": wp.array(dtype=vec), "x2": wp.array(dtype=vec),
                                    "result": wp.array(dtype=vec)})
        wp.overload(
            initial_iterate,
            {"target": wp.array(dtype=vec), "start": wp.array(dtype=vec), "x_prev": wp.array(dtype=vec),
             "x_curr": wp.array(dtype=vec), "checkpoint": wp.array(dtype=vec)},
        )


_instantiate()
