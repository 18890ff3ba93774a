"""Dynamics about the animated input: an artist's jiggle (frequency, damping ratio, follow) turned
into Projective Dynamics weights, and the time-varying state stepped around the pyramid solve.

Per vertex, with mass m, jiggle frequency f and damping ratio zeta (each a setting times an optional
painted map), omega = 2 pi f:

    attraction k = m omega^2        (closeness to the animated input t)
    damping    c = 2 zeta m omega   (against the velocity relative to the input)
    inertia      = m / h^2          (h = the step: frame time / substeps)

so that a vertex the shape term leaves alone rings at f and its envelope decays as exp(-zeta omega t)
(every mode alike: the damping is mass-proportional).  The pyramid constraint is the shape term, as
in the quasi-static solve; it resists deformation of the one-rings, never rigid motion.  ``follow``
(1 = exactly the animation, 0 = free) locks vertices at 1 (their neighbours' shape term sees them on
the input) and blends the output linearly in between.

Model (``DynamicsModel``) is built once from the settings and maps; ``DynamicsState`` is what
changes every step (and what a shot's state file holds).
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass

import numpy as np
import warp as wp

from ..core.maps import PaintedMaps
from ..kernels import dynamics as KD
from ..launch import launch
from ..settings import SolverConfig
from .state import SolverControl, SolverState

#: Input displacement over a frame, as a share of the diagonal, under which the input counts as at
#: rest (then a passive system can only lose energy, so a rise is the solver's fault).
REST_MOTION = 1e-6
#: Relative energy rise over a frame at rest that warns (above the float32 noise of the measure).
ENERGY_GROWTH = 1e-3


def vertex_areas(rest_points: np.ndarray, face_vertex_counts, face_vertex_indices) -> np.ndarray:
    """Lumped vertex areas: every polygon's area (its fan triangles') shared equally by its corners."""
    points = np.asarray(rest_points, dtype=np.float64)
    counts = np.asarray(face_vertex_counts, dtype=np.int64)
    indices = np.asarray(face_vertex_indices, dtype=np.int64)
    areas = np.zeros(len(points))
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    for valence in np.unique(counts):
        if valence < 3:
            continue
        corners = indices[starts[counts == valence, None] + np.arange(valence)]
        a = points[corners[:, 0]]
        polygon = sum(0.5 * np.linalg.norm(np.cross(points[corners[:, j]] - a, points[corners[:, j + 1]] - a), axis=1)
                      for j in range(1, valence - 1))
        np.add.at(areas, corners.ravel(), np.repeat(polygon / valence, valence))
    return areas


@dataclass(frozen=True)
class DynamicsModel:
    """Per-vertex dynamics parameters of one mesh (solver vertex order), fixed for a shot.

    Attributes:
        mass: lumped mass per vertex.
        attraction: k = m omega^2.
        damping: c = 2 zeta m omega.
        follow: [0, 1], 1 follows the animation exactly.
        time_step: seconds per frame; substeps: solves per frame.
    """

    mass: np.ndarray
    attraction: np.ndarray
    damping: np.ndarray
    follow: np.ndarray
    time_step: float
    substeps: int

    @property
    def step(self) -> float:
        """Seconds per solve (a substep)."""
        return self.time_step / self.substeps

    @property
    def inertia_weight(self) -> np.ndarray:
        return self.mass / self.step ** 2

    @property
    def damping_weight(self) -> np.ndarray:
        return self.damping / self.step

    @property
    def locked(self) -> np.ndarray:
        return self.follow >= 1.0


def build_dynamics_model(config: SolverConfig, areas: np.ndarray, time_step: float,
                         maps: PaintedMaps = PaintedMaps()) -> DynamicsModel:
    """The per-vertex parameters from the settings and the painted maps (``mass``, ``density``, the
    jiggle maps and ``follow``: validated (N,) arrays in solver order; a map not painted is 1, or
    ``config.follow`` for ``follow``)."""
    n = len(areas)
    ones = np.ones(n)
    m = config.mass * (ones if maps.mass is None else maps.mass)
    if config.density > 0.0:
        m = m * config.density * (ones if maps.density is None else maps.density) * areas
    if np.any(m <= 0.0):
        bad = int(np.flatnonzero(m <= 0.0)[0])
        raise ValueError(f"vertex {bad} has mass {m[bad]:g} (density x area x maps); masses must be > 0 "
                         "(a vertex with no area needs density = 0 or a mass map)")
    omega = 2.0 * math.pi * config.jiggle_frequency * (ones if maps.jiggle_frequency is None else maps.jiggle_frequency)
    zeta = config.jiggle_damping * (ones if maps.jiggle_damping is None else maps.jiggle_damping)
    follow_map = np.full(n, config.follow) if maps.follow is None else np.clip(maps.follow, 0.0, 1.0)
    if not (time_step > 0.0 and math.isfinite(time_step)):
        raise ValueError(f"dynamics needs a positive time step, got {time_step!r} (set time_step or a stage frame rate)")
    return DynamicsModel(mass=m, attraction=m * omega ** 2, damping=2.0 * zeta * m * omega, follow=follow_map,
                         time_step=float(time_step), substeps=int(config.dynamics_substeps))


class DynamicsState:
    """Positions, velocities and the previous input of one mesh on its device: everything its
    dynamics needs to continue (see :meth:`to_arrays`)."""

    def __init__(self, num_points: int, vec3, device):
        with wp.ScopedDevice(device):
            self.position = wp.zeros(num_points, dtype=vec3)
            self.velocity = wp.zeros(num_points, dtype=vec3)
            self.input_previous = wp.zeros(num_points, dtype=vec3)
        self.started = False

    def start(self, first_input: wp.array) -> None:
        """At rest on the first pose."""
        wp.copy(self.position, first_input)
        wp.copy(self.input_previous, first_input)
        self.velocity.zero_()
        self.started = True

    def assign(self, other: DynamicsState) -> None:
        """Take ``other``'s state (device copies, enqueued)."""
        for name in ("position", "velocity", "input_previous"):
            wp.copy(getattr(self, name), getattr(other, name))
        self.started = other.started

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Exact copies (the solver's precision) for a state file."""
        return {"position": self.position.numpy().copy(), "velocity": self.velocity.numpy().copy(),
                "input_previous": self.input_previous.numpy().copy()}

    def from_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        for name in ("position", "velocity", "input_previous"):
            value = np.asarray(arrays[name])
            target = getattr(self, name)
            if value.shape != (target.shape[0], 3):
                raise ValueError(f"state {name} has shape {value.shape}, expected ({target.shape[0]}, 3)")
            target.assign(value.astype(target.numpy().dtype, copy=False))
        self.started = True


class _SubstepRecords:
    """Each substep's solver records (``PyramidSolver.records``), copied on the device as the solver
    writes them (the next substep's solve overwrites them), brought to the host once per frame
    (pinned buffers on CUDA) and read through the solver's ``collect_stats``."""

    def __init__(self, solver, substeps: int):
        self.solver = solver
        with wp.ScopedDevice(solver.device):
            self.device_slots = [[wp.empty_like(a) for a in solver.records] for _ in range(substeps)]
        if solver.device.is_cuda:
            self.host_slots = [[wp.empty(a.shape, dtype=a.dtype, device="cpu", pinned=True) for a in slot]
                               for slot in self.device_slots]
        else:
            self.host_slots = self.device_slots

    def keep(self, substep: int) -> None:
        """Enqueue the copy of the records of the solve just launched (substep index from 0)."""
        for slot, source in zip(self.device_slots[substep], self.solver.records):
            wp.copy(slot, source)

    def send(self) -> None:
        """Enqueue the copies to the host buffers (none on the CPU)."""
        if self.host_slots is not self.device_slots:
            for host, device in zip(itertools.chain(*self.host_slots), itertools.chain(*self.device_slots)):
                wp.copy(host, device)

    def stats(self) -> list:
        """Every substep's SolveStats (waits for the device)."""
        return [self.solver.collect_stats(tuple(slot)) for slot in self.host_slots]


class DynamicsStepper:
    """Steps a :class:`DynamicsState` through one frame: per substep the input is interpolated, the
    inertia/damping target predicted, the pyramid iteration solved and the state advanced; with
    colliders, every substep meets them at its own time (collision pass 1 over the substep's window
    of the frame, from the skin to the momentum prediction, the iteration's start, and to the input,
    the attraction target; pass 2 inside the solve); the output blends in the follow map; the
    report's figures are reduced into a small record.  :meth:`launch_frame` only enqueues device work (no host sync between the
    substeps); :meth:`collect_stats` waits once and reads the substeps' stats.

    The state at the frame's start is kept (device copies): a frame whose input turns out not finite
    leaves the state as it was, and a frame the safeguard rolled back can be stepped again
    (:meth:`restart_frame`) or set to a result decided elsewhere (:meth:`settle`)."""

    def __init__(self, solver, model: DynamicsModel, weights, gravity):
        """``weights``: the :class:`~pyramid_warp.solver.weights.ConstraintWeights` of ``model`` (its
        attraction, inertia and damping), which every substep's solve takes."""
        self.solver = solver
        self.model = model
        self.weights = weights
        self.device = solver.device
        dtype, scalar, vec3 = solver.model.numpy_dtype, solver.model.scalar, solver.model.vec3
        n = solver.model.num_points
        with wp.ScopedDevice(self.device):
            self.inertia_weight = wp.array(model.inertia_weight.astype(dtype), dtype=scalar)
            self.damping_weight = wp.array(model.damping_weight.astype(dtype), dtype=scalar)
            self.follow = wp.array(model.follow.astype(dtype), dtype=scalar)
            self.frame_input = wp.zeros(n, dtype=vec3)  # the frame's input, before collisions
            self.substep_input = wp.zeros(n, dtype=vec3)  # the input interpolated at a substep's end
            # A substep's solve: where it starts (the momentum prediction, out of the colliders), what
            # it attracts to (the substep's input, out of the colliders), the inertial prediction its
            # inertia pulls toward, and its result.
            self.start = SolverState(wp.zeros(n, dtype=vec3))
            self.target = wp.zeros(n, dtype=vec3)
            self.inertia_target = wp.zeros(n, dtype=vec3)
            self.result = SolverState(wp.zeros(n, dtype=vec3))
            self.output = wp.zeros(n, dtype=vec3)
            # The report's figures: per-vertex parameters in float64, the partials and the record.
            self._mass = wp.array(model.mass, dtype=wp.float64)
            self._attraction = wp.array(model.attraction, dtype=wp.float64)
            self._combined_inertia = wp.array(np.asarray(weights.inertia, dtype=np.float64), dtype=wp.float64)
            self._free = wp.array((~weights.locked.astype(bool)).astype(np.uint8), dtype=wp.uint8)
            self._measure_partials = wp.zeros((min(256, max(n, 1)), KD.NUM_PARTIALS), dtype=wp.float64)
            self._measure_device = wp.zeros(KD.MEASURE_SIZE, dtype=wp.float64)
        self._measure_host = wp.zeros(KD.MEASURE_SIZE, dtype=wp.float64, device="cpu", pinned=self.device.is_cuda)
        # The energy of every vertex off by the rest threshold, per squared diagonal (frame_measures).
        self._noise_per_scale2 = 0.5 * REST_MOTION ** 2 * float(np.sum(model.attraction + model.mass / model.time_step ** 2))
        self.frame_start = DynamicsState(n, vec3, self.device)
        self._records = _SubstepRecords(solver, model.substeps)
        self.gravity = wp.vec3d(*gravity)
        self.uses_follow = bool(np.any(model.follow > 0.0))
        self.last_stats = None  # SolveStats of the last substep
        self._fresh = False  # a frame since the last collect_stats started the state
        self._began = 0.0

    def launch_frame(self, state: DynamicsState, frame_input: wp.array, contacts=None) -> wp.array:
        """Enqueue one frame toward ``frame_input`` (this frame's input on the device, in the solver's
        order; before collision pass 1 when ``contacts`` has ``resolve_window``, a CollisionPipeline
        whose frame has begun); returns the output buffer (valid until the next frame).  Nothing
        waits for the device."""
        solver = self.solver
        n = solver.model.num_points
        self._began = time.perf_counter()
        pass1 = getattr(contacts, "resolve_window", None)
        wp.copy(self.frame_input, frame_input)
        if not state.started:
            state.start(self.frame_input)
            if pass1 is not None:  # at rest on the first pose pushed out of the colliders
                pushed = pass1(None, self.frame_input, self.model.substeps, self.model.substeps)
                launch(KD.take_points, dim=n, device=self.device, inputs=[pushed, state.position])
            self._fresh = True
        self.frame_start.assign(state)
        self._launch_substeps(state, contacts, pass1)
        # The output: the state, or blended toward the (last substep's, collision-resolved) input.
        if not self.uses_follow:
            wp.copy(self.output, state.position)
        else:
            launch(KD.blend_follow, dim=n, device=self.device,
                   inputs=[state.position, self.target, self.follow, self.output])
        self._launch_measures(state)
        self._records.send()
        return self.output

    def collect_stats(self, state: DynamicsState) -> list:
        """The SolveStats of every substep of the frame launched last (waits for the device; the last
        one's ``solve_ms`` is the frame's, from its launch).  Bad input raises ``ValueError`` (naming
        the vertex) and leaves ``state`` as it was before the frame (not started, if the frame
        started it)."""
        fresh, self._fresh = self._fresh, False
        try:
            stats = self._records.stats()
        except ValueError:
            if fresh:
                state.started = False
            else:
                state.assign(self.frame_start)
            raise
        stats[-1].solve_ms = (time.perf_counter() - self._began) * 1e3
        self.last_stats = stats[-1]
        return stats

    def restart_frame(self, state: DynamicsState) -> None:
        """Put ``state`` back where the frame launched last started (to step it again)."""
        state.assign(self.frame_start)

    def settle(self, state: DynamicsState, result: wp.array) -> None:
        """Make ``result`` (solver order) the frame's outcome: the state's position (its velocity from
        the frame's start, see ``kernels.dynamics.advance_state``) and the output; the report's figures
        are measured again, without a shape energy (no solve of this result measured one)."""
        n = self.solver.model.num_points
        launch(KD.advance_state, dim=n, device=self.device,
               inputs=[result, self.frame_start.position, self.frame_input, float(self.model.time_step),
                       state.position, state.velocity, state.input_previous])
        wp.copy(self.output, result)
        self._launch_measures(state)
        self.last_stats = None

    def _launch_substeps(self, state: DynamicsState, contacts, pass1) -> None:
        solver, model = self.solver, self.model
        n = solver.model.num_points
        h = model.step
        start, target = self.start.points, self.target
        control = SolverControl(target, self.weights, self.inertia_target)
        for j in range(1, model.substeps + 1):
            launch(KD.interpolate_input, dim=n, device=self.device,
                   inputs=[state.input_previous, self.frame_input, j / model.substeps, self.substep_input])
            launch(KD.step_targets, dim=n, device=self.device,
                   inputs=[state.position, state.velocity, state.input_previous, self.substep_input,
                           self.inertia_weight, self.damping_weight, float(h), self.gravity,
                           self.inertia_target, start])
            if pass1 is not None:
                # Swept from the skin at the substep's start against the colliders moving through the
                # substep: the momentum prediction (the iteration starts outside them, where the skin
                # can get by inertia) and then the input (the attraction target).
                swept = pass1(state.position, start, j, model.substeps)
                launch(KD.take_points, dim=n, device=self.device, inputs=[swept, start])
                swept = pass1(state.position, self.substep_input, j, model.substeps)
                launch(KD.take_points, dim=n, device=self.device, inputs=[swept, target])
            else:
                wp.copy(target, self.substep_input)
            solver.step(self.start, self.result, control, contacts)
            self._records.keep(j - 1)
            launch(KD.advance_state, dim=n, device=self.device,
                   inputs=[self.result.points, state.position, self.substep_input, float(h), state.position,
                           state.velocity, state.input_previous])

    def _launch_measures(self, state: DynamicsState) -> None:
        launch(KD.measure_partials, dim=self._measure_partials.shape[0], device=self.device,
               inputs=[state.position, state.velocity, self.frame_input, self.frame_start.input_previous,
                       self.target, self.output, self.inertia_target, self._mass, self._attraction,
                       self._combined_inertia, self._free, wp.float64(self.model.time_step),
                       self._measure_partials])
        launch(KD.measure_finish, dim=1, device=self.device, inputs=[self._measure_partials, self._measure_device])
        wp.copy(self._measure_host, self._measure_device)

    def frame_measures(self) -> dict:
        """What the report says about the frame stepped last (read from the measure record, once the
        device is done; the shape energy from the last substep's energy check).

        lag: largest distance of the output from the input (and as a share of the input's bounding-box
        diagonal); kinetic_energy: 1/2 sum m |v|^2; jiggle_energy: the energy of the motion about the
        input, 1/2 sum m |v - v_input|^2 + k |x - t|^2 plus the shape term's energy (from the last
        substep's final energy check, when the safeguard checks); input_motion: largest input
        displacement over the frame, as a share of the diagonal; noise_energy: the jiggle energy of a
        REST_MOTION wobble, under which a change is round-off."""
        wp.synchronize_device(self.device)
        record = self._measure_host.numpy()
        diagonal = float(record[KD.MEASURE_DIAGONAL])
        scale = diagonal if 0.0 < diagonal < math.inf else 1.0
        attraction = float(record[KD.MEASURE_ATTRACTION])
        jiggle = float(record[KD.MEASURE_RELATIVE]) + attraction
        stats = self.last_stats
        if stats is not None and self.solver.weights is not None and stats.energy_history.size:
            # The check's total less its attraction and inertia/damping parts (locked vertices sit on
            # the input: no attraction energy).
            jiggle += max(float(stats.energy_history[-1]) - attraction - float(record[KD.MEASURE_INERTIA]), 0.0)
        lag = float(record[KD.MEASURE_LAG])
        return {"lag": lag, "lag_share": lag / scale, "kinetic_energy": float(record[KD.MEASURE_KINETIC]),
                "jiggle_energy": jiggle, "input_motion": float(record[KD.MEASURE_MOTION]) / scale,
                "noise_energy": self._noise_per_scale2 * scale ** 2}


def energy_grew(previous: dict | None, current: dict, peak_energy: float) -> bool:
    """The jiggle energy rose over a frame in which the input stood still (a passive, damped system
    cannot gain energy then; the rise must beat float32 noise and the shot's energy scale)."""
    if previous is None or not math.isfinite(current["jiggle_energy"]):
        return previous is not None
    if current["input_motion"] > REST_MOTION or previous["input_motion"] > REST_MOTION:
        return False
    floor = max(ENERGY_GROWTH * previous["jiggle_energy"], 1e-9 * peak_energy, current["noise_energy"])
    return current["jiggle_energy"] > previous["jiggle_energy"] + floor
