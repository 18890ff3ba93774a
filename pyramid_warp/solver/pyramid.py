"""The projective constraint solver: composes the constraints and launches the iteration loop
(captured in a CUDA graph on CUDA devices) over its own scratch buffers.

Precompute (``PyramidSolver.__init__``, ``set_weights``) is kept apart from the solve, whose one
entry point is ``PyramidSolver.step(state_in, state_out, control, contacts)``: the caller owns the
states and the control's arrays, painted weights are turned into per-vertex device arrays once per
weight set, and the loop itself only launches kernels.  The bind-time probes that run this loop
toward the rest pose (the rho estimate, the unstable vertices) are ``solver/probes.py``'s.
"""

from __future__ import annotations

import time

import numpy as np
import warp as wp

from ..core.hinges import Hinges, build_hinges
from ..core.model import Model
from ..core.validation import report_non_finite
from ..kernels import bending as KB
from ..kernels import loop_control as KL
from ..kernels import pyramid as K
from ..launch import launch, launch_blocks, launch_tiled, reduction_block_dim, reduction_layout, zeros
from ..settings import SolverConfig
from .coarse import CoarseCorrection
from .probes import RHO_PROBE_ITERATIONS, SweepProbes
from .sweep import (bending_bundle, hinge_arrays, launch_sweep, load_sweep_kernels, spread_slot_weights,
                    vertex_hinge_weights)
from .state import SolverControl, SolverState, SolveStats, StepRecord
from .weights import ConstraintWeights

#: Relative residual below which growth is round-off noise, not divergence.
RESIDUAL_FLOOR = {"float32": 1e-6, "float64": 1e-14}
#: A hinge's bending weight is ``bending_weight`` times its angle sensitivity relative to the mesh's
#: median hinge (thin triangles turn fast, so their angle needs a stronger pull for the same
#: displacement), at most this many times: enough for the sliver strips of box proxies
#: (RiggedFigure's shoulders), bounded so that a near-degenerate hinge cannot stiffen the sweep.
BENDING_SENSITIVITY_CAP = 30.0
#: The bending band's dead band, in ulps of pi of the solve's float type: an angle is measured to a
#: few ulps of its size, so a change that small is round-off, not a bend to undo.
BENDING_DEAD_BAND_ULPS = 16.0


def restoring_share(weights: ConstraintWeights, sweep_weight: np.ndarray) -> float:
    """How fast the sweep pulls a rigid translation of the result back: RMS over the free vertices of
    the share of each vertex's weight that pulls toward a fixed point (attraction, inertia).

    Every shape term (pyramid, edge strain, bending, volume) moves with a translation, so the
    un-accelerated update of a result translated by c is c times that share at each vertex: the
    residual r of such an error is ``restoring_share * |c|``.  The slowest modes of the sweep are
    of this kind (the skin sliding against its weak attraction), and once they dominate, the
    distance to the fixed point is r / restoring_share, whichever solver ran.  ``sweep_weight`` is
    each vertex's sum of weights, the global step's denominator."""
    free = (weights.stiffness < 1.0) & (weights.locked == 0) & (sweep_weight > 0.0)
    if not free.any():
        return 0.0
    pull = weights.attract + (weights.inertia if weights.inertia is not None else 0.0)
    return float(np.sqrt(np.mean((pull[free] / sweep_weight[free]) ** 2)))


class PyramidSolver:
    """Local/global pyramid-coordinate solver for one bound mesh on one device."""

    def __init__(self, model: Model, config: SolverConfig, hinges: Hinges | None = None):
        """``hinges``: the mesh's hinges when already built (by another solver of the same rest mesh,
        e.g. the bind's stability probe); built here when the bending term needs them."""
        config.validate()
        self.model = model
        self.config = config
        self.device = wp.get_device(model.device)
        n = model.num_points
        vec3, scalar = model.vec3, model.scalar
        device = self.device
        # The per-vertex buffers (zeros: on the CPU in NumPy's memory, ``launch.zeros``).
        self._x = [zeros(n, vec3, device) for _ in range(3)]
        self._checkpoint = zeros(n, vec3, device)
        self._pyramid_w, self._attract_w, self._stiffness = (zeros(n, scalar, device) for _ in range(3))
        self._locked, self._scale_safe = zeros(n, wp.uint8, device), zeros(n, wp.uint8, device)
        self._inertia_w = zeros(n, scalar, device)
        self._edge_w = zeros(max(len(model.topology.ring_neighbors), 1), scalar, device)
        # The sweep's and ``volume_measures``' blocks (``launch_blocks``) store their partial sums here,
        # one row a block, which the one-block finalising kernels add up.  On the CPU, unless Warp runs
        # CPU blocks of many threads, a block is one thread: a row is a vertex's values, added in
        # vertex order by one thread, which streams them from memory fastest.
        self._block_dim = reduction_block_dim(device)
        self._partials = zeros((-(-max(n, 1) // self._block_dim), KL.NUM_MEASURES), wp.float64, device)
        with wp.ScopedDevice(self.device):
            blocks, _ = reduction_layout(n, self.device)
            self._bounds = tuple(wp.zeros(blocks, dtype=wp.vec3d) for _ in range(2))
            self._control = wp.zeros(1, dtype=KL.LoopControl)
            self._residuals = wp.zeros(max(config.iterations, 1), dtype=wp.float64)
            self._energies = wp.zeros(max(config.iterations, 1), dtype=wp.float64)
            self._omega = wp.ones(max(config.iterations, RHO_PROBE_ITERATIONS, 1), dtype=wp.float64)
        # Host mirrors of what the stats read: the arrays themselves on the CPU, pinned copies
        # filled by asynchronous device-to-host copies at the end of a launch on CUDA.
        if self.device.is_cuda:
            self._control_host, self._residuals_host, self._energies_host = (
                wp.empty(a.shape, dtype=a.dtype, device="cpu", pinned=True)
                for a in (self._control, self._residuals, self._energies))
            self._mirrors = [(self._control_host, self._control), (self._residuals_host, self._residuals),
                             (self._energies_host, self._energies)]
        else:
            self._control_host, self._residuals_host, self._energies_host = self._control, self._residuals, self._energies
            self._mirrors = []
        #: The mesh's hinges for the bending term (None when ``bending_weight`` is 0).
        if config.bending_weight <= 0.0:
            hinges = None
        elif hinges is None:
            topology = model.topology
            hinges = build_hinges(topology.face_vertex_counts, topology.face_vertex_indices, model.rest_points,
                                  str(self.device))
        self.hinges = hinges
        self._bending = bending_bundle(model, hinges, self.device)
        self._slot_hinges = hinge_arrays(model, hinges, self.device)[4] if hinges is not None else None
        # The per-vertex hinge weight sums of the last bending weights asked for: (weights, sums).
        self._vertex_bending: tuple[np.ndarray, np.ndarray] | None = None
        self._bending_weights: np.ndarray | None = None
        # The solve's bundles point at each step's control arrays; until the first step, and for the
        # inertial prediction of weights without inertia (never read then), at the rest pose.
        rest = model.rest_points_device
        self._coords, self._terms, self._inertia, self._edges = self._bundles(rest, rest)
        self._weights: ConstraintWeights | None = None
        self._num_free = 0.0
        self._restoring_share = 0.0
        self._step_target = rest  # the input of the last step (named on a non-finite error)
        self._coarse_cache: dict[tuple, CoarseCorrection] = {}
        self._coarse: CoarseCorrection | None = None
        self._coarse_residuals = wp.zeros(1, dtype=wp.vec3d, device=self.device)  # unread without a correction
        self._graphs: dict[tuple, object] = {}
        self.scale_safe = np.zeros(n, dtype=bool)
        # Volume preservation needs an enclosed volume: on an open mesh the triangle-fan volume
        # measures nothing physical, so the term stays off there.
        self.volume_weight = config.volume_weight if n and not model.topology.is_boundary.any() else 0.0
        # The enclosed volume is summed about this vertex's current position: the one nearest the
        # rest pose's mean, in the middle of the mesh whatever its pose (a rest-pose quantity, found
        # once per model).
        if "volume_origin" not in model.derived:
            rest_points = model.rest_points
            model.derived["volume_origin"] = (
                int(np.argmin(np.linalg.norm(rest_points - rest_points.mean(axis=0), axis=1))) if n else 0)
        self._volume_origin = model.derived["volume_origin"]
        self.set_scale_safe(np.full(n, config.height_mode == "scale_safe"))
        #: The bind-time probes on this solver's loop: the rho estimate, the unstable vertices.
        self.probes = SweepProbes(self)

    # ------------------------------------------------------------------ precompute
    def _bundles(self, target: wp.array, inertia_target: wp.array) -> tuple:
        """The sweep's struct bundles over this solver's buffers, toward ``target`` (and
        ``inertia_target``); which of them the sweep reads follows :meth:`set_weights`."""
        model, cfg = self.model, self.config
        coords_type, terms_type, inertia_type, edges_type = K.BUNDLES[model.scalar]
        coords = coords_type()
        coords.ring_offsets, coords.ring_neighbors = model.ring_offsets, model.ring_neighbors
        coords.mvc_weights, coords.slopes, coords.heights = model.mvc_weights, model.slopes, model.heights
        coords.scale_safe = self._scale_safe
        coords.volume_offsets, coords.volume_corners, coords.volume_weights = (model.volume_offsets, model.volume_corners,
                                                                               model.volume_weights)
        terms = terms_type()
        terms.pyramid_weight, terms.attract_weight, terms.stiffness = self._pyramid_w, self._attract_w, self._stiffness
        terms.locked, terms.target = self._locked, target
        inertia = inertia_type()
        inertia.weight, inertia.target = self._inertia_w, inertia_target
        edges = edges_type()
        edges.weight, edges.rest_length = self._edge_w, model.edge_rest_length_device
        edges.strain_min, edges.strain_max = cfg.edge_strain_min, cfg.edge_strain_max
        return coords, terms, inertia, edges

    def bending_weights(self) -> np.ndarray | None:
        """Per-hinge weights of the bending term from the config (None when it is off or the mesh
        has no interior edge): ``bending_weight`` times each hinge's angle sensitivity, capped at
        ``BENDING_SENSITIVITY_CAP``, times its share of the bend it measures (``Hinges.share``)."""
        if self.hinges is None or not self.hinges.count:
            return None
        if self._bending_weights is None:  # fixed per solver: one array (read-only), whose vertex sums are kept
            weights = self.config.bending_weight * np.minimum(self.hinges.sensitivity, BENDING_SENSITIVITY_CAP)
            weights *= self.hinges.share
            weights.setflags(write=False)
            self._bending_weights = weights
        return self._bending_weights

    def set_weights(self, weights: ConstraintWeights) -> None:
        """Upload per-vertex constraint weights (no-op for the weights already uploaded)."""
        if weights is self._weights:
            return
        dtype = self.model.numpy_dtype
        self._pyramid_w.assign(weights.pyramid.astype(dtype))
        self._attract_w.assign(weights.attract.astype(dtype))
        self._stiffness.assign(weights.stiffness.astype(dtype))
        self._locked.assign(weights.locked.astype(np.uint8))
        if weights.inertia is not None:
            self._inertia_w.assign(weights.inertia.astype(dtype))
        if weights.edge is not None:
            self._edge_w.assign(weights.edge.astype(dtype))
        if weights.bending is not None:
            if self.hinges is None or len(weights.bending) != self.hinges.count:
                raise ValueError("bending weights need one value per hinge (PyramidSolver.bending_weights)")
            self._bending.weight.assign(weights.bending.astype(dtype))
            spread_slot_weights(self._bending, self.hinges.count, self.device)
            self._bending.vertex_weight.assign(self._vertex_bending_weight(weights.bending).astype(dtype))
        self._weights = weights
        self._num_free = float(np.count_nonzero((weights.stiffness < 1.0) & (weights.locked == 0)))
        self._restoring_share = restoring_share(weights, self._sweep_weight(weights))

    def coarse_correction(self) -> CoarseCorrection:
        """The two-level correction of the uploaded weights (``solver/coarse.py``), built on first use
        and cached per weight set and height mode."""
        key = (self._weights.signature, self._scale_safe_key)
        if key not in self._coarse_cache:
            weights = self._weights
            sweep_weight = self._sweep_weight(weights)
            free = (weights.stiffness < 1.0) & (weights.locked == 0) & (sweep_weight > 0.0)
            self._coarse_cache[key] = CoarseCorrection(self, free, sweep_weight)
        return self._coarse_cache[key]

    def _sweep_weight(self, weights: ConstraintWeights) -> np.ndarray:
        """Each vertex's sum of constraint weights, the global step's denominator (as
        the sweep, ``kernels.pyramid.pyramid_iteration``, adds them up)."""
        model = self.model
        n = model.num_points
        total = weights.pyramid + weights.attract
        if weights.inertia is not None:
            total = total + weights.inertia
        if weights.edge is not None:
            total = total + np.bincount(model.ring_owner, weights=weights.edge, minlength=n)
        if weights.bending is not None:
            total = total + self._vertex_bending_weight(weights.bending)
        if self.volume_weight > 0.0:
            total = total + self.volume_weight * (np.bincount(model.topology.face_vertex_indices, minlength=n) > 0)
        return total

    def _vertex_bending_weight(self, bending: np.ndarray) -> np.ndarray:
        """Per vertex, the sum of its hinge slots' weights for per-hinge ``bending`` weights, summed on
        the device (``solver/sweep.py``); kept for the weights last asked for."""
        if self._vertex_bending is None or self._vertex_bending[0] is not bending:
            self._vertex_bending = (bending, vertex_hinge_weights(self._bending, self._slot_hinges, self.hinges,
                                                                   bending, self.device))
        return self._vertex_bending[1]

    def set_scale_safe(self, mask: np.ndarray) -> None:
        """Which vertices rebuild their height from scale-safe slopes (the rest use the absolute
        height); the automatic rho is re-estimated for a new set."""
        self.scale_safe = np.asarray(mask, dtype=bool).copy()
        self._scale_safe.assign(self.scale_safe.astype(np.uint8))
        self._scale_safe_key = hash(self.scale_safe.tobytes())

    @property
    def weights(self) -> ConstraintWeights | None:
        """The weights uploaded last (None before :meth:`set_weights`)."""
        return self._weights

    @property
    def measures_rho(self) -> bool:
        """Whether a step runs the automatic rho probe (``probes.estimate_rho``) for new weights."""
        cfg = self.config
        return cfg.solver == "chebyshev" and cfg.iterations > cfg.chebyshev_delay and cfg.rho <= 0.0

    @property
    def restoring_share(self) -> float:
        """:func:`restoring_share` of the uploaded weights (0 before :meth:`set_weights`): the remaining
        estimate's rate is never faster than 1 minus this."""
        return self._restoring_share

    @property
    def stops_early(self) -> bool:
        """Whether a solve can stop before its cap: a tolerance, or an accuracy target with a restoring
        share for the remaining estimate (``kernels.loop_control.remaining_estimate``)."""
        cfg = self.config
        return cfg.check_interval > 0 and (cfg.tolerance > 0.0 or (cfg.accuracy > 0.0 and self._restoring_share > 0.0))

    @property
    def uses_edges(self) -> bool:
        return self._weights is not None and self._weights.edge is not None

    @property
    def uses_inertia(self) -> bool:
        return self._weights is not None and self._weights.inertia is not None

    @property
    def uses_bending(self) -> bool:
        return self._weights is not None and self._weights.bending is not None

    # ------------------------------------------------------------------ solve
    def step(self, state_in: SolverState, state_out: SolverState, control: SolverControl, contacts=None,
             record: StepRecord | None = None) -> None:
        """Enqueue one solve on the device without waiting for it, the solver's one entry point: from
        ``state_in.points`` toward the constraints of ``control``, collision pass 2 after every
        iteration when ``contacts`` is given, the result into ``state_out.points``, and the copies of
        the control block and the check histories to host mirrors (pinned on CUDA).
        :meth:`collect_stats` reads them once the device is done.  The caller owns the states and the
        control's arrays (keep them alive and unchanged until the device is done); ``state_out`` may
        be ``state_in``.  On CUDA each new set of arrays captures a graph of its own: step with the
        same arrays every frame.  Raises ``ValueError`` for an array that is not of the solver's
        vertex count, precision and device, and for weights with inertia but no
        ``control.inertia_target``.  With ``record`` (:meth:`new_step_record`) the records are copied
        there instead of to the mirrors, and :meth:`collect_stats` reads them from it, after this
        solver has stepped again.  A step's device work (its copies) ends where ``record.event`` is
        recorded by the caller."""
        inertia_target = control.inertia_target
        if control.weights.inertia is not None and inertia_target is None:
            raise ValueError("weights with inertia need control.inertia_target (the inertial prediction)")
        for name, points in (("state_in.points", state_in.points), ("state_out.points", state_out.points),
                             ("control.target", control.target), ("control.inertia_target", inertia_target)):
            if points is not None:
                self._check_points(name, points)
        self.set_weights(control.weights)
        self._terms.target = control.target
        self._inertia.target = self.model.rest_points_device if inertia_target is None else inertia_target
        self._step_target = control.target
        cfg = self.config
        self._began = time.perf_counter()
        self._rho = 0.0
        if cfg.solver == "chebyshev" and cfg.iterations > cfg.chebyshev_delay:
            self._rho = cfg.rho if cfg.rho > 0.0 else self.probes.estimate_rho()
        coarse = self.coarse_correction() if cfg.coarse_correction and cfg.iterations >= cfg.coarse_interval else None
        self._coarse = coarse if coarse is not None and coarse.active else None
        self._launch_solve(control.target, state_in.points, state_out.points, contacts)
        if record is None:
            for host, device in self._mirrors:
                wp.copy(host, device)
            return
        for host, device in zip(record.host, self.records):
            wp.copy(host, device)
        record.began, record.rho = self._began, self._rho

    def new_step_record(self) -> StepRecord:
        """Buffers for one step's stats apart from the solver's mirrors (see :meth:`step`): one per
        step a caller has in flight."""
        host = tuple(wp.empty(a.shape, dtype=a.dtype, device="cpu", pinned=self.device.is_cuda) for a in self.records)
        return StepRecord(host, event=wp.Event(self.device) if self.device.is_cuda else None)

    def _check_points(self, name: str, points: wp.array) -> None:
        """``ValueError`` unless ``points`` is a vec3 array of the solver's vertex count, float type and
        device (a captured graph holds the addresses of the arrays it was captured with, and reads
        and writes as many vertices as the solver has)."""
        model = self.model
        if not (isinstance(points, wp.array) and points.dtype == model.vec3 and points.shape == (model.num_points,)
                and points.device == self.device):
            found = (f"{points.dtype.__name__} of shape {points.shape} on {points.device}" if isinstance(points, wp.array)
                     else type(points).__name__)
            raise ValueError(f"{name} must be a wp.array of {model.num_points} {model.vec3.__name__} on {self.device}, "
                             f"got {found}")

    @property
    def records(self) -> tuple[wp.array, wp.array, wp.array]:
        """The device arrays a step's stats are read from (the control block, the residual and energy
        histories), rewritten by every step: a caller that enqueues several steps before reading
        copies them per step and passes the host copies to :meth:`collect_stats`."""
        return self._control, self._residuals, self._energies

    def collect_stats(self, records: tuple | StepRecord | None = None) -> SolveStats:
        """The stats of the last :meth:`step`, from the host mirrors (or from host copies of
        another step's ``records``, waiting for the device; or from a :class:`StepRecord`, waiting
        for its event only).  Raises ``ValueError`` naming the vertex for non-finite input (of the
        last step's target: a caller reading an earlier step checks ``StepRecord.input_finite``
        first)."""
        cfg = self.config
        began, rho = self._began, self._rho
        if isinstance(records, StepRecord):
            records.wait()
            began, rho = records.began, records.rho
            records = records.host
        else:
            wp.synchronize_device(self.device)
        control_host, residuals_host, energies_host = records or (self._control_host, self._residuals_host,
                                                                   self._energies_host)
        control = control_host.numpy()[0]
        if not control["input_finite"]:
            report_non_finite(self._step_target.numpy(), "input points")
        run = min(int(control["stop_iteration"]) + 1, cfg.iterations)
        checks = self._check_iterations(cfg.iterations)
        checks = checks[checks < run]
        residuals = residuals_host.numpy()[checks] if checks.size else np.zeros(0)
        measured = residuals.size and self._restoring_share > 0.0 and control["remaining_estimate"] >= 0.0
        estimate = float(control["remaining_estimate"]) if measured else float("nan")
        converged = bool(residuals.size and ((cfg.tolerance > 0.0 and residuals[-1] <= cfg.tolerance)
                                             or (cfg.accuracy > 0.0 and estimate <= cfg.accuracy)))
        return SolveStats(
            iterations=run,
            residual_history=residuals,
            residual_iterations=checks,
            energy_history=energies_host.numpy()[checks] if checks.size else np.zeros(0),
            rollbacks=int(control["rollbacks"]),
            rho=rho,
            converged=converged,
            solve_ms=(time.perf_counter() - began) * 1e3,
            remaining_estimate=estimate,
        )

    # ------------------------------------------------------------------ launches
    def _mean_edge_length(self) -> float:
        lengths = self.model.coords.edge_length[self.model.coords.edge_length > 0]
        return float(np.mean(lengths)) if lengths.size else 1.0

    def _check_iterations(self, iterations: int) -> np.ndarray:
        interval = self.config.check_interval
        if interval <= 0 or iterations <= 0:
            return np.zeros(0, dtype=np.int64)
        checks = set(range(0, iterations, interval)) | {iterations - 1}
        return np.array(sorted(checks), dtype=np.int64)

    def _start_iteration(self, target: wp.array, start: wp.array, rho: float, gamma: float, iterations: int,
                         chebyshev: bool) -> None:
        """Initial iterate, input bounds, the bending band of this input, the control block, the
        volume multiplier of the first sweep and the omega schedule (before the loop)."""
        model = self.model
        n = model.num_points
        launch(K.initial_iterate, dim=n, device=self.device,
               inputs=[self._locked, target, start, self._x[2], self._x[0], self._checkpoint])
        if self.uses_bending:
            dead_band = wp.float64(BENDING_DEAD_BAND_ULPS * np.pi * float(np.finfo(model.numpy_dtype).eps))
            launch(KB.bending_band, dim=self.hinges.count, device=self.device, inputs=[self._bending, target, dead_band])
        launch(KL.start_loop_control, dim=1, device=self.device,
               inputs=[self._control, float(rho), float(gamma), int(iterations), float(self._num_free),
                       float(model.rest_volume)])
        if self.volume_weight > 0.0:  # the first sweep's volume multiplier (each sweep measures the next's)
            self._launch_volume_multiplier(0, self._x[0])
        blocks = self._bounds[0].shape[0]
        launch_tiled(KL.bounds_partials, blocks, self._block_dim, [target, *self._bounds], self.device)
        launch_tiled(KL.finalize_bounds, 1, self._block_dim, [*self._bounds, self._control], self.device)
        self._chebyshev = chebyshev
        self._launch_schedule()

    def _launch_schedule(self) -> None:
        launch(KL.chebyshev_schedule, dim=self._omega.shape[0], device=self.device,
               inputs=[self._control, int(self._chebyshev), int(self.config.chebyshev_delay), self._omega])

    def _launch_solve(self, target: wp.array, start: wp.array, out: wp.array, contacts) -> None:
        """The solve from ``start`` toward ``target`` into ``out``: its start (initial iterate, bounds,
        control block, schedule), the iterations and the result.  On CUDA it is one graph per set of
        buffers and settings, captured on first use: a frame replays it with a single launch (the
        arrays' addresses and the launch values are what the graph holds, so they are its key)."""
        if not (self.device.is_cuda and self.config.cuda_graph):
            self._record_solve(target, start, out, contacts)
            return
        key = (id(contacts), self.uses_edges, self.uses_inertia, self.uses_bending, target.ptr, start.ptr, out.ptr,
               self._inertia.target.ptr, self._rho, self._num_free, self._restoring_share, id(self._coarse))
        graph = self._graphs.get(key)
        if graph is None:
            load_sweep_kernels(self, residual=self._coarse is not None)
            with wp.ScopedCapture(device=self.device) as capture:
                self._record_solve(target, start, out, contacts)
            graph = capture.graph
            self._graphs[key] = graph
        wp.capture_launch(graph)

    def _record_solve(self, target: wp.array, start: wp.array, out: wp.array, contacts) -> None:
        cfg = self.config
        self._start_iteration(target, start, self._rho, cfg.gamma, cfg.iterations, cfg.solver == "chebyshev")
        checks = set(self._check_iterations(cfg.iterations).tolist())
        # CPU launches run at once and the control block is host memory: with a tolerance or an
        # accuracy target the loop ends at the check that stopped it instead of launching the rest of
        # the cap (which would return at once, as on CUDA).  Without one nothing stops early, and the
        # loop reads nothing back.
        stops_on_host = not self.device.is_cuda and self.stops_early
        for k in range(cfg.iterations):
            coarse = self._coarse if self._coarse is not None and (k + 1) % cfg.coarse_interval == 0 else None
            self._launch_iteration(k, k in checks, cfg.divergence_ratio, KL.STALL_ITERATIONS, cfg.tolerance,
                                   self._terms, self._inertia, self._residuals, self._energies, contacts, coarse,
                                   cfg.accuracy)
            if stops_on_host and k in checks and self._control.numpy()[0]["stop_iteration"] <= k:
                break
        launch(KL.select_result, dim=self.model.num_points, device=self.device,
               inputs=[self._control, cfg.iterations, *self._x, out])

    def _launch_volume_multiplier(self, iteration: int, points: wp.array | None) -> None:
        """The volume multiplier of the sweep of ``iteration``: from the volume of ``points``
        (``volume_measures``), or without them from the volume the last sweep measured ahead."""
        model = self.model
        if points is not None:
            launch_blocks(K.volume_measures, model.num_points, self._block_dim, [],
                          [model.volume_offsets, model.volume_corners, model.volume_weights, self._volume_origin, points,
                           self._control, iteration, self._partials], self.device)
        launch_tiled(KL.finalize_volume, 1, self._block_dim, [iteration, self._partials, self._control], self.device)

    def _launch_iteration(self, k: int, check: bool, divergence_ratio: float, stall_iterations: int, tolerance: float,
                          terms, inertia, residuals: wp.array, energies: wp.array, contacts=None, coarse=None,
                          accuracy: float = 0.0) -> None:
        """Launch iteration k: the fused sweep (over ``terms`` and ``inertia``, the bundles of the
        solve or of a probe), the two-level correction when ``coarse`` is given (before collision pass
        2, which it must not undo), collision pass 2, with the volume term the next sweep's multiplier,
        and on measuring iterations the check over the partial sums the sweep stored, with the
        remaining estimate (stopping at ``accuracy`` when positive), then the checkpoint (the
        safeguard's tests: ``kernels.loop_control.finalize_check``; a probe passes a ratio of 1e30
        and no stall test)."""
        model = self.model
        n = model.num_points
        x_prev, x_curr, x_next = self._x[(k - 1) % 3], self._x[k % 3], self._x[(k + 1) % 3]
        launch_sweep(self, k, terms, inertia, self._edges, self.volume_weight, x_prev, x_curr, x_next, check,
                     None if coarse is None else coarse.residuals)
        if coarse is not None:
            coarse.launch(k, self._control, x_curr, x_next, self.device)
        if contacts is not None:
            contacts.resolve_iterate(x_curr, x_next)
        if self.volume_weight > 0.0:
            # The next sweep's multiplier, from the volume the sweep measured ahead; where the contacts
            # or the two-level correction moved the iterate since, from the iterate as they left it.
            moved = contacts is not None or coarse is not None
            self._launch_volume_multiplier(k + 1, x_next if moved else None)
        if not check:
            return
        launch_tiled(KL.finalize_check, 1, self._block_dim,
                     [k, self._partials, float(tolerance), float(divergence_ratio), int(stall_iterations),
                      RESIDUAL_FLOOR[model.precision], self._control, residuals, energies, int(self._chebyshev),
                      int(self.config.chebyshev_delay), self._omega, int(self.config.check_interval), float(accuracy),
                      float(self._restoring_share), float(np.finfo(model.numpy_dtype).eps)], self.device)
        launch(KL.apply_checkpoint, dim=n, device=self.device, inputs=[self._control, x_curr, x_next, self._checkpoint])
