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
from ..settings import UP_VECTORS, SolverConfig
from ..solver.output import FrameOutput
from ..usd.reader import SkinSource, SolveFrame
from . import shot_state
from .background_writer import HostFrame
from .fallback import RollbackFallback
from .frame_row import FrameReport
from .in_flight import InFlightFrames, Launched
from .settle import SettleVerdicts


class SkinJob(InFlightFrames, RollbackFallback, SettleVerdicts, FrameReport):
    """A skin being deformed: its Deformer, painted maps, collisions and per-frame statistics.

    Solve frame: each frame is solved in ``skin.solve_frame(t)`` (world space translated to the
    mesh), so the precision never depends on the distance from the origin.  A job that carries
    state from one frame to the next (collisions, dynamics) keeps the first frame's, ``fixed_frame``,
    so that its history stays in one space.

    Mixed in from modules of their own: the frames launched and not finished, and the buffers of
    those in flight (:class:`~.in_flight.InFlightFrames`), the fallback for a solve the safeguard
    rolled back (:class:`~.fallback.RollbackFallback`), whether each frame settled
    (:class:`~.settle.SettleVerdicts`) and each frame's report row (:class:`~.frame_row.FrameReport`).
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

    def _allocate_frame_buffers(self, device: str) -> None:
        """Device buffers a frame reuses (pass 1's are made with the colliders): the previous frame's
        result and input (the fallback) and the output stage's (the points, the frame record)."""
        model = self.deformer.model
        with wp.ScopedDevice(device):
            self._previous_result = wp.zeros(model.num_points, dtype=model.vec3)
            self._previous_raw = wp.zeros(model.num_points, dtype=model.vec3)
        self.output = FrameOutput(model, self.deformer.representative_device, self.skin.num_points, device)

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
