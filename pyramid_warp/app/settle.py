"""Whether a solved frame settled and, where it did not, why and what to try: the verdict on each
frame's report row, the frames that did not settle or converged strained, and the setting that
would settle them, measured from the residuals (mixed into :class:`~pyramid_warp.app.job.SkinJob`)."""

from __future__ import annotations

import math

import numpy as np

from ..settings import MAX_ITERATIONS
from ..solver.height_probe import MAX_STRAIN_RATIO, SETTLE_RESIDUAL

#: A frame whose final residual is above SETTLE_RESIDUAL (the bound the bind's height probe settles
#: by), or that rolled back, did not settle; nor did one whose skin came out more than
#: ``MAX_STRAIN_RATIO`` times as strained as its input, and strained by more than this (edge strain
#: RMS): a collapse the residual cannot see.
COLLAPSE_STRAIN = 0.05
#: The iteration count advised for a frame still converging aims at this share of SETTLE_RESIDUAL,
#: so that following the advice once settles the frame.
ADVICE_MARGIN = 0.5


class SettleVerdicts:
    """A skin's verdicts on its solved frames (:meth:`_verdict`) and their account for the run's
    report (:meth:`settle_report`, :meth:`strain_report`); reads the job's ``config``, ``skin`` and
    ``deformer``."""

    def __init__(self):
        super().__init__()
        # (time, residual, edge strain, the input's edge strain) of the frames that did not settle,
        # and of those that converged strained, by what holds the strain.
        self.unsettled_frames: list[tuple] = []
        self.strained_frames: dict[str, list[tuple]] = {"contact": [], "constraints": []}
        self._iterations_needed = 0  # the most any still-converging frame needs (0: none measured)
        self._not_converging = False  # a frame whose residual did not fall: more iterations do not help
        self._collapsed_absolute = False  # a frame absolute heights collapsed: scale-safe heights help

    @staticmethod
    def _collapsed(row: dict) -> bool:
        return row["strain_rms"] > max(MAX_STRAIN_RATIO * row["input_strain_rms"], COLLAPSE_STRAIN)

    @staticmethod
    def _converged(row: dict) -> bool:
        # No residual (no iteration ran, or checks are off) is no evidence of not settling.
        residual_ok = row["residual"] is None or row["residual"] <= SETTLE_RESIDUAL
        return row["kept_rollbacks"] == 0 and residual_ok

    def _stretched_by_jiggle(self, row: dict) -> bool:
        """A dynamic frame that converged with its skin strained: the jiggle itself stretches it (the
        inertia outweighs the shape term), which more iterations cannot change."""
        return bool(self.config.dynamics) and self._converged(row) and self._collapsed(row)

    def _verdict(self, row: dict, stats, decided) -> str | None:
        """Why frame ``row`` is not simply settled, or None when it is.  A solve that has not
        converged is ``"converging"`` (its residual still falls: more iterations help, and how many
        is measured) or ``"not_converging"`` (rolled back, or a residual that stopped falling: more
        iterations do not help).  One that converged with its skin strained is ``"contact"``
        (colliders pushed vertices on the frame: the dent), ``"collapsed"`` (absolute heights
        collapsed the skin: scale-safe heights help) or ``"constraints"`` (pins, stiffness or
        conflicting weights hold the strain).  ``"contact"`` and ``"constraints"`` settled: their
        strain is the result, not a solve cut short."""
        if row.get("preroll", {}).get("unsettled"):  # the shot starts from a rolled-back state
            self._not_converging = True
            return "not_converging"
        converged, collapsed = self._converged(row), self._collapsed(row)
        if converged and (not collapsed or self._stretched_by_jiggle(row)):
            return None
        if not converged:  # first settle the solve; its strain is judged once it has converged
            needed = None if stats.rollbacks or row["kept_rollbacks"] else self._iterations_to_settle(decided)
            if needed is None:
                self._not_converging = True
                return "not_converging"
            self._iterations_needed = max(self._iterations_needed, needed)
            return "converging"
        collisions = row.get("collisions", {})
        if collisions.get("pass1_resolved", 0) + collisions.get("pass2_resolved", 0):
            return "contact"
        if self.deformer.height_mode == "absolute":
            self._collapsed_absolute = True
            return "collapsed"
        return "constraints"

    def _iterations_to_settle(self, deformer) -> int | None:
        """Iterations that bring every substep's residual to ADVICE_MARGIN x SETTLE_RESIDUAL, from the
        residuals measured; None when a residual stopped falling.  The larger of two extrapolations
        is taken: geometric from the last two checks, and a residual falling only as 1 / iterations
        (the slowest decay the solver shows before its rate sets in), so that the count suffices."""
        target = ADVICE_MARGIN * SETTLE_RESIDUAL
        needed = 0.0
        for substep in deformer.substep_stats:
            history, at = np.asarray(substep.residual_history), np.asarray(substep.residual_iterations)
            if not history.size or not np.isfinite(history[-1]) or history[-1] <= target:
                continue
            ran = max(int(substep.iterations), 1)
            estimate = ran * history[-1] / target
            if history.size >= 2:
                if not history[-1] < history[-2]:
                    return None
                rate = (history[-1] / history[-2]) ** (1.0 / max(int(at[-1] - at[-2]), 1))
                estimate = max(estimate, ran + math.log(target / history[-1]) / math.log(rate))
            needed = max(needed, estimate)
        return int(math.ceil(needed))

    def setting_to_try(self) -> str | None:
        """What to change so that the unsettled frames settle, where something measured will:
        scale-safe heights where absolute ones collapsed the skin, else the iteration count the
        still-converging frames' residuals call for (rounded up to a multiple of 10).  None when no
        setting is known to help (a residual that does not fall)."""
        if self._collapsed_absolute:
            return "--set height_mode=scale_safe"
        advised = -(-self._iterations_needed // 10) * 10
        if 0 < advised <= MAX_ITERATIONS:
            return f"--iterations {advised}"
        return None

    def settle_report(self) -> dict | None:
        """The frames that did not settle, their largest residual and strain, whether one's residual
        stopped falling, and the setting to try (None: none known to help); None when all settled."""
        if not self.unsettled_frames:
            return None
        return {"mesh": str(self.skin.path), **_frame_figures(self.unsettled_frames), "try": self.setting_to_try(),
                "iterations_needed": self._iterations_needed or None, "not_converging": self._not_converging,
                "height_mode": self.deformer.height_mode}

    def strain_report(self) -> list[dict]:
        """Frames whose solve converged with the skin strained beyond its input, by what holds the
        strain: ``"contact"`` with the colliders (the dent) or the ``"constraints"``."""
        return [{"mesh": str(self.skin.path), "held_by": cause, **_frame_figures(frames)}
                for cause, frames in self.strained_frames.items() if frames]


def _frame_figures(frames: list[tuple]) -> dict:
    """The report's account of (time, residual, strain, input strain) rows: the frames and the worst figures."""
    residuals = [r for _, r, _, _ in frames if r is not None]
    worst = max(frames, key=lambda f: f[2])
    return {"frames": [f[0] for f in frames], "residual_max": max(residuals) if residuals else None,
            "strain_rms_max": worst[2], "input_strain_rms_at_max": worst[3]}
