"""``height_mode = "auto"``: choose a mesh's height mode at bind from a synthetic bend.

Absolute heights (StretchMesh's default) keep skin best on the usd-wg characters whose rings are
fine and round (CesiumMan, the Elephant, RiggedFigure: strain halved, little shrinkage), but on a
coarse tube of long thin triangles (RiggedSimple: 96 welded vertices in three rings along a 9-unit
arm, 2 units across) the absolute iteration has no consistent solution once the tube bends: the skin
collapses (strain 0.83 against the input's 0.017) and the residual cycles at 1e-2.  Scale-safe heights settle there but stretch RiggedFigure twice as much as absolute ones.
The difference shows before any animation is read: bend the rest mesh like a joint (its longest
axis, a smoothstep blend over a fifth of it, as linear blend skinning blends a hinge) and solve it
with absolute heights.  Where the result is more strained than the bend itself, or does not settle,
the mesh takes scale-safe heights (the probe's figures on the usd-wg characters:
benchmarks/RESULTS.md).

The choice is per mesh, not per vertex: frames solved with mixed heights collapse worse than either
mode alone.  The solver still takes a per-vertex mask (``PyramidSolver.set_scale_safe``), which is
how the choice reaches the kernel.
"""

from __future__ import annotations

import contextlib
import dataclasses

import numpy as np

#: Bend angle (radians) and the fraction of the longest axis the hinge blends over.
PROBE_ANGLE = 0.8
PROBE_BLEND = 0.2
#: Absolute heights fail the probe when they leave the skin this many times more strained than
#: the probe pose itself (the characters that keep them stay below 1; a collapsing tube is far above).
MAX_STRAIN_RATIO = 2.0
#: ... or when the probe solve does not settle to this residual (a frame of the command settles by
#: the same bound: ``app/settle.py``).
SETTLE_RESIDUAL = 1e-3


def bend_pose(rest: np.ndarray, angle: float = PROBE_ANGLE, blend: float = PROBE_BLEND) -> np.ndarray:
    """The rest mesh bent by ``angle`` about its middle: the half beyond the middle of its longest
    axis turns about the axis of least extent, blended in like a skinned hinge."""
    rest = np.asarray(rest, dtype=np.float64)
    lo, hi = rest.min(axis=0), rest.max(axis=0)
    extent = hi - lo
    along = int(np.argmax(extent))
    others = [a for a in range(3) if a != along]
    toward = max(others, key=lambda a: extent[a])  # the bend moves points toward the wider side
    centre = 0.5 * (lo + hi)
    s = (rest[:, along] - centre[along]) / max(extent[along], np.finfo(np.float64).tiny)
    w = np.clip(s / blend + 0.5, 0.0, 1.0)
    w = w * w * (3.0 - 2.0 * w)
    rotation = np.eye(3)
    c, sn = np.cos(angle), np.sin(angle)
    rotation[along, along], rotation[along, toward] = c, -sn
    rotation[toward, along], rotation[toward, toward] = sn, c
    turned = (rest - centre) @ rotation.T + centre
    return (1.0 - w)[:, None] * rest + w[:, None] * turned


def _slot_edges(model, slots: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The two ends and the rest length of each of ``slots``."""
    return (model.ring_owner[slots], model.topology.ring_neighbors[slots].astype(np.int64),
            model.edge_rest_length[slots])


def _strain_rms(points: np.ndarray, owner: np.ndarray, neighbor: np.ndarray, rest_length: np.ndarray) -> float:
    """RMS of ``|len / len_rest - 1|`` over the slots of those ends and rest lengths."""
    strain = np.linalg.norm(points[neighbor] - points[owner], axis=1) / rest_length - 1.0
    return float(np.sqrt(np.mean(strain * strain))) if strain.size else 0.0


def free_slots(model) -> np.ndarray:
    """The ring slots of the model's free vertices that have a rest length (the strain's slots)."""
    return np.flatnonzero((model.edge_rest_length > 0) & ~model.coords.frozen[model.ring_owner])


def strain_sample(model, size: int = 16384) -> np.ndarray:
    """A fixed random subset of at most ``size`` free ring slots: enough to tell a collapsed skin
    (strain several times its input's) from a settled one at any mesh size, for a per-frame cost
    that does not grow with the mesh."""
    slots = free_slots(model)
    if slots.size <= size:
        return slots
    return np.sort(np.random.default_rng(7).choice(slots, size=size, replace=False))


def absolute_heights_fail(solver, weights, step=None) -> tuple[bool, dict]:
    """Solve the bend probe quasi-statically with absolute heights and ``weights`` (the config's,
    no painted maps); True when the mesh should take scale-safe heights, with the probe's figures.
    ``step``: called with a line naming each part (the rho probe where the solve measures one, the
    solve), a context manager around it (``Deformer`` times them)."""
    import warp as wp

    from .probes import RHO_PROBE_ITERATIONS, RHO_VERIFY_ATTEMPTS
    from .state import SolverControl, SolverState

    step = step or (lambda description: contextlib.nullcontext())
    model = solver.model
    n = model.num_points
    weights = dataclasses.replace(weights, inertia=None)
    solver.set_scale_safe(np.zeros(n, dtype=bool))
    if solver.measures_rho:
        # The solve's own rho probe, run first so that it is timed apart (the solve finds it cached).
        with step(f"rho probe of {n} vertices (Chebyshev's spectral radius: {RHO_PROBE_ITERATIONS} sweeps, "
                  f"then up to {RHO_VERIFY_ATTEMPTS} accelerated checks)"):
            solver.set_weights(weights)
            solver.probes.estimate_rho()
    with step(f"height probe of {n} vertices (one solve of a bent rest pose: absolute or scale-safe heights)"):
        pose = bend_pose(model.rest_points)
        target = wp.array(pose.astype(model.numpy_dtype), dtype=model.vec3, device=solver.device)
        result = SolverState(wp.clone(target))
        solver.step(result, result, SolverControl(target, weights))
        stats = solver.collect_stats()
        out = result.points.numpy().astype(np.float64)
    return _heights_fail(model, pose, out, stats)


def _heights_fail(model, pose: np.ndarray, out: np.ndarray, stats) -> tuple[bool, dict]:
    edges = _slot_edges(model, free_slots(model))
    probe = {
        "input_strain": _strain_rms(pose, *edges),
        "absolute_strain": _strain_rms(out, *edges),
        "residual": float(stats.final_residual) if stats.residual_history.size else 0.0,
        "rollbacks": int(stats.rollbacks),
    }
    unsettled = probe["rollbacks"] > 0 or not (probe["residual"] <= SETTLE_RESIDUAL)
    fails = unsettled or probe["absolute_strain"] > MAX_STRAIN_RATIO * max(probe["input_strain"], 1e-12)
    return bool(fails), probe
