"""The sweep's launch: which specialisation of ``kernels.pyramid.pyramid_iteration`` a solver's terms
need (``kernels.pyramid.SweepVariant``), the bending bundle of the path its hinges take, and the
launches of one sweep.

The bending term takes one of two paths (``kernels/bending.py``), chosen per solver by the
``hinge_gather`` setting, that give the same sums: ``hinge_projections`` projects each hinge once
before the sweep (``separate``, what ``auto`` takes on every device), or each vertex projects its own
hinges in the sweep (``in_sweep``: no moves written and read back and no launch, but four times the
hinge arithmetic; measured slower on the CPU and on an H100, benchmarks/RESULTS.md).
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ..kernels import bending as KB
from ..kernels import pyramid as K
from ..launch import launch_vertices


def hinge_gather_path(setting: str) -> str:
    """The bending path for the ``hinge_gather`` setting: ``"in_sweep"`` or ``"separate"`` as set,
    ``"separate"`` for ``"auto"`` on every device (the faster wherever it was measured)."""
    return "separate" if setting == "auto" else setting


def bending_bundle(model, hinges, path: str, device):
    """The bending term's bundle over ``hinges`` for ``path`` (one-slot placeholders for the arrays the
    other path reads, and for all of them without hinges); its weights come with the weight set."""
    n, dtype = model.num_points, model.numpy_dtype
    count = hinges.count if hinges is not None else 0
    slots = len(hinges.hinge) if count else 0
    separate, gathered = count and path == "separate", count and path == "in_sweep"
    bundle = KB.BENDING_BUNDLES[model.scalar]()
    with wp.ScopedDevice(device):
        bundle.offsets = wp.array(hinges.offsets if hinges is not None else np.zeros(n + 1, np.int32), dtype=wp.int32)
        bundle.vertices = wp.array(hinges.vertices if count else np.zeros((1, 4), np.int32), dtype=wp.vec4i)
        rest_angle = hinges.rest_angle if count else np.zeros(1)
        bundle.rest_angle = wp.array(rest_angle.astype(dtype), dtype=model.scalar)
        bundle.weight, bundle.band_low, bundle.band_high = (wp.zeros(len(rest_angle), dtype=model.scalar) for _ in range(3))
        bundle.vertex_weight = wp.zeros(n, dtype=model.scalar)
        bundle.corner_slot = wp.array(hinges.corner_slot if separate else np.zeros(4, np.int32), dtype=wp.int32)
        bundle.slot_weight = wp.zeros(slots if separate else 1, dtype=model.scalar)
        bundle.moves = wp.zeros(slots if separate else 1, dtype=model.vec3)
        bundle.slot_corner = wp.zeros(slots if gathered else 1, dtype=wp.int32)
        if gathered:  # the inverse of the corner slots, on the device: no per-slot pass on the host
            corner_slot = wp.array(hinges.corner_slot, dtype=wp.int32, copy=False)
            wp.launch(KB.slot_corners, dim=len(hinges.corner_slot), inputs=[corner_slot, bundle.slot_corner])
    return bundle


def slot_hinge_codes(bundle, hinges, path: str, device) -> tuple[wp.array, int]:
    """Each bending slot's hinge on ``device`` as ``(codes, shift)``, the hinge of slot s being
    ``codes[s] >> shift``: the gathered path's ``slot_corner`` (4 h + corner), else the slot list
    ``Hinges.hinge`` (the same memory on the CPU)."""
    if path == "in_sweep":
        return bundle.slot_corner, 2
    return wp.array(hinges.hinge, dtype=wp.int32, device=device, copy=False), 0


def vertex_hinge_weights(bundle, slot_codes: tuple[wp.array, int], hinges, hinge_weight: np.ndarray,
                         device) -> np.ndarray:
    """Per vertex, the sum of its slots' hinge weights (float64, added in slot order) for per-hinge
    ``hinge_weight``, summed on ``device`` (``kernels.bending.slot_weight_sum``) with no per-slot
    array on the host."""
    n = len(hinges.offsets) - 1
    codes, shift = slot_codes
    with wp.ScopedDevice(device):
        weight = wp.array(np.ascontiguousarray(hinge_weight, dtype=np.float64), dtype=wp.float64, copy=False)
        sums = wp.empty(max(n, 1), dtype=wp.float64)
        launch_vertices(KB.slot_weight_sum, n, [], [bundle.offsets, codes, shift, weight, sums], device)
    return sums.numpy()[:n]


def upload_slot_weights(bundle, hinge_weight: np.ndarray, device) -> None:
    """The separate path's per-slot weights (each its hinge's), set on ``device`` from the per-hinge
    ``hinge_weight`` (``kernels.bending.hinge_slot_weights``)."""
    with wp.ScopedDevice(device):
        weight = wp.array(np.ascontiguousarray(hinge_weight, dtype=np.float64), dtype=wp.float64, copy=False)
        wp.launch(KB.hinge_slot_weights, dim=4 * len(hinge_weight), inputs=[bundle.corner_slot, weight, bundle.slot_weight])


def sweep_variant(solver, volume: bool, residual: bool) -> K.SweepVariant:
    """The sweep of ``solver``'s uploaded terms (volume and the residual's store as the launch needs)."""
    return K.SweepVariant(inertia=solver.uses_inertia, edges=solver.uses_edges,
                          bending=solver.hinge_gather if solver.uses_bending else "off", volume=volume,
                          residual=residual)


def load_sweep_kernels(solver, residual: bool) -> None:
    """Load the sweep variants a solve of ``solver`` launches (with the residual's store too when
    ``residual``), so that none is built or loaded inside a graph capture: drivers before CUDA 12.3
    cannot load a module there, and a first build would be timed as the first frame's solve."""
    volume = solver.volume_weight > 0.0
    for store in sorted({False, residual}):
        wp.load_module(K.sweep_kernel(sweep_variant(solver, volume, store)).module, device=solver.device)


def launch_sweep(solver, iteration: int, terms, inertia, edges, volume_weight: float, x_prev: wp.array,
                 x_curr: wp.array, x_next: wp.array, measure: bool, residuals: wp.array | None) -> None:
    """One sweep of ``solver`` from ``x_curr`` into ``x_next`` over the bundles ``terms``, ``inertia``
    and ``edges`` (the solve's or a probe's): on the separate bending path the hinge projections
    first, then the sweep's variant; ``volume_weight`` 0 leaves the volume term out, ``residuals``
    (None: not stored) receives the sweep's residual for the two-level correction."""
    variant = sweep_variant(solver, volume_weight > 0.0, residuals is not None)
    if variant.bending == "separate":
        launch_vertices(KB.hinge_projections, solver.hinges.count, [], [solver._bending, x_curr], solver.device)
    launch_vertices(K.sweep_kernel(variant), solver.model.num_points, [iteration],
                    [solver._coords, terms, inertia, edges, solver._bending, wp.float64(volume_weight),
                     solver._volume_origin, solver._omega, x_prev, x_curr, x_next, solver._control, int(measure),
                     solver._measures, solver._coarse_residuals if residuals is None else residuals], solver.device)
