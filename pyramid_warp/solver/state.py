"""What one solve takes and gives, apart from the solver that runs it (as Newton keeps ``State`` and
``Control`` apart from its solvers): the points a solve starts from or ends in (``SolverState``),
what drives it from outside (``SolverControl``), what it did (``SolveStats``), and the host copies
that keep one step's stats while the next step runs (``StepRecord``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import warp as wp

from .weights import ConstraintWeights


@dataclass
class SolveStats:
    """What one solve did.

    Attributes:
        iterations: iterations run (fewer than configured when the tolerance or the accuracy target stopped it).
        residual_history: residual at each check (RMS of the un-accelerated update of the free
            vertices, divided by the input's bounding-box diagonal).
        residual_iterations: the iteration index of each entry of ``residual_history``.
        energy_history: projective energy at each check.
        frozen_vertices: vertex ids (of the mesh as given) frozen at bind; they follow the input.
            Filled by :class:`~pyramid_warp.Deformer`, which knows the welding.
        frozen_reasons: how many of them are frozen for each reason.
        rollbacks: divergence rollbacks of the safeguard.
        rho: the Chebyshev rho used (after the automatic estimate, before rollbacks lowered it).
        converged: the tolerance or the accuracy target was reached.
        solve_ms: wall time of the solve, including the result's copy to the host (of a step
            kept in a :class:`StepRecord`: from its launch until its stats are read).
        remaining_estimate: estimated RMS distance of the result from the fixed point the
            iteration converges to, divided by the input's bounding-box diagonal: the last residual
            times rho / (1 - rho), rho the plain sweep's slow rate read from this solve's own residual
            decay, at least 1 - :func:`restoring_share` (``kernels.loop_control.remaining_estimate``);
            NaN where nothing was measured, or nothing free is pulled toward a fixed point (no
            attraction: then pins alone hold the skin).
    """

    iterations: int = 0
    residual_history: np.ndarray = field(default_factory=lambda: np.zeros(0))
    residual_iterations: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    energy_history: np.ndarray = field(default_factory=lambda: np.zeros(0))
    frozen_vertices: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    frozen_reasons: dict = field(default_factory=dict)
    rollbacks: int = 0
    rho: float = 0.0
    converged: bool = False
    solve_ms: float = 0.0
    remaining_estimate: float = float("nan")

    @property
    def final_residual(self) -> float:
        """The last measured residual; NaN where none was measured (no iteration ran, checks off)."""
        return float(self.residual_history[-1]) if self.residual_history.size else float("nan")


@dataclass
class StepRecord:
    """One step's stats kept apart from the solver's, so that a caller may enqueue the next step
    before reading this one's (:meth:`PyramidSolver.new_step_record`): host copies of the records
    (pinned on CUDA), when it was launched and its rho, and (CUDA) an event for the caller to record
    after the step's device work."""

    host: tuple
    event: object = None
    began: float = 0.0
    rho: float = 0.0

    def wait(self) -> None:
        """Wait for the device work up to the caller's record of :attr:`event` (none on the CPU,
        where launches run at once)."""
        if self.event is not None:
            wp.synchronize_event(self.event)

    @property
    def input_finite(self) -> bool:
        """Whether the step's input was finite (read once the step's copies are done)."""
        return bool(self.host[0].numpy()[0]["input_finite"])


@dataclass
class SolverState:
    """Time-varying data of one solve, owned by the caller, on the solver's device: the points it
    starts from (``state_in``) or ends in (``state_out``), in the solver's vertex order and precision."""

    points: wp.array


@dataclass
class SolverControl:
    """What drives one solve from outside: the animated input the attraction pulls toward, the
    per-vertex weights and pins, and (dynamics) the inertial prediction those weights' ``inertia``
    pulls toward.  Arrays on the solver's device, in its vertex order and precision."""

    target: wp.array
    weights: ConstraintWeights
    inertia_target: wp.array | None = None
