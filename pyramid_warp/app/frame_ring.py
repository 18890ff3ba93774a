"""The frames handed to writer processes, in memory the frame loop and every writer process map:
the device's one copy of a solved frame lands there (app/writer_child.py says what the child does
with it, app/writer_pool.py how several writers share one ring).  The child maps the ring through
frame_layout.py alone: it starts without importing Warp, which this module needs."""

from __future__ import annotations

import ctypes
import dataclasses
import mmap
import os
from multiprocessing.connection import wait as wait_for_any

import numpy as np
import warp as wp

from .background_writer import HostFrame
from .frame_layout import frame_views, ring_bytes


class FrameRing:
    """The frames handed to writer processes, in memory they all map (``memory_file``, which each
    child was given at its start): per mesh, ``slots`` :class:`HostFrame` s over that memory,
    handed out by :meth:`acquire` to be filled in place (by the device's one copy of a solved
    frame) and reused once every writer the frame was handed to (:meth:`claim`) has authored it.
    The lowest free slot is taken, so while the writers keep up the same few slots come back, their
    pages mapped and warm in both processes; the frame loop waits only while every slot holds a
    frame not yet authored (several writers author out of order).  ``device`` is the frame loop's,
    whose copies fill the frames: always given, so that no ring goes unlocked by omission.  On a
    CUDA device the memory is page-locked where the driver allows (:func:`pin_host_memory`), so that
    copy runs asynchronously at full speed; where the driver refuses, :attr:`warning` says so and
    what to do, and the frames still arrive, each copy staged by the driver.

    The memory stays mapped while any of its frames is referenced (it is never unmapped under
    one); :meth:`close` undoes the page-locking."""

    def __init__(self, memory_file, num_points: dict, slots: int, *, device: str):
        if slots < 2:  # one being filled while the one before is authored (ring_frames)
            raise ValueError(f"a ring holds two frames or more, not {slots}")
        self.device = wp.get_device(device)
        self.num_points = {str(path): int(count) for path, count in num_points.items()}
        self.slots = int(slots)
        # Whole pages: what the driver page-locks.
        self.memory_bytes = -(-ring_bytes(self.num_points, self.slots) // mmap.PAGESIZE) * mmap.PAGESIZE
        os.ftruncate(memory_file.fileno(), self.memory_bytes)
        memory = mmap.mmap(memory_file.fileno(), self.memory_bytes)
        #: Why the memory is not page-locked for a CUDA device, and what to do (None: it is, or the
        #: device is the CPU): the run's warning.
        self.warning: str | None = None
        try:
            self._unpin = pin_host_memory(memory, self.device)
        except PageLockRefused as refusal:
            self._unpin = None
            self.warning = not_page_locked_warning(self.memory_bytes, self.slots, self.device, refusal)
        views = frame_views(memory, self.num_points, self.slots)
        self._frames = {
            path: [HostFrame(wp.array(view[slot], dtype=wp.vec3f, device="cpu", copy=False), view.shape[1] - 2, slot)
                   for slot in range(self.slots)]
            for path, view in views.items()}
        # Per mesh and slot: (writer, frames it must have authored) for each writer handed the slot's frame.
        self._claims = {path: [[] for _ in range(self.slots)] for path in self._frames}
        # Per mesh: the slots acquired and not handed over yet (no claim keeps them from reuse).
        self._held = {path: set() for path in self._frames}

    @property
    def pinned(self) -> bool:
        """Whether the memory is page-locked for a CUDA device's copies."""
        return self._unpin is not None

    def made_for(self, device) -> bool:
        """Whether this ring's memory was set up for ``device``'s copies."""
        return wp.get_device(device) == self.device

    def acquire(self, path) -> HostFrame:
        """A frame of mesh ``path`` to fill: the lowest slot whose last frame every writer handed it
        has authored, by the answers the writers have sent; while there is none, waits for the next
        answer of a writer that still holds one.  It is the caller's until handed over
        (:meth:`claim`)."""
        key = str(path)
        claims, held = self._claims[key], self._held[key]
        if len(held) == self.slots:  # nothing to wait for: no writer holds a slot
            raise RuntimeError(f"{path}: all {self.slots} frames of the ring are taken and none handed over")
        while True:
            for writer in {writer for slot_claims in claims for writer, _ in slot_claims}:
                writer.read_answers()
            slot = next((slot for slot in range(self.slots) if slot not in held
                         and all(writer.has_authored(frames) for writer, frames in claims[slot])), None)
            if slot is not None:
                break
            wait_for_any({writer for slot in range(self.slots) if slot not in held
                          for writer, frames in claims[slot] if not writer.has_authored(frames)})
        claims[slot] = []
        held.add(slot)
        return self._frames[key][slot]

    def frame_of(self, path, local_points, extent=None) -> HostFrame:
        """The frame to hand over for mesh ``path``: ``local_points`` itself when it is one of this
        ring's frames (filled in place), else the next frame (:meth:`acquire`) holding a copy of
        ``local_points`` ((N, 3)) and ``extent`` ((2, 3); without it, the frame says it has none)."""
        frames = self._frames.get(str(path), ())
        if (isinstance(local_points, HostFrame) and local_points.slot is not None and local_points.slot < len(frames)
                and local_points.packed is frames[local_points.slot].packed):
            return local_points
        count = self.num_points[str(path)]
        if np.shape(local_points) != (count, 3):
            raise ValueError(f"{path}: {np.shape(local_points)} points handed over, the mesh has ({count}, 3)")
        frame = self.acquire(path)
        frame.points()[:] = local_points
        if extent is None:
            return dataclasses.replace(frame, has_extent=False)
        frame.extent()[:] = extent
        return frame

    def claim(self, path, slot: int, writer, frames: int) -> None:
        """``slot`` of mesh ``path`` is handed to ``writer`` (a WriterProcess: its ``read_answers``
        and ``has_authored`` are what the ring asks of it): keep it from reuse until that writer has
        authored ``frames`` frames."""
        key = str(path)
        self._held[key].discard(slot)
        self._claims[key][slot].append((writer, frames))

    def close(self) -> None:
        """Undo the page-locking (after the device's last copy into it)."""
        if self._unpin is not None:
            unpin, self._unpin = self._unpin, None
            unpin()


def ring_frames(num_points: dict, wanted: int, max_bytes: int | None, frames_in_flight: int) -> int:
    """How many frames a ring of meshes of ``num_points`` holds: ``wanted``, or as many as fit in
    ``max_bytes`` (their points and extents; None: no bound) where that is fewer.  Never fewer than
    the frame loop holds at once, though, which a ring that small could not hand it: each of its
    ``frames_in_flight`` solved frames (1 or 2) being filled, and the frame written before them,
    which waits to be handed over until the next one is launched (background_writer.ProcessHandoff).
    Only a mesh too big for that many frames in ``max_bytes`` exceeds the bound, by those frames."""
    fits = int(wanted) if max_bytes is None else min(int(wanted), max_bytes // ring_bytes(num_points, 1))
    return max(int(frames_in_flight) + 1, fits)


#: cuMemHostRegister's flag: the page-locking holds for every CUDA context.
_CU_MEMHOSTREGISTER_PORTABLE = 1


class PageLockRefused(RuntimeError):
    """The CUDA driver did not page-lock the memory; the message says what it answered."""


def not_page_locked_warning(memory_bytes: int, slots: int, device, refusal: PageLockRefused) -> str:
    """The run's warning for a ring of ``slots`` frames in ``memory_bytes`` that ``device``'s driver
    would not page-lock: what happened, what it costs, and the ways out (a smaller ring, or more
    host memory the driver may lock)."""
    return (f"the {memory_bytes / 2**20:.1f} MB ring of {slots} frames the USD writer reads is not page-locked "
            f"for {device}'s copies ({refusal}): each frame's copy from the device is staged by the driver and "
            f"waits for it, slower than an asynchronous copy; hand the writers a smaller ring (a smaller "
            f"--save-every; with several writer processes, fewer --writers), or give the job more host memory "
            f"to lock (the driver locks it itself, whatever `ulimit -l` says: free memory on the host, or raise "
            f"the memory limit of the container or VM the job runs in)")


def _cuda_driver():
    """The CUDA driver's cuMemHostRegister and cuMemHostUnregister, typed, and a function that
    names a ``CUresult`` (cuGetErrorName)."""
    try:
        driver = ctypes.CDLL("libcuda.so.1")
        register, unregister = driver.cuMemHostRegister_v2, driver.cuMemHostUnregister
        get_error_name = driver.cuGetErrorName
    except (OSError, AttributeError) as error:
        raise PageLockRefused(f"the CUDA driver library offers no cuMemHostRegister: {error}") from None
    register.argtypes, register.restype = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_uint], ctypes.c_int
    unregister.argtypes, unregister.restype = [ctypes.c_void_p], ctypes.c_int
    get_error_name.argtypes, get_error_name.restype = [ctypes.c_int, ctypes.POINTER(ctypes.c_char_p)], ctypes.c_int

    def error_name(status: int) -> str:
        name = ctypes.c_char_p()
        known = get_error_name(status, ctypes.byref(name)) == 0 and name.value
        return f"{name.value.decode()} ({status})" if known else f"CUDA error {status}"

    return register, unregister, error_name


def pin_host_memory(memory: mmap.mmap, device):
    """Page-lock ``memory`` for CUDA ``device``'s copies (the CUDA driver's cuMemHostRegister), as
    Warp's pinned arrays are, so that a copy from the device into it is asynchronous and runs at
    full speed.  Returns the function that undoes it (waiting for the device first), or None on a
    CPU device.  Raises :class:`PageLockRefused` where the driver refuses (the copies into the
    memory then wait for the device).  The driver page-locks shared memory
    (``writer_process.anonymous_memory_file``'s memfd, tmpfs) but not a mapping of a file on disk."""
    device = wp.get_device(device)
    if not device.is_cuda:
        return None
    register, unregister, error_name = _cuda_driver()
    address = np.frombuffer(memory, dtype=np.uint8).ctypes.data
    with wp.ScopedDevice(device):
        status = register(address, len(memory), _CU_MEMHOSTREGISTER_PORTABLE)
    if status != 0:
        raise PageLockRefused(f"cuMemHostRegister of {len(memory)} bytes returned {error_name(status)}")

    def unpin() -> None:
        wp.synchronize_device(device)
        with wp.ScopedDevice(device):
            unregister(address)

    return unpin
