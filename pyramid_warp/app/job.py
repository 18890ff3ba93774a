"""One ``SkinJob`` per deformed mesh: its Deformer, painted maps, (only when colliders are selected)
its CollisionPipeline, the frame it is solved in, each frame's launch and finish, and the state it
leaves to resume from."""

from __future__ import annotations

import json

import numpy as np
import warp as wp
from pxr import Usd

from ..core.maps import PaintedMaps
from ..deformer import Deformer
from ..errors import InputError
from ..quality import bind_quality, frame_quality, summarize_frames
from ..settings import UP_VECTORS, SolverConfig
from ..solver.dynamics import energy_grew
from ..solver.output import FrameOutput
from ..usd.reader import SkinSource, SolveFrame
from . import shot_state
from .background_writer import HostFrame
from .fallback import RollbackFallback
from .in_flight import InFlightFrames, Launched
from .settle import SettleVerdicts


class SkinJob(InFlightFrames, RollbackFallback, SettleVerdicts):
    """A skin being deformed: its Deformer, painted maps, collisions and per-frame statistics.

    Solve frame: each frame is solved in ``skin.solve_frame(t)`` (world space translated to the
    mesh), so the precision never depends on the distance from the origin.  A job that carries
    state from one frame to the next (collisions, dynamics) keeps the first frame's, ``fixed_frame``,
    so that its history stays in one space.

    Mixed in from modules of their own: the frames launched and not finished, and the buffers of
    those in flight (:class:`~.in_flight.InFlightFrames`), the fallback for a solve the safeguard
    rolled back (:class:`~.fallback.RollbackFallback`) and whether each frame settled
    (:class:`~.settle.SettleVerdicts`).
    """

    def __init__(self, skin: SkinSource, config: SolverConfig, rest: np.ndarray, rest_source: str,
                 weights: dict, device: str, time_step: float, up_axis: str = "Y",
                 fixed_frame: SolveFrame | None = None, time_codes_per_second: float | None = None,
                 on_bind_step=None, preset: str = "production"):
        """``on_bind_step``: passed to :class:`~pyramid_warp.Deformer` (a line per bind step);
        ``preset``: the preset ``config`` starts from (reported beside its overrides)."""
        super().__init__()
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
        try:
            self.deformer = Deformer(rest, skin.face_vertex_counts, skin.face_vertex_indices, config=config,
                                     device=device, up_axis=UP_VECTORS[up_axis], on_bind_step=on_bind_step)
        except ValueError as exc:
            raise InputError(f"prim {skin.path}: {exc}") from None
        self._solve_maps = PaintedMaps.of(weights)
        self._allocate_frame_buffers(device)
        self.quality = None
        self.quality_rows: list[dict] = []

    def _allocate_frame_buffers(self, device: str) -> None:
        """Device buffers a frame reuses (pass 1's are made with the colliders): the previous frame's
        result and input (the fallback) and the output stage's (the points, the frame record)."""
        model = self.deformer.model
        with wp.ScopedDevice(device):
            self._previous_result = wp.zeros(model.num_points, dtype=model.vec3)
            self._previous_raw = wp.zeros(model.num_points, dtype=model.vec3)
        self.output = FrameOutput(model, self.deformer.representative_device, self.skin.num_points, device)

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
        steps = self.config.collision_substeps * (self.config.dynamics_substeps if self.config.dynamics else 1)
        # The welded polygons tell pass 1 which side of the skin a collider is on (capture).
        welding = self.deformer.welding
        self.collisions = CollisionPipeline(colliders, num_skin_points=self.deformer.num_solver_points,
                                            device=device, substeps=steps,
                                            face_vertex_counts=welding.face_vertex_counts,
                                            face_vertex_indices=welding.face_vertex_indices)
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

    def launch(self, t: float, frame: SolveFrame, target: wp.array, host_points: HostFrame,
               in_flight: bool = False) -> None:
        """Enqueue frame ``t`` without waiting: collision pass 1, the solve (pass 2 inside), the output
        points in the mesh's local space and their extent copied into ``host_points`` (a
        :class:`~pyramid_warp.app.background_writer.HostFrame`, pinned on CUDA)
        and the frame record.  ``target`` is the input on the device, in the mesh's vertex order and
        in ``frame`` (``frame_at(t)``, which the output is taken back from).  :meth:`finish` waits for
        the device and builds the report row.

        ``in_flight`` (quasi-static only; see :attr:`can_overlap`): the next frame may be launched
        before this one's :meth:`finish`.  Everything the host reads of the frame is then copied into
        buffers of its own (one set for each of the two frames in flight), what the next frame needs
        (the history) is enqueued now, and the state the frame started from is kept, so that a frame
        the safeguard rolled back (or whose input is not finite) is solved again, once the device has
        done the frame after it, exactly as the serial loop solves it (:meth:`finish`)."""
        if in_flight and not self.can_overlap:
            raise ValueError(f"prim {self.skin.path}: a dynamic frame cannot be launched in flight")
        slot = self._free_slot() if in_flight else None
        launched = Launched(t, frame, target, host_points, self.previous_time, slot)
        if slot is not None:
            for kept, live in zip(slot.carried, self._carried_arrays()):
                wp.copy(kept, live)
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
        self._solve_args = launched.solve_args = (solve_input, raw_input, contacts, time_step)
        if self.config.dynamics and self.previous_time is None and self.config.preroll_frames:
            launched.preroll = self._run_preroll(t, solve_input, raw_input, contacts, time_step)
        record = None if slot is None else slot.step
        launched.result = self._launch_solve(self.deformer, t, solve_input, contacts, time_step, record)
        self._enqueue_output(launched.result, None if slot is None else slot.record_host)
        if slot is not None:  # what finish reads, and what the next frame starts from
            if slot.collision_report is not None:
                self.collisions.enqueue_report(slot.collision_report)
            if slot.quality is not None:
                for host, source in zip(slot.quality, (launched.result, target)):
                    wp.copy(host, source)
            self._keep_history(launched.result)
            self.previous_time = t
            if slot.step.event is not None:  # on the stream the frame was enqueued on
                wp.get_stream(self.deformer.device).record_event(slot.step.event)
        self._launched.append(launched)

    def finish(self) -> dict:
        """Wait for the frame launched first of those not finished; the fallback for a rolled-back
        solve; the report row (the host points are then ready to write)."""
        launched = self._launched.popleft()
        slot = launched.slot
        if slot is None:
            return self._finish_serial(launched)
        slot.step.wait()
        if not slot.step.input_finite:
            return self._solve_again(launched)
        self.deformer.collect(slot.step)
        stats = self._stats_of(self.deformer, launched.t)
        if stats.rollbacks:
            return self._solve_again(launched)
        self._decided_by = self.deformer
        collisions = None if slot.collision_report is None else self.collisions.read_report(slot.collision_report, launched.t)
        result, target = slot.quality if slot.quality is not None else (None, None)
        return self._row(launched, stats, None, self.output.record(slot.record_host), collisions, result, target)

    def _finish_serial(self, launched: Launched) -> dict:
        """:meth:`finish` of a frame launched alone: its stats, its fallback, its history."""
        t = launched.t
        solve_input, raw_input, contacts, time_step = launched.solve_args
        stats = self._stats_of(self.deformer, t)
        result = launched.result
        fallback = None
        self._decided_by = self.deformer
        if stats.rollbacks:
            result, fallback = self._fall_back(t, solve_input, raw_input, contacts, time_step, result)
            self._enqueue_output(result)
            wp.synchronize_device(self.deformer.device)  # the fallback's output and record copies
        self._keep_history(result)
        record = self.output.record()  # copied by now: reading the stats waited for the device
        collisions = None if self.collisions is None else self.collisions.frame_report()
        row = self._row(launched, stats, fallback, record, collisions, result, launched.target)
        self.previous_time = t
        return row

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

    def _enqueue_output(self, result: wp.array, record_host: wp.array | None = None) -> None:
        """The frame's device work after the solve: the mesh-local output points and their copy to the
        host buffer, the frame record and its copy (into ``record_host``; default the output's)."""
        t, frame, target, host_points = self._frame
        to_local = np.linalg.inv(frame.into(self.skin.local_to_world(t)))
        self.output.enqueue(result, self._welded_input(), target, to_local, host_points.packed, record_host)

    def _welded_input(self) -> wp.array:
        """This frame's input in the solver's order, before pass 1 (the collapse check's reference)."""
        return self._solve_args[1] if self.collisions is not None else self.deformer.input_state.points

    def _keep_history(self, result: wp.array) -> None:
        """The frame's final result (and input) for the next frame: pass 1's history and the
        fallback's displacement.  Device copies, enqueued once the frame's result is decided (in
        flight, with its first result at its launch: a frame solved again enqueues them again)."""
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

    def _launch_solve(self, deformer, t: float, solve_input, contacts, time_step: float, record=None) -> wp.array:
        try:
            return deformer.launch(solve_input, maps=self._solve_maps, contacts=contacts, time_step=time_step,
                                   welded=self.collisions is not None, record=record)
        except ValueError as exc:
            raise InputError(f"prim {self.skin.path}, frame {t:g}: {exc}") from None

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
        """Everything this skin needs to resume after the frame just solved (see shot_state): the
        dynamics state, and the history the next frame's collisions and fallback start from."""
        state = self.deformer.dynamic_state
        record = {} if state is None else state.to_arrays()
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
        if self.deformer.dynamic_state is not None:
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
