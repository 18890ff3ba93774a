"""The public entry point: bind a rest mesh once, then deform input poses with :meth:`Deformer.solve`."""

from __future__ import annotations

import copy
import dataclasses
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

import numpy as np
import warp as wp

from .core.bind import FreezeReason, count_reasons
from .core.hinges import Hinges, build_hinges
from .core.maps import PaintedMaps
from .core.model import Model, build_model, welded_connectivity
from .core.topology import Welding, build_topology, weld_vertices
from .core.validation import (
    bbox_diagonal,
    check_finite_points,
    check_map,
    report_non_finite,
)
from .device import device_or_default
from .kernels import frame as KF
from .launch import launch
from .settings import LOOP_SETTINGS, SolverConfig
from .solver.dynamics import (
    DynamicsState,
    DynamicsStepper,
    build_dynamics_model,
    vertex_areas,
)
from .solver.height_probe import absolute_heights_fail
from .solver.pyramid import PyramidSolver
from .solver.state import SolverControl, SolverState, SolveStats, StepRecord
from .solver.weights import ConstraintWeights

__all__ = ["Deformer", "SolveStats"]


def frame_stats(substeps: list[SolveStats]) -> SolveStats:
    """One frame's stats from its solves (several with dynamics substeps): the last solve's
    iterations, histories, rho and wall time (a dynamic frame's last substep carries the frame's:
    see ``DynamicsStepper.collect_stats``), every solve's rollbacks, converged only if every one did."""
    if len(substeps) == 1:
        return substeps[0]
    last = substeps[-1]
    return dataclasses.replace(last, rollbacks=sum(s.rollbacks for s in substeps),
                               converged=all(s.converged for s in substeps))

class Deformer:
    """A pyramid-coordinate soft-tissue deformer bound to one rest mesh.

    Args:
        rest_points: (N, 3) bind pose.
        face_vertex_counts, face_vertex_indices: polygons as USD describes them (triangles, quads,
            n-gons; open boundaries allowed).
        config: solver settings (:class:`SolverConfig`; its defaults when omitted).
        device: Warp device, ``"cpu"``, ``"cuda"`` or ``"cuda:N"``; None: ``device.default_device``
            (the first CUDA device when Warp sees one, else the CPU).
        up_axis: unit vector of "up" for gravity in dynamics.
        on_bind_step: optional callable given a line saying which bind step starts and how large
            it is (welding, the bending hinges, the one-rings (built beside the hinges), the pyramid
            coordinates, the stability probe, the solver, the rho probe, the height probe);
            :attr:`bind_seconds` keeps each step's wall time (they add up to the bind's).

    Raises ``ValueError`` naming faces, edges or vertices for invalid meshes, and for non-manifold
    ones unless ``config.non_manifold == "freeze"``.

    With ``config.dynamics`` successive :meth:`solve` calls are successive frames: the deformer keeps
    positions and velocities in ``dynamic_state`` (:meth:`reset` forgets them); see
    :mod:`pyramid_warp.solver.dynamics`.

    Local origin: float32 keeps about seven digits of a position, so a mesh solved far from the
    origin would round its small updates away.  The rest pose is bound about its mean
    (:attr:`rest_origin`; ``model.rest_points`` are relative to it), and :meth:`solve` of a numpy
    input returned to the host solves it about the input's own mean, in float64 on the way in and
    out: a rigid motion of the rest and the input, however far, moves the result with it.  A
    device input, ``out``, ``contacts`` (whose colliders live in the caller's frame) and dynamics
    (whose state carries over between frames) are solved in the frame they are given in: hand them
    positions near the mesh, as the command does with its solve frame.

    Coincident rest vertices (split seams of glTF-style exports) are welded for the solve
    (``config.weld_tolerance``); inputs, maps and outputs keep the original vertex order.  The solver
    itself works on the ``num_solver_points`` welded vertices; ``solve(..., welded=True)`` takes and
    returns points in that order (what collision pass 1 produces), painted maps staying in the
    mesh's order.
    """

    def __init__(self, rest_points, face_vertex_counts, face_vertex_indices, config: SolverConfig | None = None,
                 device: str | None = None, up_axis=(0.0, 1.0, 0.0), on_bind_step: Callable[[str], None] | None = None):
        self.config = config if config is not None else SolverConfig()
        self.config.validate()
        self.device = str(wp.get_device(device_or_default(device)))
        #: Wall seconds of each bind step, by the step's description.
        self.bind_seconds: dict[str, float] = {}
        step = self._bind_step_timer(on_bind_step)
        rest = check_finite_points(rest_points, "rest points")
        diagonal = bbox_diagonal(rest)
        #: The point the rest pose is bound about (float64): ``model.rest_points`` + it is the rest pose.
        self.rest_origin = rest.mean(axis=0) if len(rest) else np.zeros(3)
        with step(f"welding coincident vertices of {len(rest)} points"):
            self.welding: Welding = weld_vertices(rest, face_vertex_counts, face_vertex_indices,
                                                  self.config.weld_tolerance * diagonal)
        welded_rest = self.welding.collapse(rest) - self.rest_origin
        model, hinges = self._bind(rest, welded_rest, face_vertex_counts, face_vertex_indices, step)
        if self.welding.degenerate.any():  # coincident corners of one face are left unwelded, and frozen
            degenerate = np.zeros(model.num_points, dtype=bool)
            degenerate[self.welding.representative[self.welding.degenerate]] = True
            model = model.with_frozen(degenerate, FreezeReason.COINCIDENT_CORNERS)
        if self.config.stability_probe:
            # A bind step: the probe runs the pure iteration on a solver of its own.
            with step(f"stability probe of {model.num_points} vertices (freezes vertices whose sweep grows)"):
                unstable = PyramidSolver(model, self.config, hinges=hinges).probes.find_unstable_vertices()
            model = model.with_frozen(unstable, FreezeReason.UNSTABLE)
        self.model: Model = model
        # What is frozen is settled at bind: keep the per-original-vertex report instead of
        # recomputing it every frame.
        degeneracy = self.model.coords.degeneracy[self.welding.representative]
        self._frozen_ids = np.flatnonzero(degeneracy)
        self._frozen_reasons = count_reasons(degeneracy)
        with step("solver buffers"):
            self._attach_solver(PyramidSolver(model, self.config, hinges=hinges))
        self.dynamic_state = DynamicsState(self.model.num_points, self.model.vec3, self.device) if self.config.dynamics else None
        up = np.asarray(up_axis, dtype=np.float64)
        self.up_axis = up / np.linalg.norm(up)
        # The welding on the device: the representative of every mesh vertex, and each welded
        # vertex's mesh vertices as a CSR list (identity lists for a mesh with no seams).
        order = np.argsort(self.welding.representative, kind="stable")
        offsets = np.concatenate([[0], np.cumsum(self.welding.counts)])
        with wp.ScopedDevice(self.device):
            self.representative_device = wp.array(self.welding.representative.astype(np.int32), dtype=wp.int32)
            self._weld_offsets = wp.array(offsets.astype(np.int32), dtype=wp.int32)
            self._weld_members = wp.array(order.astype(np.int32), dtype=wp.int32)
            # One group per welded vertex: converts an input already in the solver's order.
            self._solver_order = wp.array(np.arange(self.num_solver_points + 1, dtype=np.int32), dtype=wp.int32)
        #: The height mode this mesh solves with ("auto" decides it at bind) and, for "auto", the
        #: bend probe's figures that decided it.
        self.height_mode = self.config.height_mode
        self.height_probe: dict = {}
        if self.config.height_mode == "auto" and self.model.num_points:
            # The probe is quasi-static whatever the run: the height mode is a property of the mesh.
            fails, self.height_probe = absolute_heights_fail(self.solver, self.constraint_weights(quasi_static=True),
                                                             step)
            self.height_mode = "scale_safe" if fails else "absolute"
            self.solver.set_scale_safe(np.full(self.num_solver_points, fails))

    def _attach_solver(self, solver: PyramidSolver) -> None:
        """Solve with ``solver``: its input and result states (this deformer's, in the solver's welded
        order), and no weights, dynamics stepper or pending stats yet."""
        self.solver = solver
        with wp.ScopedDevice(self.device):
            #: The solve's input in the solver's welded order (the attraction target and, quasi-static,
            #: the start) and its result: this deformer's states, passed to ``PyramidSolver.step``.
            self.input_state = SolverState(wp.zeros(self.model.num_points, dtype=self.model.vec3))
            self.result_state = SolverState(wp.zeros(self.model.num_points, dtype=self.model.vec3))
        self.dynamics_model = None
        self.dynamics_stepper: DynamicsStepper | None = None
        self.substep_stats: list[SolveStats] = []
        self._weights_key: tuple | None = None
        self._weights: ConstraintWeights | None = None
        self._stats = SolveStats(frozen_vertices=self._frozen_ids, frozen_reasons=dict(self._frozen_reasons))
        self._stats_pending = False
        self._device_input: wp.array | None = None

    def with_loop_settings(self, **settings) -> Deformer:
        """A deformer on this one's bind that iterates with other loop settings (``solver``,
        ``iterations``, ``rho``, ...: :data:`LOOP_SETTINGS`), e.g. plain sweeps for a frame the
        safeguard rolled back: a second :class:`PyramidSolver` on the same welded model, hinges and
        height mode, with states, weights and stats of its own and the same ``dynamic_state`` (one
        shot's state, whichever deformer steps a frame).  No second bind.  ``ValueError`` for a
        setting the bind depends on."""
        bound = sorted(set(settings) - LOOP_SETTINGS)
        if bound:
            raise ValueError(f"with_loop_settings changes only the iteration loop's settings "
                             f"({', '.join(sorted(LOOP_SETTINGS))}), not {', '.join(bound)}: bind a new Deformer")
        config = self.config.replace(**settings)
        twin = copy.copy(self)
        twin.config = config
        twin.bind_seconds = {}
        twin._attach_solver(PyramidSolver(self.model, config, hinges=self.solver.hinges))
        twin.solver.set_scale_safe(self.solver.scale_safe)
        return twin

    def _bind_step_timer(self, on_bind_step: Callable[[str], None] | None):
        """A context manager per bind step: announces it and adds its wall time to ``bind_seconds``."""

        @contextmanager
        def step(description: str):
            if on_bind_step is not None:
                on_bind_step(description)
            began = time.perf_counter()
            try:
                yield
            finally:
                self.bind_seconds[description] = self.bind_seconds.get(description, 0.0) + time.perf_counter() - began

        return step

    def _bind(self, rest: np.ndarray, welded_rest: np.ndarray, face_vertex_counts, face_vertex_indices,
              step) -> tuple[Model, Hinges | None]:
        """The welded mesh's model and its bending hinges (None with bending off).  The one-rings and
        the volume's wedges (NumPy, which releases the GIL) are built on a second thread while this
        one builds the hinges: Warp's work stays on the bind's thread (CUDA work from another thread
        leaves every later graph capture failing, "unknown stream")."""
        config, welding = self.config, self.welding
        counts, indices, n = welding.face_vertex_counts, welding.face_vertex_indices, welding.num_points
        bending = config.bending_weight > 0.0
        hinges = None
        with ThreadPoolExecutor(max_workers=1) as pool:
            built = pool.submit(welded_connectivity, welding, config.non_manifold)
            if bending:
                with step(f"bending hinges of {len(counts)} faces (the one-rings of {n} vertices are built beside "
                          "them, on a second thread)"):
                    hinges = build_hinges(counts, indices, welded_rest, self.device)
            with step(f"waiting for the one-rings of {n} vertices (built on a second thread beside the hinges)"
                      if bending else f"one-rings of {n} vertices"):
                try:
                    connectivity = built.result()
                except ValueError as exc:
                    if welding.is_identity:
                        raise
                    # Name the mesh as given when it is at fault; otherwise the fault is the welding's.
                    build_topology(len(rest), face_vertex_counts, face_vertex_indices, config.non_manifold)
                    raise ValueError(f"after welding coincident vertices (weld_tolerance = {config.weld_tolerance:g}), "
                                     f"in welded vertex ids: {exc}; the mesh as given is valid, so lower "
                                     "weld_tolerance or set it to 0") from None
        model = build_model(welded_rest, counts, indices, precision=config.precision,
                            degenerate_tolerance=config.degenerate_tolerance, non_manifold=config.non_manifold,
                            device=self.device, step=step, connectivity=connectivity)
        return model, hinges

    @property
    def num_points(self) -> int:
        """Vertices of the mesh as given."""
        return int(self.welding.representative.size)

    @property
    def num_solver_points(self) -> int:
        """Vertices the solver works on (after welding coincident ones)."""
        return self.model.num_points

    def to_solver(self, values) -> np.ndarray:
        """Per-vertex values of the mesh as given -> the solver's welded vertices (means)."""
        return np.asarray(values, dtype=np.float64) if self.welding.is_identity else self.welding.collapse(values)

    def from_solver(self, values) -> np.ndarray:
        """Per-welded-vertex values -> every vertex of the mesh as given."""
        return np.asarray(values) if self.welding.is_identity else self.welding.expand(values)

    def weld_on_device(self, points: wp.array, welded: wp.array) -> wp.array:
        """Mesh-order device points -> the solver's welded vertices (seam copies averaged), on the
        device; returns ``welded``."""
        launch(KF.weld_collapse, dim=self.num_solver_points, device=self.device,
               inputs=[points, self._weld_offsets, self._weld_members, welded])
        return welded

    def frozen_vertices(self) -> np.ndarray:
        """Ids (of the mesh as given) of the vertices that follow the input."""
        return self._frozen_ids

    def frozen_reasons(self) -> dict[str, int]:
        """How many vertices (of the mesh as given) are frozen for each reason."""
        return dict(self._frozen_reasons)

    def reset(self) -> None:
        """Forget the dynamics history (the next solve starts at rest velocity from its input)."""
        if self.dynamic_state is not None:
            self.dynamic_state.started = False

    def constraint_weights(self, maps: PaintedMaps | None = None, time_step: float | None = None,
                           quasi_static: bool = False) -> ConstraintWeights:
        """Combine the config weights with the painted per-vertex maps (:class:`PaintedMaps`, in the
        mesh's vertex order; each is validated against its range) into the per-vertex weights of
        the energy.  With dynamics (unless ``quasi_static``) the attraction and inertia follow from
        the jiggle (``dynamics_model``); the quasi-static ``attract`` weight and map are not used."""
        cfg, n = self.config, self.num_solver_points
        maps = self._solver_maps(maps)
        ones = np.ones(n)
        frozen = self.model.coords.frozen
        locked = frozen.copy()
        if maps.pinned is not None:
            locked |= maps.pinned > 0.0
        pyramid = np.where(frozen, 0.0, cfg.pyramid_weight)
        attract_map = cfg.attract_weight * (ones if maps.attract is None else maps.attract)
        stiffness_map = cfg.stiffness * ones if maps.stiffness is None else maps.stiffness
        inertia = None
        if cfg.dynamics and not quasi_static:
            areas = vertex_areas(self.model.rest_points, self.welding.face_vertex_counts, self.welding.face_vertex_indices)
            self.dynamics_model = build_dynamics_model(cfg, areas, self._time_step(time_step), maps)
            attract_map = self.dynamics_model.attraction
            inertia = self.dynamics_model.inertia_weight + self.dynamics_model.damping_weight
            locked |= self.dynamics_model.locked
        edge = None
        if cfg.edge_strain_weight > 0.0:
            if maps.edge_strain is None:  # every slot the setting (the mean of two ends painted 1)
                edge = np.full(len(self.model.topology.ring_neighbors), cfg.edge_strain_weight)
            else:
                painted, owner = maps.edge_strain, self.model.ring_owner
                edge = cfg.edge_strain_weight * 0.5 * (painted[owner] + painted[self.model.topology.ring_neighbors])
            if not np.any(edge > 0.0):
                edge = None  # nothing couples vertices: keep the direct assignment
        return ConstraintWeights(pyramid=pyramid, attract=attract_map, stiffness=stiffness_map, locked=locked,
                                 inertia=inertia, edge=edge, bending=self.solver.bending_weights())

    @property
    def stats(self) -> SolveStats:
        """What the last solve did (with dynamics, the last frame: see :func:`frame_stats`; each
        substep's in ``substep_stats``).  After :meth:`launch` (or ``solve(..., out=...)``) reading
        it waits for the device; it raises ``ValueError`` naming the vertex when the input was not
        finite."""
        if self._stats_pending:
            self._stats_pending = False
            try:
                if self.config.dynamics:
                    substeps = self.dynamics_stepper.collect_stats(self.dynamic_state)
                else:
                    substeps = [self.solver.collect_stats()]
            except ValueError:
                if self._device_input is not None:  # name the vertex as the caller numbers it
                    report_non_finite(self._device_input.numpy(), "input points")
                raise
            self.substep_stats = substeps
            self._stats = self._with_frozen_report(frame_stats(substeps))
        return self._stats

    def _with_frozen_report(self, stats: SolveStats) -> SolveStats:
        stats.frozen_vertices = self._frozen_ids
        stats.frozen_reasons = dict(self._frozen_reasons)
        return stats

    def solve(self, input_points, *, maps: PaintedMaps | None = None, contacts=None, time_step: float | None = None,
              welded: bool = False, out: wp.array | None = None):
        """Deform one input pose.

        Args:
            input_points: (N, 3) numpy array or ``wp.array`` of vec3 on this device, world space, in
                the mesh's vertex order; with ``welded``, (``num_solver_points``, 3) in the solver's
                welded order, and the result comes back in that order too.
            maps: optional painted maps (:class:`PaintedMaps`), each (N,) in the mesh's order, also
                with ``welded``: ``attract``, ``edge_strain``, ``mass``, the jiggle maps and
                ``density`` multiply the settings of their names; ``stiffness`` and ``follow`` are
                used as given; ``pinned`` vertices stay exactly at the input.
            contacts: optional collision pass 2, an object with ``resolve_iterate(x_prev, x_next)``
                launched after every iteration.  With dynamics, one that also has
                ``resolve_window`` (a ``CollisionPipeline``) runs pass 1 in every substep: pass the
                input before pass 1.
            time_step: seconds since the previous solve, for dynamics (default ``config.time_step``).
            out: optional ``wp.array`` of vec3 on this device, in the input's vertex order and the
                solver's float type: the result is written there on the device and ``out`` is
                returned without waiting (the frame stays on the device; see :meth:`launch`).

        Returns the deformed points, numpy float64 in the input's vertex order (or ``out``);
        ``self.stats`` describes the solve.  Raises ``ValueError`` naming the vertex for non-finite
        input (with ``out``, when ``stats`` is read).  A numpy input solved without ``out``,
        ``contacts`` or dynamics is solved about its own mean (see the class docstring).
        """
        origin = given = None
        if out is None and contacts is None and not self.config.dynamics and not isinstance(input_points, wp.array):
            given = np.asarray(input_points, dtype=np.float64)
            if given.ndim == 2 and len(given) and np.isfinite(given).all():
                origin = given.mean(axis=0)
                input_points = given - origin
        result = self.launch(input_points, maps=maps, contacts=contacts, time_step=time_step, welded=welded)
        if out is not None:
            if welded:
                wp.copy(out, result)
            else:
                launch(KF.expand_welded, dim=self.num_points, device=self.device,
                       inputs=[result, self.representative_device, out])
            return out
        self.stats  # noqa: B018 - waits for the device; raises for non-finite input
        host = result.numpy().astype(np.float64)
        if origin is not None:
            host += origin
            locked = self.solver.weights.locked
            if locked.any():  # pinned and frozen vertices take their input exactly, not rounded about the origin
                host[locked] = (given if welded else self.to_solver(given))[locked]
        return host if welded else self.from_solver(host)

    def launch(self, input_points, *, maps: PaintedMaps | None = None, contacts=None, time_step: float | None = None,
               welded: bool = False, record: StepRecord | None = None) -> wp.array:
        """Enqueue the solve of one pose (arguments as :meth:`solve`) and return the device buffer of
        the result in the solver's welded order, valid until the next solve, without waiting for the
        device: a device input stays there (welded on the device), and ``stats`` waits when read.
        A dynamic frame enqueues all of its substeps the same way.  ``record`` (quasi-static only:
        ``solver.new_step_record()``) keeps this solve's stats apart, for :meth:`collect` to read
        after the next solve is launched."""
        if record is not None and self.config.dynamics:
            raise ValueError("a dynamic frame keeps its substeps' records itself: launch it without a record")
        self._upload_input(input_points, welded)
        weights = self._cached_weights(maps, time_step)
        if self.config.dynamics:
            if self.dynamics_stepper is None or self.dynamics_stepper.model is not self.dynamics_model:
                self.dynamics_stepper = DynamicsStepper(self.solver, self.dynamics_model, weights,
                                                        -self.config.gravity * self.up_axis)
            result = self.dynamics_stepper.launch_frame(self.dynamic_state, self.input_state.points, contacts)
            self._stats_pending = True
            return result
        # Quasi-static: the solve starts from its input.
        self.solver.step(self.input_state, self.result_state, SolverControl(self.input_state.points, weights), contacts,
                         record)
        self._stats_pending = record is None
        return self.result_state.points

    def collect(self, record: StepRecord) -> SolveStats:
        """The stats of the solve launched with ``record`` (waits for its event; see :meth:`launch`),
        which ``stats`` and ``substep_stats`` then hold.  Check ``record.input_finite`` first: the
        vertex of a non-finite input is named only for the last solve launched."""
        self.substep_stats = [self.solver.collect_stats(record)]
        self._stats_pending = False
        self._stats = self._with_frozen_report(self.substep_stats[0])
        return self._stats

    def _cached_weights(self, maps: PaintedMaps | None, time_step: float | None) -> ConstraintWeights:
        """``constraint_weights`` of these maps, reused while the maps and the time step are the same
        (a pipeline passes the same painted maps every frame; comparing them costs a memcmp)."""
        values = tuple(None if m is None else np.asarray(m.numpy() if isinstance(m, wp.array) else m)
                       for _, m in _painted(maps).items())
        key = (time_step,) + values
        cached = self._weights_key
        if cached is not None and cached[0] == key[0] and all(
                (a is None and b is None) or (a is not None and b is not None and a.shape == b.shape and np.array_equal(a, b))
                for a, b in zip(cached[1:], key[1:])):
            return self._weights
        self._weights = self.constraint_weights(maps, time_step)
        self._weights_key = (time_step,) + tuple(None if m is None else m.copy() for m in values)
        return self._weights

    def _upload_input(self, input_points, welded: bool) -> None:
        """Copy the input (in the solver's welded order when ``welded``) to :attr:`input_state`."""
        target = self.input_state.points
        expected = (self.num_solver_points if welded else self.num_points, 3)
        self._device_input = None
        if (isinstance(input_points, wp.array) and input_points.shape == expected[:1]
                and input_points.dtype in (wp.vec3f, wp.vec3d) and str(input_points.device) == self.device):
            if input_points.dtype == target.dtype and (welded or self.welding.is_identity):
                wp.copy(target, input_points)
            elif welded:  # the solver's order in another float type
                launch(KF.weld_collapse, dim=self.num_solver_points, device=self.device,
                       inputs=[input_points, self._solver_order, self._solver_order[:-1], target])
            else:
                self.weld_on_device(input_points, target)
                self._device_input = input_points  # welded on the device: kept to name a bad vertex
        else:
            host = input_points.numpy() if isinstance(input_points, wp.array) else input_points
            host = np.asarray(host, dtype=np.float64)
            if host.shape != expected:
                raise ValueError(f"input points have shape {host.shape}, expected {expected}"
                                 f"{' (the welded order)' if welded else ''}")
            check_finite_points(host, "input points")
            target.assign((host if welded else self.to_solver(host)).astype(self.model.numpy_dtype))
        # A device array stays on the device: the solver's bounds pass flags non-finite input.

    def _solver_maps(self, maps: PaintedMaps | None) -> PaintedMaps:
        """The painted maps in the mesh's vertex order, validated and taken to the welded vertices
        (float64; those not painted stay None)."""
        welded = {}
        for keyword, values in _painted(maps).items():
            if values is not None:
                arr = np.asarray(values.numpy() if isinstance(values, wp.array) else values, dtype=np.float64)
                welded[keyword] = self.to_solver(check_map(arr, keyword, self.num_points, f"painted map {keyword!r}"))
        return PaintedMaps(**welded)

    def _time_step(self, time_step: float | None) -> float:
        h = self.config.time_step if time_step is None else float(time_step)
        if not (h > 0.0 and np.isfinite(h)):
            raise ValueError(f"dynamics needs a positive time step, got {h!r} (set SolverConfig.time_step or pass time_step)")
        return h


def _painted(maps: PaintedMaps | None) -> PaintedMaps:
    """``maps`` (no maps for None), or ``TypeError`` for anything but a :class:`PaintedMaps`."""
    if maps is None:
        return PaintedMaps()
    if not isinstance(maps, PaintedMaps):
        raise TypeError(f"maps must be a PaintedMaps, e.g. maps=PaintedMaps(attract=values), "
                        f"got {type(maps).__name__}")
    return maps
