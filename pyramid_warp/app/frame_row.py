"""A solved frame's row in the run's report: what its kept solve did (iterations, residual,
rollbacks, the fallback done), its frame record, collision figures, dynamics measures and skin
quality, its verdict, and its warnings; and the skin's worst quality figures over the shot."""

from __future__ import annotations

import numpy as np
import warp as wp

from ..quality import bind_quality, frame_quality, summarize_frames
from ..solver.dynamics import energy_grew
from .in_flight import Launched


class FrameReport:
    """A :class:`~pyramid_warp.app.job.SkinJob`'s report rows (:meth:`_row`, built at its finish)
    and warnings; reads the job's skin, config, deformer and the deformer that decided the frame."""

    def __init__(self):
        super().__init__()
        self.quality = None
        self.quality_rows: list[dict] = []

    def measure_quality(self) -> None:
        """Record the skin-quality figures of every solved frame (``pyramid_warp.quality``) in its
        report row; bound here, from the rest pose the deformer uses."""
        self.quality = bind_quality(self.deformer.from_solver(self.deformer.model.rest_points),
                                    self.skin.face_vertex_counts, self.skin.face_vertex_indices,
                                    self.config.weld_tolerance, device=self.deformer.device)

    def _row(self, launched: Launched, stats, fallback: str | None, record: dict, collisions: dict | None,
             result: wp.array | None, target: wp.array | None) -> dict:
        """The report row of frame ``launched``: ``stats`` of its first solve, the ``fallback`` done
        (None: none), its frame ``record`` and ``collisions`` report, and its decided ``result`` and
        its input ``target``, read back for the quality figures."""
        t = launched.t
        # The row describes the result that was kept: a kept re-solve's iterations, residual and
        # rollbacks (a frame re-solved cleanly has settled), beside the first solve's rollbacks.
        decided = self._decided_by
        kept = stats if decided is self.deformer else decided.stats
        residuals = [r for r in (s.final_residual for s in decided.substep_stats) if np.isfinite(r)]
        remaining = [r for r in (s.remaining_estimate for s in decided.substep_stats) if np.isfinite(r)]
        row = {
            "iterations": int(kept.iterations),
            # The largest over the substeps; None (null in JSON) where nothing was measured: no
            # iteration ran or checks are off.
            "residual": float(max(residuals)) if residuals else None,
            # The distance to the converged result the residual stands for (docs/concepts.md, "Speed against accuracy").
            "remaining_estimate": float(max(remaining)) if remaining else None,
            "solve_ms": float(stats.solve_ms + (kept.solve_ms if kept is not stats else 0.0)),
            # Every configured iteration ran: the tolerance (when set) was not reached first.
            "iteration_cap_reached": not bool(kept.converged),
            "rollbacks": int(stats.rollbacks),
            "kept_rollbacks": int(kept.rollbacks),
            "frozen_vertices": int(np.asarray(stats.frozen_vertices).size),
            **record,
        }
        if fallback:
            row["fallback"] = fallback
        if launched.preroll is not None:
            row["preroll"] = launched.preroll
        if self.config.dynamics:
            row["dynamics"] = self._dynamics_row()
        if collisions is not None:
            row["collisions"] = {k: (float(v) if k == "max_penetration" else int(v)) for k, v in collisions.items()}
        if self.quality is not None:  # the report's quality figures read the frame back
            out = self.deformer.from_solver(result.numpy().astype(np.float64))
            row["quality"] = frame_quality(self.quality, out, target.numpy())
            self.quality_rows.append({**row["quality"], "time": t})
        verdict = self._verdict(row, stats, decided)
        row["settled"] = verdict in (None, "contact", "constraints")
        figures = (t, row["residual"], row["strain_rms"], row["input_strain_rms"])
        if verdict in ("contact", "constraints"):
            row["strain_held_by"] = verdict
            self.strained_frames[verdict].append(figures)
        elif verdict is not None:
            row["unsettled"] = verdict
            self.unsettled_frames.append(figures)
        return row

    def quality_summary(self) -> dict | None:
        """The worst value of each quality figure and its frame (``<name>_frame``), when measured."""
        if not self.quality_rows:
            return None
        summary = summarize_frames(self.quality_rows)
        return {k: (self.quality_rows[v]["time"] if k.endswith("_frame") else v) for k, v in summary.items()}

    def _dynamics_row(self) -> dict:
        """The dynamic step's truth for the report: lag, energies (of the deformer that decided the
        frame), the number of substeps."""
        deformer = self._decided_by
        measures = deformer.dynamics_stepper.frame_measures()
        measures["energy_grew"] = energy_grew(self.previous_measures, measures, self.peak_energy)
        measures["substeps"] = len(deformer.substep_stats)
        self.peak_energy = max(self.peak_energy, measures["jiggle_energy"])
        self.previous_measures = {k: measures[k] for k in ("jiggle_energy", "input_motion", "noise_energy")}
        return measures

    def frame_warnings(self, row: dict) -> list[str]:
        warnings = []
        dynamics = row.get("dynamics")
        if dynamics and dynamics["lag_share"] > self.config.lag_warning:
            warnings.append(f"{self.skin.path}: the skin lags {dynamics['lag_share']:.2%} of the diagonal behind the "
                            f"input (lag_warning {self.config.lag_warning:.2%})")
        if dynamics and dynamics["energy_grew"]:
            warnings.append(f"{self.skin.path}: the jiggle energy grew to {dynamics['jiggle_energy']:.4g} while the "
                            "input stood still (the dynamic step is not converging: more iterations or dynamics_substeps)")
        if row["rollbacks"]:
            text = f"{self.skin.path}: the safeguard rolled back {row['rollbacks']} time(s)"
            warnings.append(f"{text}; {row['fallback']}" if row.get("fallback") else text)
        if self._stretched_by_jiggle(row):
            warnings.append(f"{self.skin.path}: the jiggle stretches the skin (edge strain {row['strain_rms']:.2g} against "
                            f"the input's {row['input_strain_rms']:.2g}); stiffen it: a higher jiggle_frequency, "
                            "jiggleFrequency or follow painted up")
        if self.config.accuracy > 0.0 and row["iteration_cap_reached"]:
            estimate = row["remaining_estimate"]
            reached = ("no estimate (nothing attracts the skin)" if estimate is None else
                       f"remaining estimate {estimate:.2g}")
            warnings.append(f"{self.skin.path}: accuracy {self.config.accuracy:g} not confirmed in {row['iterations']} "
                            f"iterations ({reached}); raise iterations, or accuracy to what the frame reached")
        elif self.config.tolerance > 0.0 and row["iteration_cap_reached"]:
            warnings.append(f"{self.skin.path}: not converged after {row['iterations']} iterations")
        pinched = row.get("collisions", {}).get("pinched", 0)
        if pinched:
            warnings.append(f"{self.skin.path}: {pinched} pinched vertex(es) resolved softly")
        return warnings
