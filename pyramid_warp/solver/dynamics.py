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

import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from ..kernels import dynamics as KD
from ..settings import SolverConfig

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


def build_dynamics_model(config: SolverConfig, areas: np.ndarray, time_step: float, *, mass=None, density=None,
                         frequency=None, damping=None, follow=None) -> DynamicsModel:
    """The per-vertex parameters from the settings and the optional painted maps (validated (N,)
    arrays in solver order; None = 1, or ``config.follow`` for ``follow``)."""
    n = len(areas)
    ones = np.ones(n)
    m = config.mass * (ones if mass is None else mass)
    if config.density > 0.0:
        m = m * config.density * (ones if density is None else density) * areas
    if np.any(m <= 0.0):
        bad = int(np.flatnonzero(m <= 0.0)[0])
        raise ValueError(f"vertex {bad} has mass {m[bad]:g} (density x area x maps); masses must be > 0 "
                         "(a vertex with no area needs density = 0 or a mass map)")
    omega = 2.0 * math.pi * config.jiggle_frequency * (ones if frequency is None else frequency)
    zeta = config.jiggle_damping * (ones if damping is None else damping)
    follow_map = np.full(n, config.follow) if follow is None else np.clip(follow, 0.0, 1.0)
    if not (time_step > 0.0 and math.isfinite(time_step)):
        raise ValueError(f"dynamics needs a positive time step, got {time_step!r} (set time_step or a stage frame rate)")
    return DynamicsModel(mass=m, attraction=m * omega ** 2, damping=2.0 * zeta * m * omega, follow=follow_map,
                         time_step=float(time_step), substeps=int(config.substeps))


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


class DynamicsStepper:
    """Steps a :class:`DynamicsState` through one frame: per substep the input is interpolated, the
    inertia/damping target predicted, the pyramid iteration solved (collision pass 2 inside it) and
    the state advanced; the output blends in the follow map.  Device work throughout; each
    substep's solve waits once for its stats (which also catch non-finite input before the state
    advances)."""

    def __init__(self, solver, model: DynamicsModel, gravity):
        self.solver = solver
        self.model = model
        self.device = solver.device
        dtype, scalar, vec3 = solver.model.numpy_dtype, solver.model.scalar, solver.model.vec3
        n = solver.model.num_points
        with wp.ScopedDevice(self.device):
            self.inertia_weight = wp.array(model.inertia_weight.astype(dtype), dtype=scalar)
            self.damping_weight = wp.array(model.damping_weight.astype(dtype), dtype=scalar)
            self.follow = wp.array(model.follow.astype(dtype), dtype=scalar)
            self.frame_input = wp.zeros(n, dtype=vec3)
            self.output = wp.zeros(n, dtype=vec3)
        self.gravity = wp.vec3d(*gravity)
        self.uses_follow = bool(np.any(model.follow > 0.0))
        self.last_stats = None  # SolveStats of the last substep

    def step_frame(self, state: DynamicsState, contacts=None) -> tuple[wp.array, list]:
        """One frame from ``solver.target`` (this frame's input, already uploaded); returns the output
        buffer (valid until the next frame) and the SolveStats of every substep."""
        solver = self.solver
        n = solver.model.num_points
        wp.copy(self.frame_input, solver.target)
        fresh = not state.started
        if fresh:
            state.start(self.frame_input)
        try:
            stats = self._substeps(state, contacts)
        except ValueError:
            # Bad input is found by the first substep's solve, before the state advanced; a state
            # started from that input must not survive it.
            if fresh:
                state.started = False
            raise
        if not self.uses_follow:
            wp.copy(self.output, state.position)
        else:
            wp.launch(KD.blend_follow, dim=n, device=self.device,
                      inputs=[state.position, self.frame_input, self.follow, self.output])
        return self.output, stats

    def _substeps(self, state: DynamicsState, contacts) -> list:
        solver, model = self.solver, self.model
        n = solver.model.num_points
        h = model.step
        stats = []
        for j in range(1, model.substeps + 1):
            wp.launch(KD.interpolate_input, dim=n, device=self.device,
                      inputs=[state.input_previous, self.frame_input, j / model.substeps, solver.target])
            wp.launch(KD.step_targets, dim=n, device=self.device,
                      inputs=[state.position, state.velocity, state.input_previous, solver.target,
                              self.inertia_weight, self.damping_weight, float(h), self.gravity,
                              solver.inertia_target, solver.start])
            result, substep_stats = solver.solve(contacts)
            stats.append(substep_stats)
            self.last_stats = substep_stats
            wp.launch(KD.advance_state, dim=n, device=self.device,
                      inputs=[result, solver.target, float(h), state.position, state.velocity, state.input_previous])
        return stats


def frame_measures(model: DynamicsModel, state: DynamicsState, stepper: DynamicsStepper,
                   previous_input: np.ndarray | None) -> dict:
    """What the report says about the frame ``stepper`` just stepped (host, float64; solver order).

    lag: largest distance of the output from the input (and as a share of the input's bounding-box
    diagonal); kinetic_energy: 1/2 sum m |v|^2; jiggle_energy: the energy of the motion about the
    input, 1/2 sum m |v - v_input|^2 + k |x - t|^2 plus the shape term's energy (from the last
    substep's final energy check, when the safeguard checks); input_motion: largest input
    displacement over the frame, as a share of the diagonal; noise_energy: the jiggle energy of a
    REST_MOTION wobble, under which a change is round-off."""
    x = state.position.numpy().astype(np.float64)
    v = state.velocity.numpy().astype(np.float64)
    t = stepper.frame_input.numpy().astype(np.float64)
    output = stepper.output.numpy()
    diagonal = float(np.linalg.norm(np.ptp(t, axis=0))) if len(t) else 0.0
    moving = np.zeros_like(t) if previous_input is None else (t - previous_input) / model.time_step
    relative = v - moving
    kinetic = 0.5 * float(np.sum(model.mass * np.einsum("ij,ij->i", v, v)))
    attraction = 0.5 * model.attraction * np.einsum("ij,ij->i", x - t, x - t)
    jiggle = 0.5 * float(np.sum(model.mass * np.einsum("ij,ij->i", relative, relative))) + float(np.sum(attraction))
    jiggle += _shape_energy(stepper, x, attraction)
    lag = float(np.linalg.norm(np.asarray(output, dtype=np.float64) - t, axis=1).max()) if len(t) else 0.0
    motion = 0.0 if previous_input is None else float(np.linalg.norm(t - previous_input, axis=1).max())
    scale = diagonal if diagonal > 0.0 else 1.0
    # The energy of every vertex off by the rest threshold: what float32 noise alone can add.
    wobble = REST_MOTION * scale
    noise = 0.5 * float(np.sum(model.attraction * wobble ** 2 + model.mass * (wobble / model.time_step) ** 2))
    return {"lag": lag, "lag_share": lag / scale, "kinetic_energy": kinetic, "jiggle_energy": jiggle,
            "input_motion": motion / scale, "noise_energy": noise}


def _shape_energy(stepper: DynamicsStepper, x: np.ndarray, attraction: np.ndarray) -> float:
    """The shape terms' part of the last substep's projective energy: the energy check's total less
    its attraction and inertia/damping parts (free vertices; locked ones add nothing)."""
    stats, weights = stepper.last_stats, stepper.solver.weights
    if stats is None or weights is None or not stats.energy_history.size:
        return 0.0
    free = ~weights.locked.astype(bool)
    s = stepper.solver.inertia_target.numpy().astype(np.float64)
    inertia = 0.5 * weights.inertia * np.einsum("ij,ij->i", x - s, x - s)
    return max(float(stats.energy_history[-1]) - float(np.sum((attraction + inertia)[free])), 0.0)


def energy_grew(previous: dict | None, current: dict, peak_energy: float) -> bool:
    """The jiggle energy rose over a frame in which the input stood still (a passive, damped system
    cannot gain energy then; the rise must beat float32 noise and the shot's energy scale)."""
    if previous is None or not math.isfinite(current["jiggle_energy"]):
        return previous is not None
    if current["input_motion"] > REST_MOTION or previous["input_motion"] > REST_MOTION:
        return False
    floor = max(ENERGY_GROWTH * previous["jiggle_energy"], 1e-9 * peak_energy, current["noise_energy"])
    return current["jiggle_energy"] > previous["jiggle_energy"] + floor
