"""The fallback for a solve the safeguard rolled back.

When the safeguard rolled a solve back, the frame may have stopped at an early checkpoint (the
input itself, at worst) while its neighbours converged: a pop in the animation.  Such a frame is
solved again with plain Jacobi sweeps and more iterations (with dynamics, stepped again from the
state the frame started from); if that rolls back too, the frame keeps the previous frame's
displacement from the input, which is continuous in time (kept out of the colliders as pass 2
keeps an iteration; with dynamics, the state is set to that result).  Either way the dynamics
state, the history and the report follow the frame's decided result.  The report and the summary
say which was done."""

from __future__ import annotations

import warp as wp

from ..solver.output import carry_displacement

#: A frame the safeguard rolled back is solved again with plain sweeps and this many times the
#: configured iterations (plain sweeps converge more slowly than Chebyshev's, but they do not ring).
FALLBACK_ITERATION_FACTOR = 3


class RollbackFallback:
    """A :class:`~pyramid_warp.app.job.SkinJob`'s fallback (module doc): the safe deformer, made on
    first use, and the result it decides; reads the job's deformer, history and solve."""

    def __init__(self):
        super().__init__()
        self._safe_deformer = None

    def _fall_back(self, t, solve_input, raw_input, contacts, time_step, rolled_back) -> tuple[wp.array, str]:
        """A result continuous in time for a frame the safeguard rolled back, and what was done (the
        history buffers still hold the previous frame).  ``self._decided_by`` becomes the deformer
        whose dynamics stepper holds the frame's outcome."""
        dynamics = self.config.dynamics
        stepper = self.deformer.dynamics_stepper
        safe = self._safe()
        if dynamics:  # the safe deformer steps the shared state again from the frame's start
            stepper.restart_frame(self.deformer.dynamic_state)
        out = self._launch_solve(safe, t, solve_input, contacts, time_step)
        if not safe.stats.rollbacks:
            self._decided_by = safe
            return out, f"re-solved with plain Jacobi sweeps ({safe.config.iterations} iterations)"
        if self.previous_time is None:
            if dynamics:  # the state is the re-solve's
                self._decided_by = safe
                return out, "kept the re-solve's rolled-back result (no earlier frame to continue from)"
            return rolled_back, "kept the rolled-back result (no earlier frame to continue from)"
        carried = wp.empty_like(rolled_back)
        carry_displacement(self._welded_input(), self._previous_result, self._previous_raw, carried)
        if contacts is not None:  # the move from the previous result, resolved like an iteration's
            contacts.resolve_iterate(self.previous_output, carried)
        if dynamics:
            stepper.restart_frame(self.deformer.dynamic_state)
            stepper.settle(self.deformer.dynamic_state, carried)
        return carried, "kept the previous frame's displacement"

    def _safe(self):
        """The fallback deformer: the same bind and settings (and dynamics state), plain sweeps, more
        iterations."""
        if self._safe_deformer is None:
            # Plain sweeps read only a tenfold rise as divergence (kernels.loop_control.finalize_check).
            self._safe_deformer = self.deformer.with_loop_settings(
                solver="jacobi", iterations=max(1, self.config.iterations) * FALLBACK_ITERATION_FACTOR)
        return self._safe_deformer
