"""The frames a :class:`~pyramid_warp.app.job.SkinJob` has launched and not finished: the record of
each, and for two frames in flight the buffers each keeps apart from the next frame's, the device
state it started from, and the re-solve of an in-flight frame that must be solved again, exactly as
the serial loop solves it."""

from __future__ import annotations

import collections
from dataclasses import dataclass

import warp as wp

from ..solver.state import StepRecord
from ..usd.reader import SolveFrame
from .background_writer import HostFrame


@dataclass
class FrameSlot:
    """The buffers a frame in flight keeps apart from the next frame's: its solve's stats (and, on
    CUDA, the event that ends its device work), its frame record and collision report on the host,
    the device state it started from (``InFlightFrames._carried_arrays``) and, where the report measures
    skin quality, its result and input on the host."""

    step: StepRecord
    record_host: wp.array
    collision_report: tuple | None
    carried: list
    quality: tuple[wp.array, wp.array] | None


@dataclass
class Launched:
    """A frame launched and not finished: its time, solve frame, input and host buffer, the
    previous solved frame's time when it was launched, and its slot (None: launched alone)."""

    t: float
    frame: SolveFrame
    target: wp.array
    host_points: HostFrame
    previous_time: float | None
    slot: FrameSlot | None
    solve_args: tuple = ()
    result: wp.array | None = None
    preroll: dict | None = None


class InFlightFrames:
    """A job's frames launched and not finished, first launched first (``SkinJob.launch`` adds one,
    ``SkinJob.finish`` takes one), and the two sets of buffers of the frames in flight, made on
    first use; reads the job's deformer, output, collisions, quality and history."""

    def __init__(self):
        super().__init__()
        self._launched: collections.deque[Launched] = collections.deque()  # launched, not finished
        self._slots: list[FrameSlot] = []  # the buffers of the frames in flight (launch)

    @property
    def can_overlap(self) -> bool:
        """Whether this job's frames may be launched in flight (``SkinJob.launch``).  Not with dynamics:
        the stepper keeps one set of what the host reads after a frame (its substeps' records, its
        frame measures) and one copy of the state the frame started from, which a rolled-back
        frame's fallback restarts from; the next frame's launch would overwrite them all."""
        return not self.config.dynamics

    def _carried_arrays(self) -> list[wp.array]:
        """The device state a frame starts from and leaves for the next: the history (the fallback's
        displacement, pass 1's start) and the collision records kept across frames."""
        arrays = [self._previous_result, self._previous_raw]
        if self.collisions is not None:
            arrays += [self.previous_output, *self.collisions.carried_arrays()]
        return arrays

    def _free_slot(self) -> FrameSlot:
        """The buffers of a frame in flight that no launched frame holds (two sets, made on first use)."""
        if not self._slots:
            with wp.ScopedDevice(self.deformer.device):
                self._slots = [FrameSlot(
                    step=self.deformer.solver.new_step_record(),
                    record_host=self.output.new_record_host(),
                    collision_report=None if self.collisions is None else self.collisions.new_report_host(),
                    carried=[wp.empty_like(a) for a in self._carried_arrays()],
                    quality=None if self.quality is None else self._quality_hosts())
                    for _ in range(2)]
        held = [launched.slot for launched in self._launched]
        return next(slot for slot in self._slots if all(slot is not h for h in held))

    def _quality_hosts(self) -> tuple[wp.array, wp.array]:
        """Host buffers (pinned on CUDA) for a frame's result and input, which the quality figures
        read: a read of the device arrays would wait for the frame launched after it too."""
        pinned = wp.get_device(self.deformer.device).is_cuda
        result, target = self.deformer.result_state.points, self.skin.num_points
        return (wp.empty(result.shape, dtype=result.dtype, device="cpu", pinned=pinned),
                wp.empty(target, dtype=wp.vec3, device="cpu", pinned=pinned))

    def _solve_again(self, launched: Launched) -> dict:
        """Frame ``launched`` (in flight) as the serial loop solves it: once the device has done the
        frames launched after it, they are dropped, the frame is solved again from the state it
        started from (and falls back, or raises for a non-finite input, as the serial loop does),
        and they are launched again."""
        wp.synchronize_device(self.deformer.device)
        later, self._launched = list(self._launched), collections.deque()
        for kept, live in zip(launched.slot.carried, self._carried_arrays()):
            wp.copy(live, kept)
        self.previous_time = launched.previous_time
        self.launch(launched.t, launched.frame, launched.target, launched.host_points)
        row = self.finish()
        for frame in later:
            self.launch(frame.t, frame.frame, frame.target, frame.host_points, in_flight=True)
        return row
