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
"""

from typing import Any

import warp as wp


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
    input_next: wp.array(dtype=Any),
    time_step: float,
    position: wp.array(dtype=Any),
    velocity: wp.array(dtype=Any),
    input_previous: wp.array(dtype=Any),
):
    """x_{n+1}, v_{n+1} = (x_{n+1} - x_n)/h, and this step's input becomes the previous one."""
    i = wp.tid()
    x = result[i]
    zero = x[0] - x[0]
    velocity[i] = (x - position[i]) / type(zero)(time_step)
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


def _instantiate() -> None:
    """Float32 and float64 overloads of every kernel, compiled as one module."""
    for scalar, vec in ((wp.float32, wp.vec3f), (wp.float64, wp.vec3d)):
        points = wp.array(dtype=vec)
        values = wp.array(dtype=scalar)
        wp.overload(interpolate_input, {"previous": points, "current": points, "out": points})
        wp.overload(step_targets, {"position": points, "velocity": points, "input_previous": points,
                                   "input_next": points, "inertia_weight": values, "damping_weight": values,
                                   "combined_target": points, "start": points})
        wp.overload(advance_state, {"result": points, "input_next": points, "position": points,
                                    "velocity": points, "input_previous": points})
        wp.overload(blend_follow, {"dynamic": points, "animated": points, "follow": values, "out": points})


_instantiate()
