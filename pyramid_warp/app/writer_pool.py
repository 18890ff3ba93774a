"""USD authoring by several writer processes, for meshes one writer cannot keep up with.

One :class:`~pyramid_warp.app.writer_process.WriterProcess` authors a frame of a million points
in tens of milliseconds (new Vt arrays, velocities, the crate file's saves), which caps the frame
loop there however fast the device solves.  A :class:`WriterPool` of N such processes splits the
shot's frames into blocks of :data:`BLOCK_FRAMES`, dealt round-robin (block ``b`` to writer
``b % N``), so that N blocks are authored at once while the loop streams frames in order.  Each
writer authors its blocks into one clip layer, ``<OUTPUT stem>.clip<k>.usdc`` beside the output,
and the output itself is a delta layer of the same over specs that holds no samples: on each root
prim, a value-clip set makes clip ``b % N`` active over block ``b``, with a manifest
(``<OUTPUT stem>.manifest.usda``) beside it, as ``stitch`` assembles a farm's chunks.  The preview,
the delta's metadata and the way a user layers it over the input are unchanged.

The composed samples are the single writer's, bit for bit, at every written time and between them:

* Velocities are central differences over the written times: each writer is also handed the frame
  before each of its blocks and the one after it, which it uses for those differences only and
  does not author (with every mesh's velocities off, they are not sent).
* Between a block's last frame and the next block's first, USD interpolates the two samples, each
  read from the clip active at its time: the two a single layer holds.
* The clip times map stage time to itself with a pair at every written time, so no sample is
  read at an interpolated clip time.

The frames come in one :class:`~pyramid_warp.app.frame_ring.FrameRing` that every writer
maps, filled in place by the device's copy: a frame handed to two writers (a block's neighbour) is
not copied again, and its slot is reused once both have authored it.  A block's frames wait there
until authored, so the ring holds ``BLOCK_FRAMES + 3`` frames a writer (about 1.1 GB for 8 writers
of a million points), within :data:`POOL_RING_BYTES`.  Errors, signals and aborts behave as one
writer's: the first error any writer sends surfaces at the frame loop's next call, and leaving the
pool's ``with`` block without :meth:`WriterPool.finish` stops every writer.
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path

from pxr import Sdf

from ..errors import InputError
from ..usd.clips import clip_manifest, clip_set, manifest_path_for
from ..usd.provenance import PROVENANCE_KEY, TOOL, stamp_layer
from ..usd.writer import DeltaLayerWriter, MeshOutput
from .frame_ring import FrameRing, ring_frames
from .writer_process import WriterProcess

#: Frames a writer authors in a row.  Each block costs the frame loop two more frames to hand over
#: (its neighbours, for the velocities), so longer blocks waste less; but a block waits in its
#: writer's ring while the others author theirs, so longer blocks take more memory.
BLOCK_FRAMES = 8
#: Automatic writer count: one writer below this many points a frame (all meshes together) ...
POOL_FROM_POINTS = 50_000
#: ... and above it one writer per this many points a frame, at least two (docs/outputs.md says
#: why) ...
POINTS_PER_WRITER = 125_000
#: ... and at most this many, nor more than the cores left beside the frame loop.
MAX_AUTO_WRITERS = 8
#: Cores the frame loop's own process needs (its thread, the device driver's).
FRAME_LOOP_CORES = 2
#: The most memory the writers' ring takes: a block and its neighbours (``BLOCK_FRAMES + 3``
#: frames) a writer, up to this; meshes too big for that get a shorter ring, and the frame loop then
#: waits for a block's writer sooner (never shorter than the frames the loop holds at once:
#: ``frame_ring.ring_frames``).
POOL_RING_BYTES = 2 << 30


def clip_path_for(output: Path, index: int) -> Path:
    """``shot.usdc``, writer 1 -> ``shot.clip1.usdc`` beside it (always usdc: the samples' layers)."""
    return output.with_name(f"{output.stem}.clip{index}.usdc")


def writer_count(requested: int | None, mode: str, points_per_frame: int, frames: int,
                 one_layer_reason: str | None = None, cores: int | None = None) -> int:
    """How many writer processes a run uses: ``requested`` (``--writers``; None: automatic), in
    authoring mode ``mode``, for ``points_per_frame`` points in all written each of ``frames``
    frames.  Automatic: one where authoring does not run in processes, below
    :data:`POOL_FROM_POINTS` points a frame, or where ``one_layer_reason`` says the run must write
    one layer; else one per :data:`POINTS_PER_WRITER` points, 2 to :data:`MAX_AUTO_WRITERS`, within
    the cores beside the frame loop.  Never more than the shot has blocks.  Raises InputError for a
    request the run cannot honour."""
    blocks = max(1, math.ceil(frames / BLOCK_FRAMES))
    if requested is not None:
        if requested < 1:
            raise InputError(f"--writers {requested}: give a count of 1 or more")
        if requested > 1 and mode != "process":
            raise InputError(f"--writers {requested}: several writers are processes of their own; authoring "
                             f"{mode!r} runs in this one (use --authoring process or auto, or --writers 1)")
        if requested > 1 and one_layer_reason is not None:
            raise InputError(f"--writers {requested}: {one_layer_reason}; use --writers 1")
        return min(requested, blocks)
    if mode != "process" or one_layer_reason is not None or points_per_frame < POOL_FROM_POINTS:
        return 1
    if cores is None:  # the cores this process may run on (a container's or a farm slot's limit)
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    wanted = max(2, math.ceil(points_per_frame / POINTS_PER_WRITER))
    return max(1, min(wanted, MAX_AUTO_WRITERS, cores - FRAME_LOOP_CORES, blocks))


def frame_recipients(index: int, frames: int, writers: int, velocities: bool) -> list[tuple[int, bool, bool]]:
    """Who is handed frame ``index`` (0-based) of ``frames``: (writer, authors it, begins a run),
    the run being a block with the frames around it (module doc)."""
    block, offset = divmod(index, BLOCK_FRAMES)
    last_block = (frames - 1) // BLOCK_FRAMES
    owner = block % writers
    recipients = [(owner, True, offset == 0 and (block == 0 or not velocities))]
    if velocities and block > 0 and offset == 0:  # for the velocity of the previous block's last frame
        recipients.append(((block - 1) % writers, False, False))
    if velocities and block < last_block and offset == BLOCK_FRAMES - 1:  # for the next block's first velocity
        recipients.append(((block + 1) % writers, False, True))
    return recipients


class WriterPool:
    """``writers`` writer processes authoring one run's frames into clip layers, and the delta
    layer that reads them: the interface of :class:`WriterProcess` (``write``, ``end_frame``,
    ``flush``, ``finish``, ``abort``, ``busy_s``), for the frame loop's process hand-over.

    ``first`` is a writer process already started (deform starts one before reading, so that its
    imports overlap); the others start here, mapping its memory file (the pool's one ring).
    :meth:`open` takes the arguments of :meth:`WriterProcess.open`, the plan having registered
    :func:`clip_path_for` each writer and :func:`manifest_path_for` the output, and the number of
    frames that will be written.
    """

    def __init__(self, first: WriterProcess, writers: int):
        if writers < 2:
            raise ValueError("a pool has two writers or more")
        self._index = None
        self._finished = False
        self._recipients = None
        self._frame = 0
        self._ring = None
        self.times: list[float] = []
        self._writers = [first]
        try:
            for _ in range(writers - 1):
                self._writers.append(WriterProcess(memory_file=first.memory_file))
        except BaseException:
            self.abort()
            raise

    @property
    def count(self) -> int:
        return len(self._writers)

    @property
    def warnings(self) -> list[str]:
        """What the run's report should warn about the pool after :meth:`open`: its ring not
        page-locked for the device (:attr:`FrameRing.warning`)."""
        return [self._ring.warning] if self._ring is not None and self._ring.warning else []

    @property
    def busy_s(self) -> float:
        """Seconds of USD authoring so far, summed over the writers."""
        return sum(writer.busy_s for writer in self._writers)

    def wait_ready(self) -> None:
        for writer in self._writers:
            writer.wait_ready()

    def open(self, output_path, input_path, input_layer, metrics, meshes: list[MeshOutput], num_points: dict, plan,
             frames: int, preview_path=None, save_every: int | None = None,
             provenance: dict | None = None, *, device: str, frames_in_flight: int) -> "WriterPool":
        """Start every writer's clip layer and, here, the delta layer (written at :meth:`finish`);
        ``frames``: how many frames the run writes; ``device`` and ``frames_in_flight``: the frame
        loop's, whose copies fill the frames (the ring is page-locked for a CUDA device) and who
        holds ``frames_in_flight + 1`` of them at once (the ring's fewest).  Returns this pool."""
        self.output_path = Path(os.path.abspath(output_path))
        self._plan = plan
        self._frames = int(frames)
        self._velocities = any(mesh.velocities for mesh in meshes)
        self._provenance = provenance
        self._roots = sorted({Sdf.Path(str(mesh.spec_path)).GetPrefixes()[0] for mesh in meshes})
        self.clip_paths = [clip_path_for(self.output_path, k + 1) for k in range(self.count)]
        self.manifest_path = manifest_path_for(self.output_path)
        slots = ring_frames(num_points, self.count * (BLOCK_FRAMES + 3), POOL_RING_BYTES, frames_in_flight)
        self._ring = FrameRing(self._writers[0].memory_file, num_points, slots, device=device)
        for writer, clip in zip(self._writers, self.clip_paths):
            writer.open(clip, input_path, input_layer, metrics, meshes, num_points, plan, save_every=save_every,
                        provenance=provenance, provenance_role="clip", device=device,
                        frames_in_flight=frames_in_flight, ring=self._ring)
        self._index = DeltaLayerWriter(self.output_path, input_path, input_layer, metrics, meshes, plan,
                                       preview_path=preview_path, provenance=provenance)
        return self

    def frame_buffer(self, path):
        """The ring's next frame of mesh ``path`` to fill (WriterProcess.frame_buffer)."""
        return self._ring.acquire(path)

    def write(self, path, t: float, local_points, extent=None) -> None:
        """Hand mesh ``path``'s frame at ``t`` (a frame of :meth:`frame_buffer`, or points copied
        into the ring once) to the writers that need it (module doc)."""
        if self._recipients is None:
            if self._frame >= self._frames:
                raise ValueError(f"frame {t:g} is past the {self._frames} frames the pool was opened for")
            self._recipients = frame_recipients(self._frame, self._frames, self.count, self._velocities)
            for writer, _, begins_run in self._recipients:
                if begins_run:
                    self._writers[writer].begin_run()
        frame = self._ring.frame_of(path, local_points, extent)  # one copy into the ring at most
        for writer, author, _ in self._recipients:
            self._writers[writer].write(path, t, frame, author=author)

    def end_frame(self, t: float) -> None:
        for writer, author, _ in self._recipients or ():
            self._writers[writer].end_frame(t, author=author)
        self._recipients = None
        self._frame += 1
        self.times.append(float(t))

    def flush(self) -> None:
        """Wait until every frame handed over is authored, by every writer."""
        for writer in self._writers:
            writer.flush()

    def finish(self) -> None:
        """Have every writer finish its clip layer (at once), then write the manifest, the delta
        layer and the preview to their temporaries; the run's OutputPlan renames them all."""
        if self._frame != self._frames:
            raise ValueError(f"{self._frame} frames written, the pool was opened for {self._frames}")
        for writer in self._writers:
            writer.request_finish()
        for writer in self._writers:
            writer.wait_finished()
        folder = self.output_path.parent
        clips = [Sdf.Layer.OpenAsAnonymous(str(self._plan.written(clip))) for clip in self.clip_paths]
        manifest = clip_manifest(clips, self._roots)
        del clips
        if self._provenance is not None:
            stamp_layer(manifest, self._provenance, "manifest")
        manifest_temporary = self._plan.temporary(self.manifest_path)
        if not manifest.Export(str(manifest_temporary)):
            raise OSError(f"cannot write {manifest_temporary}")
        blocks = range(math.ceil(self._frames / BLOCK_FRAMES))
        self._index.author_clips(
            clip_set([os.path.relpath(clip, folder) for clip in self.clip_paths],
                     [(self.times[b * BLOCK_FRAMES], b % self.count) for b in blocks], self.times,
                     os.path.relpath(self.manifest_path, folder)),
            self.times)
        self._index.finish()
        self._finished = True
        self._ring.close()

    def abort(self) -> None:
        """Stop every writer without saving (the run's OutputPlan removes the temporaries)."""
        for writer in self._writers:
            writer.abort()
        if self._ring is not None:
            self._ring.close()
        if self._index is not None:
            self._index.abort()

    def __enter__(self) -> "WriterPool":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if not self._finished:
            self.abort()


def register_pool_outputs(plan, output: Path, writers: int) -> list[Path]:
    """Register the clip layers and the manifest of ``writers`` writers (``-o``'s siblings) with
    the run's ``plan``; returns their paths."""
    hint = " (named after -o; choose another -o)"
    paths = [plan.add(f"writer {k + 1}'s clip layer", clip_path_for(output, k + 1), hint=hint) for k in range(writers)]
    paths.append(plan.add("the clip manifest", manifest_path_for(output), hint=hint))
    return paths


def remove_stale_clips(output: Path, clip_layers: int) -> list[Path]:
    """After a run's outputs landed: remove what an earlier run with more writers left beside
    ``output`` and this run replaced: clip layers beyond ``clip_layers`` (this run's; 0 for one
    layer) and, for one layer, the manifest.  Only files this tool wrote as such (their
    provenance's role says so).  Returns the files removed."""
    pattern = re.compile(rf"{re.escape(output.stem)}\.clip(\d+)\.usdc")
    try:
        names = os.listdir(output.parent)
    except OSError:
        return []
    stale = [output.parent / name for name in names
             if (match := pattern.fullmatch(name)) and int(match.group(1)) > clip_layers]
    stale = [path for path in stale if _role(path) == "clip"]
    if clip_layers == 0 and _role(manifest_path_for(output)) == "manifest":
        stale.append(manifest_path_for(output))
    removed = []
    for path in stale:
        try:
            path.unlink()
        except OSError:  # not ours to fail the run over: its outputs are in place
            continue
        removed.append(path)
    return removed


def _role(path: Path) -> str | None:
    """The provenance role of the layer at ``path`` this tool wrote (None: not one of ours)."""
    if not path.is_file():
        return None
    try:
        layer = Sdf.Layer.OpenAsAnonymous(str(path), metadataOnly=True)
    except Exception:  # noqa: BLE001 - unreadable: not a layer this tool wrote
        return None
    record = None if layer is None else layer.customLayerData.get(PROVENANCE_KEY)
    return str(record.get("layer")) if isinstance(record, dict) and record.get("tool") == TOOL else None
