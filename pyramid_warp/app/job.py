"""One ``SkinJob`` per deformed mesh: its Deformer, painted maps, (only when colliders are selected)
its CollisionPipeline, the frame it is solved in, and the fallback for a solve the safeguard rolled
back."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import warp as wp
from pxr import Usd

from ..errors import InputError
from ..kernels import frame as KF
from ..kernels import loop_control as KL
from ..launch import launch
from ..quality import bind_quality, frame_quality, summarize_frames
from ..settings import SOLVE_WEIGHTS, UP_VECTORS, SolverConfig
from ..solver.dynamics import energy_grew
from ..solver.height_probe import MAX_STRAIN_RATIO, strain_sample
from ..usd.reader import SkinSource, SolveFrame
from . import shot_state
from .background_writer import HostFrame

#: A frame the safeguard rolled back is solved again with plain sweeps and this many times the
#: configured iterations (plain sweeps converge more slowly than Chebyshev's, but they do not ring).
FALLBACK_ITERATION_FACTOR = 3
#: A frame whose final residual is above this, or that rolled back, did not settle.
SETTLE_RESIDUAL = 1e-3
#: ... nor did one whose skin came out more than ``MAX_STRAIN_RATIO`` times as strained as its
#: input, and strained by more than this (edge strain RMS): a collapse the residual cannot see.
COLLAPSE_STRAIN = 0.05


class SkinJob:
    """A skin being deformed: its Deformer, painted maps, collisions and per-frame statistics.

    Solve frame: each frame is solved in ``skin.solve_frame(t)`` (world space translated to the
    mesh), so the precision never depends on the distance from the origin.  A job that carries
    state from one frame to the next (collisions, dynamics) keeps the first frame's, ``fixed_frame``,
    so that its history stays in one space.

    Rollback fallback: when the safeguard rolled a solve back, the frame may have stopped at an
    early checkpoint (the input itself, at worst) while its neighbours converged: a pop in the
    animation.  Such a frame is solved again with plain Jacobi sweeps and more iterations (with
    dynamics, stepped again from the state the frame started from); if that rolls back too, the
    frame keeps the previous frame's displacement from the input, which is continuous in time (kept
    out of the colliders as pass 2 keeps an iteration; with dynamics, the state is set to that result).  Either way the dynamics state, the history and the
    report follow the frame's decided result.  The report and the summary say which was done.
    """

    def __init__(self, skin: SkinSource, config: SolverConfig, rest: np.ndarray, rest_source: str,
                 weights: dict, device: str, time_step: float, up_axis: str = "Y",
                 fixed_frame: SolveFrame | None = None, time_codes_per_second: float | None = None,
                 preset: str = "production"):
        import pyramid_warp as pw

        self.skin = skin
        self.config = config
        self.preset = preset  # the preset ``config`` starts from (settings.skin_settings)
        self.rest_source = rest_source
        self.weights = weights
        self.time_step = time_step
        self.fixed_frame = fixed_frame
        self._time_codes_per_second = time_codes_per_second
        self.collisions = None
        self.collision_weight = None
        self.previous_output = None  # collisions: the previous frame's result, pass 1's history
        self.previous_time = None
        # Dynamics: the previous frame's measures and the shot's peak energy.
        self.previous_measures = None
        self.peak_energy = 0.0
        self._rest = rest
        self._device = device
        self._up_axis = up_axis
        self._safe_deformer = None
        try:
            self.deformer = pw.Deformer(rest, skin.face_vertex_counts, skin.face_vertex_indices, config=config,
                                        device=device, up_axis=UP_VECTORS[up_axis])
        except ValueError as exc:
            raise InputError(f"prim {skin.path}: {exc}") from None
        self._solve_weights = {k: weights[k] for k in SOLVE_WEIGHTS if k in weights}
        self._allocate_frame_buffers(device)
        self.quality = None
        self.quality_rows: list[dict] = []
        self.unsettled_frames: list[float] = []

    def _allocate_frame_buffers(self, device: str) -> None:
        """Device buffers a frame reuses (pass 1's are made with the colliders): the previous frame's
        result and input (the fallback), the output points, the collapse check's strain sample, the frame record and its host mirror."""
        model, vec3 = self.deformer.model, self.deformer.model.vec3
        slots = strain_sample(model)
        owner = model.ring_owner[slots]
        neighbor = model.topology.ring_neighbors[slots]
        with wp.ScopedDevice(device):
            self._previous_result = wp.zeros(model.num_points, dtype=vec3)
            self._previous_raw = wp.zeros(model.num_points, dtype=vec3)
            self._local_points = wp.zeros(self.skin.num_points + 2, dtype=wp.vec3f)  # the points, then their extent
            self._local_points_only = self._local_points[: self.skin.num_points]
            extent_threads = min(256, max(self.skin.num_points, 1))
            self._extent_partials = (wp.zeros(extent_threads, dtype=wp.vec3d), wp.zeros(extent_threads, dtype=wp.vec3d))
            self._strain_sample = (wp.array(owner.astype(np.int32), dtype=wp.int32),
                                   wp.array(neighbor.astype(np.int32), dtype=wp.int32),
                                   wp.array(model.edge_rest_length[slots], dtype=wp.float64))
            self._record_partials = wp.zeros((min(256, max(self.skin.num_points, 1)), KF.RECORD_SIZE), dtype=wp.float64)
            self._record_device = wp.zeros(KF.RECORD_SIZE, dtype=wp.float64)
        self._record_host = wp.zeros(KF.RECORD_SIZE, dtype=wp.float64, device="cpu",
                                     pinned=wp.get_device(device).is_cuda)

    def measure_quality(self) -> None:
        """Record the skin-quality figures of every solved frame (``pyramid_warp.quality``) in its
        report row; bound here, from the rest pose the deformer uses."""
        self.quality = bind_quality(self.deformer.from_solver(self.deformer.model.rest_points),
                                    self.skin.face_vertex_counts, self.skin.face_vertex_indices,
                                    self.config.weld_tolerance, device=self.deformer.device)

    def frame_at(self, t: float) -> SolveFrame:
        """The frame frame ``t`` is solved in."""
        return self.fixed_frame if self.fixed_frame is not None else self.skin.solve_frame(t)

    def attach_colliders(self, stage: Usd.Stage, collider_paths: list[str], device: str) -> None:
        # Imported here so that a stage without colliders never needs the collision module.
        from ..collision.pipeline import CollisionPipeline
        from ..usd.colliders import read_colliders

        if self.fixed_frame is None:  # collisions carry state between frames: one frame for all
            self.fixed_frame = SolveFrame.world()
        # Collisions act on the solver's (welded) vertices, like the solve they feed.
        colliders = read_colliders(stage, collider_paths, device=device, frame=self.fixed_frame)
        # With dynamics, pass 1 runs per dynamics substep: collision_substeps steps in each.
        steps = self.config.collision_substeps * (self.config.substeps if self.config.dynamics else 1)
        self.collisions = CollisionPipeline(colliders, num_skin_points=self.deformer.num_solver_points,
                                            device=device, substeps=steps)
        self.previous_output = wp.zeros(self.deformer.num_solver_points, dtype=self.deformer.model.vec3, device=device)
        self._raw_input = wp.zeros(self.deformer.num_solver_points, dtype=self.deformer.model.vec3, device=device)
        if "collision_weight" in self.weights:
            welded_weight = self.deformer.to_solver(self.weights["collision_weight"])
            self.collision_weight = wp.array(welded_weight.astype(np.float32), dtype=wp.float32, device=device)

    def _time_step_at(self, t: float) -> float:
        """Seconds since the previous solved frame (the grid's stride on the first one): sub-frame
        samples make the steps uneven."""
        if self.config.time_step > 0.0 or self.previous_time is None or not self._time_codes_per_second:
            return self.time_step
        return (t - self.previous_time) / self._time_codes_per_second

    def launch(self, t: float, frame: SolveFrame, target: wp.array, host_points: HostFrame) -> None:
        """Enqueue frame ``t`` without waiting: collision pass 1, the solve (pass 2 inside), the output
        points in the mesh's local space and their extent copied into ``host_points`` (a
        :class:`~pyramid_warp.app.background_writer.HostFrame`, pinned on CUDA)
        and the frame record.  ``target`` is the input on the device, in the mesh's vertex order and
        in ``frame`` (``frame_at(t)``, which the output is taken back from).  :meth:`finish` waits for
        the device and builds the report row."""
        self._frame = (t, frame, target, host_points)
        contacts = None
        welded = self.collisions is not None
        time_step = self._time_step_at(t)
        solve_input = raw_input = target
        if welded:
            self.collisions.begin_frame(self.previous_time, t)
            raw_input = self._raw_input
            self.deformer.weld_on_device(target, raw_input)
            if self.config.dynamics:  # pass 1 runs in the dynamics substeps, from the skin's state
                self.collisions.set_weight(self.collision_weight)
                solve_input = raw_input
            else:
                history = self.previous_output if self.previous_time is not None else None
                solve_input = self.collisions.resolve_input(history, raw_input,
                                                            collision_weight=self.collision_weight)
            contacts = self.collisions
        self._solve_args = (solve_input, raw_input, contacts, time_step)
        self._preroll = None
        if self.config.dynamics and self.previous_time is None and self.config.preroll_frames:
            self._preroll = self._run_preroll(t, solve_input, raw_input, contacts, time_step)
        self._result = self._launch_solve(self.deformer, t, solve_input, contacts, time_step)
        self._enqueue_output(self._result)

    def finish(self) -> dict:
        """Wait for the frame :meth:`launch` enqueued; the fallback for a rolled-back solve; the report
        row (the host points are then ready to write)."""
        t, _, target, _ = self._frame
        solve_input, raw_input, contacts, time_step = self._solve_args
        stats = self._stats_of(self.deformer, t)
        result = self._result
        fallback = None
        self._decided_by = self.deformer
        if stats.rollbacks:
            result, fallback = self._fall_back(t, solve_input, raw_input, contacts, time_step, result)
            self._enqueue_output(result)
            wp.synchronize_device(self.deformer.device)  # the fallback's output and record copies
        self._keep_history(result)
        # The row describes the result that was kept: a kept re-solve's iterations, residual and
        # rollbacks (a frame re-solved cleanly has settled), beside the first solve's rollbacks.
        decided = self._decided_by
        kept = stats if decided is self.deformer else decided.stats
        residuals = [r for r in (s.final_residual for s in decided.substep_stats) if np.isfinite(r)]
        remaining = [r for r in (s.remaining_estimate for s in decided.substep_stats) if np.isfinite(r)]
        record = self._record_host.numpy()  # copied by now: reading the stats waited for the device
        row = {
            "iterations": int(kept.iterations),
            # The largest over the substeps; None (null in JSON) where nothing was measured: no
            # iteration ran or checks are off.
            "residual": float(max(residuals)) if residuals else None,
            # The distance to the converged result the residual stands for (README "Frame report").
            "remaining_estimate": float(max(remaining)) if remaining else None,
            "solve_ms": float(stats.solve_ms + (kept.solve_ms if kept is not stats else 0.0)),
            "converged": bool(kept.converged),
            "rollbacks": int(stats.rollbacks),
            "kept_rollbacks": int(kept.rollbacks),
            "frozen_vertices": int(np.asarray(stats.frozen_vertices).size),
            "max_displacement": float(record[KF.RECORD_DISPLACEMENT]),
            "strain_rms": float(record[KF.RECORD_STRAIN]),
            "input_strain_rms": float(record[KF.RECORD_INPUT_STRAIN]),
        }
        if fallback:
            row["fallback"] = fallback
        if self._preroll is not None:
            row["preroll"] = self._preroll
        if self.config.dynamics:
            row["dynamics"] = self._dynamics_row()
        if self.collisions is not None:
            row["collisions"] = {k: (float(v) if k == "max_penetration" else int(v))
                                 for k, v in self.collisions.frame_report().items()}
        if self.quality is not None:  # the report's quality figures read the frame back
            out = self.deformer.from_solver(result.numpy().astype(np.float64))
            row["quality"] = frame_quality(self.quality, out, target.numpy())
            self.quality_rows.append({**row["quality"], "time": t})
        if not self._settled(row):
            self.unsettled_frames.append(t)
        self.previous_time = t
        return row

    def _enqueue_output(self, result: wp.array) -> None:
        """The frame's device work after the solve: history for the next frame, the mesh-local output
        points and their copy to the host buffer, the frame record and its copy."""
        t, frame, target, host_points = self._frame
        deformer, device = self.deformer, self.deformer.device
        welded_input = self._welded_input()
        to_local = np.linalg.inv(frame.into(self.skin.local_to_world(t)))
        n = self.skin.num_points
        launch(KF.output_points, dim=n, device=device,
               inputs=[result, deformer.representative_device, wp.mat44d(to_local.T), self._local_points])
        lower, upper = self._extent_partials
        launch(KL.bounds_partials, dim=lower.shape[0], device=device, inputs=[self._local_points_only, lower, upper])
        launch(KF.extent_finish, dim=1, device=device, inputs=[lower, upper, self._local_points, n])
        wp.copy(host_points.packed, self._local_points)
        owner, neighbor, rest = self._strain_sample
        launch(KF.record_partials, dim=self._record_partials.shape[0], device=device,
               inputs=[result, welded_input, target, deformer.representative_device, owner, neighbor, rest,
                       self._record_partials])
        launch(KF.record_finish, dim=1, device=device,
               inputs=[self._record_partials, owner.shape[0], self._record_device])
        wp.copy(self._record_host, self._record_device)

    def _welded_input(self) -> wp.array:
        """This frame's input in the solver's order, before pass 1 (the collapse check's reference)."""
        return self._solve_args[1] if self.collisions is not None else self.deformer.solver.target

    def _keep_history(self, result: wp.array) -> None:
        """The frame's final result (and input) for the next frame: pass 1's history and the
        fallback's displacement.  Device copies, enqueued once the frame's result is decided."""
        wp.copy(self._previous_result, result)
        wp.copy(self._previous_raw, self._welded_input())
        if self.collisions is not None:
            wp.copy(self.previous_output, result)

    def _run_preroll(self, t: float, solve_input, raw_input, contacts, time_step: float) -> dict:
        """Step the first pose ``preroll_frames`` times, unwritten, so that the shot starts settled.
        Each step is checked like a frame (one wait a step, once a shot): a step the safeguard rolled
        back is stepped again by the fallback, so the shot never starts from a rolled-back state.
        Returns the report's account: the steps, how many rolled back and how many of those the
        re-solve did not settle."""
        rolled_back = unsettled = 0
        for _ in range(self.config.preroll_frames):
            result = self._launch_solve(self.deformer, t, solve_input, contacts, time_step)
            if self._stats_of(self.deformer, t).rollbacks:
                rolled_back += 1
                self._fall_back(t, solve_input, raw_input, contacts, time_step, result)
                unsettled += bool(self._decided_by.stats.rollbacks)
        return {"steps": int(self.config.preroll_frames), "rolled_back": rolled_back, "unsettled": unsettled}

    def _stats_of(self, deformer, t: float):
        """``deformer``'s last solve's stats (waits for the device); bad input named by frame."""
        try:
            return deformer.stats
        except ValueError as exc:
            raise InputError(f"prim {self.skin.path}, frame {t:g}: {exc}") from None

    def _launch_solve(self, deformer, t: float, solve_input, contacts, time_step: float) -> wp.array:
        try:
            return deformer.launch(solve_input, contacts=contacts, time_step=time_step,
                                   welded=self.collisions is not None, **self._solve_weights)
        except ValueError as exc:
            raise InputError(f"prim {self.skin.path}, frame {t:g}: {exc}") from None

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
        launch(KF.carry_displacement, dim=carried.shape[0], device=self.deformer.device,
               inputs=[self._welded_input(), self._previous_result, self._previous_raw, carried])
        if contacts is not None:  # the move from the previous result, resolved like an iteration's
            contacts.resolve_iterate(self.previous_output, carried)
        if dynamics:
            stepper.restart_frame(self.deformer.dynamic_state)
            stepper.settle(self.deformer.dynamic_state, carried)
        return carried, "kept the previous frame's displacement"

    def _safe(self):
        """The fallback deformer: the same mesh and settings, plain sweeps, more iterations."""
        if self._safe_deformer is None:
            import pyramid_warp as pw

            # Plain sweeps read only a tenfold rise as divergence (kernels.loop_control.finalize_check).
            config = dataclasses.replace(self.config, solver="jacobi",
                                         iterations=max(1, self.config.iterations) * FALLBACK_ITERATION_FACTOR)
            self._safe_deformer = pw.Deformer(self._rest, self.skin.face_vertex_counts, self.skin.face_vertex_indices,
                                              config=config, device=self._device, up_axis=UP_VECTORS[self._up_axis])
            # One dynamics state for the shot, whichever deformer steps a frame.
            self._safe_deformer.dynamic_state = self.deformer.dynamic_state
        return self._safe_deformer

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

    def _settled(self, row: dict) -> bool:
        if row.get("preroll", {}).get("unsettled"):  # the shot starts from a rolled-back state
            return False
        return self._converged(row) and not self._collapsed(row) or self._stretched_by_jiggle(row)

    def setting_to_try(self) -> str:
        """What to change when a frame does not settle: scale-safe heights where the mesh runs on
        absolute ones (they collapse coarse tubes), else more iterations."""
        if self.deformer.height_mode == "absolute":
            return "--set height_mode=scale_safe"
        return f"--iterations {2 * self.config.iterations}"

    def settle_report(self) -> dict | None:
        """The frames that did not settle and the setting to try, or None when all settled."""
        if not self.unsettled_frames:
            return None
        return {"mesh": str(self.skin.path), "frames": list(self.unsettled_frames), "try": self.setting_to_try(),
                "height_mode": self.deformer.height_mode}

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

    def state_record(self, input_path, device: str) -> dict:
        """Everything this skin needs to resume after the frame just solved (see shot_state)."""
        record = self.deformer.dynamic_state.to_arrays()
        record["fingerprint"] = np.array(self.fingerprint(input_path, device))
        record["previous_time"] = np.array(self.previous_time)
        record["previous_displacement"] = self._previous_result.numpy() - self._previous_raw.numpy()
        if self.previous_output is not None:
            record["previous_output"] = self.previous_output.numpy().copy()
        record["measures"] = np.array(json.dumps({"previous": self.previous_measures, "peak_energy": self.peak_energy}))
        return record

    def restore(self, record: dict, input_path, device: str) -> None:
        """Continue from a :meth:`state_record` (refused when the run differs from the saved one)."""
        if str(record["fingerprint"]) != self.fingerprint(input_path, device):
            raise InputError(f"--resume: prim {self.skin.path}: the saved state was made with other settings, "
                             "input, frame rate or device; rerun without --resume")
        self.deformer.dynamic_state.from_arrays(record)
        self.previous_time = float(record["previous_time"])
        # The fallback adds previous_result - previous_raw to a frame's input: keep the displacement.
        self._previous_result.assign(np.asarray(record["previous_displacement"]))
        self._previous_raw.zero_()
        if "previous_output" in record:
            self.previous_output.assign(np.asarray(record["previous_output"]))
        measures = json.loads(str(record["measures"]))
        self.previous_measures, self.peak_energy = measures["previous"], measures["peak_energy"]

    def fingerprint(self, input_path, device: str) -> str:
        return shot_state.run_fingerprint(self.config, num_points=self.skin.num_points, time_step=self.time_step,
                                          input_path=input_path, device=device)

    def frame_warnings(self, row: dict) -> list[str]:
        warnings = []
        dynamics = row.get("dynamics")
        if dynamics and dynamics["lag_share"] > self.config.lag_warning:
            warnings.append(f"{self.skin.path}: the skin lags {dynamics['lag_share']:.2%} of the diagonal behind the "
                            f"input (lag_warning {self.config.lag_warning:.2%})")
        if dynamics and dynamics["energy_grew"]:
            warnings.append(f"{self.skin.path}: the jiggle energy grew to {dynamics['jiggle_energy']:.4g} while the "
                            "input stood still (the dynamic step is not converging: more iterations or substeps)")
        if row["rollbacks"]:
            text = f"{self.skin.path}: the safeguard rolled back {row['rollbacks']} time(s)"
            warnings.append(f"{text}; {row['fallback']}" if row.get("fallback") else text)
        if self._stretched_by_jiggle(row):
            warnings.append(f"{self.skin.path}: the jiggle stretches the skin (edge strain {row['strain_rms']:.2g} against "
                            f"the input's {row['input_strain_rms']:.2g}); stiffen it: a higher jiggle_frequency, "
                            "jiggleFrequency or follow painted up")
        if not self._settled(row):
            why = (f"edge strain {row['strain_rms']:.2g} against the input's {row['input_strain_rms']:.2g}"
                   if self._collapsed(row) else f"final residual {row['residual'] or 0.0:.2g}, {row['kept_rollbacks']} rollback(s)")
            warnings.append(f"{self.skin.path}: did not settle ({why}); try {self.setting_to_try()}")
        if self.config.accuracy > 0.0 and not row["converged"]:
            estimate = row["remaining_estimate"]
            reached = "no estimate (nothing attracts the skin)" if estimate is None else f"estimate {estimate:.2g}"
            warnings.append(f"{self.skin.path}: accuracy {self.config.accuracy:g} not reached in {row['iterations']} "
                            f"iterations ({reached}); raise iterations, or accuracy to what the frame reached")
        elif self.config.tolerance > 0.0 and not row["converged"]:
            warnings.append(f"{self.skin.path}: not converged after {row['iterations']} iterations")
        pinched = row.get("collisions", {}).get("pinched", 0)
        if pinched:
            warnings.append(f"{self.skin.path}: {pinched} pinched vertex(es) resolved softly")
        return warnings
