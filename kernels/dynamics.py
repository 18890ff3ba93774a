"""Projective Dynamics time stepping about an animated input: the per-step targets and the state
update around one solve of the pyramid iteration (``kernels.pyramid``).

Backward Euler of ``m x'' = -k (x - t) - c (x' - t') + f_shape + m g`` with x' = (x_{n+1} - x_n)/h
is the minimum of the projective energy

    m/(2h^2) |x - s|^2 + c/(2h) |x - d|^2 + k/2 |x - t_{n+1}|^2 + shape terms,

    s = x_n + h v_n + h^2 g        (inertia: the momentum prediction)
    d = x_n + (t_{n+1} - t_n)      (damping about the input: no force while x moves with the input)

The first two are one per-vertex quadratic with weight m/h^2 + c/h and target their weighted mean
(``step_targets``), which the pyramid iteration's "inertia" slot takes; the attraction k is its
closeness slot.  One thread per vertex, no atomics: deterministic on every device.

``take_points`` converts collision pass 1's float32 points; ``advance_state`` also sets the state to a
frame result decided outside the step (the rollback fallback);
``measure_partials`` / ``measure_finish`` reduce the report's figures of a frame (energies, lag,
input motion, the input's bounds) into one small record, in two strided levels of a fixed order.
"""

from typing import Any

import warp as wp

#: Columns of the partial sums / maxima of ``measure_partials``.
PARTIAL_KINETIC = wp.constant(0)  # 1/2 m |v|^2
PARTIAL_RELATIVE = wp.constant(1)  # 1/2 m |v - v_input|^2 (v_input: the frame's mean input velocity)
PARTIAL_ATTRACTION = wp.constant(2)  # 1/2 k |x - t|^2
PARTIAL_INERTIA = wp.constant(3)  # 1/2 (m/h^2 + c/h) |x - s|^2 over free vertices (the last substep's s)
PARTIAL_LAG = wp.constant(4)  # max |output - t|
PARTIAL_MOTION = wp.constant(5)  # max |t - t_previous_frame|
PARTIAL_LOWER = wp.constant(6)  # 3 columns: the input's bounds
PARTIAL_UPPER = wp.constant(9)
NUM_PARTIALS = wp.constant(12)
#: Columns of the measure record.
MEASURE_KINETIC = wp.constant(0)
MEASURE_RELATIVE = wp.constant(1)
MEASURE_ATTRACTION = wp.constant(2)
MEASURE_INERTIA = wp.constant(3)
MEASURE_LAG = wp.constant(4)
MEASURE_MOTION = wp.constant(5)
MEASURE_DIAGONAL = wp.constant(6)  # of the input's bounding box
MEASURE_SIZE = wp.constant(7)


@wp.func
def as_vec3d(p: Any):
    return wp.vec3d(wp.float64(p[0]), wp.float64(p[1]), wp.float64(p[2]))


@wp.kernel
def interpolate_input(
    previous: wp.array(dtype=Any),
    current: wp.array(dtype=Any),
    fraction: float,
    out: wp.array(dtype=Any),
):
    """The input of a substep: previous + fraction (current - previous), exactly current at 1."""
    i = wp.tid()
    a = previous[i]
    if fraction >= 1.0:
        out[i] = current[i]
    else:
        out[i] = a + type(a[0])(fraction) * (current[i] - a)


@wp.kernel
def take_points(src: wp.array(dtype=wp.vec3f), out: wp.array(dtype=Any)):
    """out = src in out's float type (collision pass 1 works in float32)."""
    i = wp.tid()
    p = src[i]
    zero = out[i][0] - out[i][0]
    out[i] = type(out[i])(type(zero)(p[0]), type(zero)(p[1]), type(zero)(p[2]))


@wp.kernel
def step_targets(
    position: wp.array(dtype=Any),
    velocity: wp.array(dtype=Any),
    input_previous: wp.array(dtype=Any),
    input_next: wp.array(dtype=Any),
    inertia_weight: wp.array(dtype=Any),
    damping_weight: wp.array(dtype=Any),
    time_step: float,
    gravity: wp.vec3d,
    combined_target: wp.array(dtype=Any),
    start: wp.array(dtype=Any),
):
    """Target of the inertia + damping quadratic (weights m/h^2 and c/h) and the iteration's start
    (the momentum prediction s)."""
    i = wp.tid()
    x = position[i]
    zero = x[0] - x[0]
    h = type(zero)(time_step)
    g = type(x)(type(zero)(gravity[0]), type(zero)(gravity[1]), type(zero)(gravity[2]))
    s = x + h * velocity[i] + (h * h) * g
    d = x + (input_next[i] - input_previous[i])
    w_in = inertia_weight[i]
    w_d = damping_weight[i]
    target = s
    if w_in + w_d > zero:
        target = (w_in * s + w_d * d) / (w_in + w_d)
    combined_target[i] = target
    start[i] = s


@wp.kernel
def advance_state(
    result: wp.array(dtype=Any),
    start: wp.array(dtype=Any),
    input_next: wp.array(dtype=Any),
    time_step: float,
    position: wp.array(dtype=Any),
    velocity: wp.array(dtype=Any),
    input_previous: wp.array(dtype=Any),
):
    """The state at a result: x = result, v = (x - start) / time_step, and ``input_next`` becomes the
    previous input.  A step passes its own position as ``start`` (each thread reads it before
    writing it); a frame result decided outside the step (the rollback fallback) passes the frame's
    start and the frame time (the frame's mean velocity)."""
    i = wp.tid()
    x = result[i]
    zero = x[0] - x[0]
    velocity[i] = (x - start[i]) / type(zero)(time_step)
    position[i] = x
    input_previous[i] = input_next[i]


@wp.kernel
def blend_follow(
    dynamic: wp.array(dtype=Any),
    animated: wp.array(dtype=Any),
    follow: wp.array(dtype=Any),
    out: wp.array(dtype=Any),
):
    """The output: the animated input where follow is 1, the dynamic state where it is 0, linear
    in between (the state itself keeps its own motion)."""
    i = wp.tid()
    x = dynamic[i]
    f = follow[i]
    if f >= type(f)(1.0):
        out[i] = animated[i]
    else:
        out[i] = x + f * (animated[i] - x)


@wp.kernel
def measure_partials(
    position: wp.array(dtype=Any),
    velocity: wp.array(dtype=Any),
    frame_input: wp.array(dtype=Any),
    input_start: wp.array(dtype=Any),
    target: wp.array(dtype=Any),
    output: wp.array(dtype=Any),
    inertia_target: wp.array(dtype=Any),
    mass: wp.array(dtype=wp.float64),
    attraction: wp.array(dtype=wp.float64),
    inertia_weight: wp.array(dtype=wp.float64),
    free: wp.array(dtype=wp.uint8),
    frame_time: wp.float64,
    partials: wp.array2d(dtype=wp.float64),
):
    """Thread t: the sums and maxima of ``PARTIAL_*`` over vertices t, t + T, ... (float64): the input
    velocity from ``input_start`` to ``frame_input`` (the animation), the lag and attraction about
    ``target`` (the input after collision pass 1)."""
    t = wp.tid()
    threads = partials.shape[0]
    half = wp.float64(0.5)
    kinetic = wp.float64(0.0)
    relative = wp.float64(0.0)
    attract = wp.float64(0.0)
    inertia = wp.float64(0.0)
    lag = wp.float64(0.0)
    motion = wp.float64(0.0)
    big = wp.float64(1.0e300)
    lower = wp.vec3d(big, big, big)
    upper = -lower
    i = t
    while i < position.shape[0]:
        x = as_vec3d(position[i])
        v = as_vec3d(velocity[i])
        target_i = as_vec3d(target[i])
        moved = as_vec3d(frame_input[i]) - as_vec3d(input_start[i])
        m = mass[i]
        kinetic += half * m * wp.dot(v, v)
        r = v - moved / frame_time
        relative += half * m * wp.dot(r, r)
        attract += half * attraction[i] * wp.length_sq(x - target_i)
        if free[i] != wp.uint8(0):
            inertia += half * inertia_weight[i] * wp.length_sq(x - as_vec3d(inertia_target[i]))
        lag = wp.max(lag, wp.length(as_vec3d(output[i]) - target_i))
        motion = wp.max(motion, wp.length(moved))
        lower = wp.min(lower, target_i)
        upper = wp.max(upper, target_i)
        i += threads
    partials[t, PARTIAL_KINETIC] = kinetic
    partials[t, PARTIAL_RELATIVE] = relative
    partials[t, PARTIAL_ATTRACTION] = attract
    partials[t, PARTIAL_INERTIA] = inertia
    partials[t, PARTIAL_LAG] = lag
    partials[t, PARTIAL_MOTION] = motion
    for k in range(3):
        partials[t, PARTIAL_LOWER + k] = lower[k]
        partials[t, PARTIAL_UPPER + k] = upper[k]


@wp.kernel
def measure_finish(partials: wp.array2d(dtype=wp.float64), record: wp.array(dtype=wp.float64)):
    """Single thread: merge the partials in order into the measure record."""
    kinetic = wp.float64(0.0)
    relative = wp.float64(0.0)
    attract = wp.float64(0.0)
    inertia = wp.float64(0.0)
    lag = wp.float64(0.0)
    motion = wp.float64(0.0)
    big = wp.float64(1.0e300)
    lower = wp.vec3d(big, big, big)
    upper = -lower
    for t in range(partials.shape[0]):
        kinetic += partials[t, PARTIAL_KINETIC]
        relative += partials[t, PARTIAL_RELATIVE]
        attract += partials[t, PARTIAL_ATTRACTION]
        inertia += partials[t, PARTIAL_INERTIA]
        lag = wp.max(lag, partials[t, PARTIAL_LAG])
        motion = wp.max(motion, partials[t, PARTIAL_MOTION])
        lower = wp.min(lower, wp.vec3d(partials[t, PARTIAL_LOWER], partials[t, PARTIAL_LOWER + 1], partials[t, PARTIAL_LOWER + 2]))
        upper = wp.max(upper, wp.vec3d(partials[t, PARTIAL_UPPER], partials[t, PARTIAL_UPPER + 1], partials[t, PARTIAL_UPPER + 2]))
    record[MEASURE_KINETIC] = kinetic
    record[MEASURE_RELATIVE] = relative
    record[MEASURE_ATTRACTION] = attract
    record[MEASURE_INERTIA] = inertia
    record[MEASURE_LAG] = lag
    record[MEASURE_MOTION] = motion
    record[MEASURE_DIAGONAL] = wp.length(upper - lower)


def _instantiate() -> None:
    """Float32 and float64 overloads of every kernel, compiled as one module."""
    for scalar, vec in ((wp.float32, wp.vec3f), (wp.float64, wp.vec3d)):
        points = wp.array(dtype=vec)
        values = wp.array(dtype=scalar)
        wp.overload(interpolate_input, {"previous": points, "current": points, "out": points})
        wp.overload(step_targets, {"position": points, "velocity": points, "input_previous": points,
                                   "input_next": points, "inertia_weight": values, "damping_weight": values,
                                   "combined_target": points, "start": points})
        wp.overload(advance_state, {"result": points, "start": points, "input_next": points, "position": points,
                                    "velocity": points, "input_previous": points})
        wp.overload(blend_follow, {"dynamic": points, "animated": points, "follow": values, "out": points})
        wp.overload(measure_partials, {"position": points, "velocity": points, "frame_input": points,
                                       "input_start": points, "target": points, "output": points,
                                       "inertia_target": points})
        wp.overload(take_points, {"out": points})


_instantiate()
