"""Every file a run writes: planned and checked before anything is read or solved, written under
temporary siblings, and renamed into place together at the end, or removed.

A run builds one :class:`OutputPlan`.  Each output (``-o``, ``--preview``, ``--report``, and whatever a
feature adds, such as saved solver states) is registered with :meth:`OutputPlan.add`, which checks at
once that its folder is a folder and is writable, creating missing folders as a render or cache
output node does (:attr:`OutputPlan.created_folders`; removed again, when still empty, by a run that
writes nothing).  :meth:`OutputPlan.check_inputs` then
refuses any output that is the input or a local file of the input's layer stack (sublayers,
references, payloads, value clips) or an asset it uses.  Paths are compared resolved (symlinks
followed) *and* by inode (hard links), never as strings.

Temporary siblings are created with ``O_EXCL`` in the output's own folder (so the final rename is
atomic and can never replace an existing file by accident; partial_files.py makes them);
:meth:`OutputPlan.commit` renames them all with the run's signals deferred, and
:meth:`OutputPlan.discard` removes whatever was written.
"""

from __future__ import annotations

import errno
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

from ..errors import InputError
from .interrupt import RunInterrupted, raise_if_interrupted, signals_deferred
from .partial_files import new_sibling, remove_if_present

__all__ = ["NoSpaceError", "OutputPlan", "PlannedOutput", "format_bytes", "input_files"]


@dataclass(frozen=True)
class PlannedOutput:
    """One file the run will write.  ``path`` is absolute but not symlink-resolved, so relative asset
    paths authored into it resolve from the folder as the user named it."""

    flag: str
    given: Path
    path: Path
    hint: str = ""  # added to every message about this output (how to choose another path)

    def describe(self) -> str:
        return f"{self.flag} {self.given}"


class OutputPlan:
    """The files one run writes, checked up front, written atomically and together."""

    def __init__(self):
        self._outputs: list[PlannedOutput] = []
        self._pending: dict[Path, Path] = {}  # final path -> temporary sibling written so far
        self._scratch: dict[Path, Path] = {}  # working file beside an output -> that output
        self._estimates: dict[Path, int] = {}  # output -> bytes it is expected to take (check_space)
        self._free_at_start: dict[int, int] = {}  # filesystem -> bytes free when check_space ran
        self.created_folders: list[Path] = []  # folders add() made, outermost first
        self._committed = False

    @property
    def outputs(self) -> tuple[PlannedOutput, ...]:
        return tuple(self._outputs)

    def add(self, flag: str, path, suffixes: tuple[str, ...] | None = None, hint: str = "") -> Path:
        """Register an output named on the command line by ``flag`` (or, for a derived path, by
        words such as ``"the preview"`` with a ``hint`` on how to choose it); returns its absolute
        path.

        Missing folders on the way are created (and listed in :attr:`created_folders`).  Raises
        InputError (naming ``flag`` and the path as given) when the path has the wrong extension,
        is a folder, lies under a file, in a folder that cannot be created or written, or is the
        same file as an output registered before."""
        given = Path(path)
        absolute = Path(os.path.abspath(given))
        planned = PlannedOutput(flag, given, absolute, hint)
        what = planned.describe()
        try:
            if suffixes and absolute.suffix not in suffixes:
                raise InputError(f"{what}: the file must end in {', '.join(suffixes)}")
            if absolute.is_dir():
                raise InputError(f"{what} is a folder; name a file")
            self.created_folders.extend(_ensure_folder(absolute.parent, what))
            for other in self._outputs:
                if _same_file(absolute, other.path):
                    raise InputError(f"{what} and {other.describe()} are the same file; give them different paths")
        except InputError as exc:
            raise InputError(f"{exc}{hint}") from None
        self._outputs.append(planned)
        return absolute

    def add_folder(self, flag: str, path) -> Path:
        """Register a folder outputs go in (``-o`` of a chunk run): made, with its missing parents,
        when it does not exist (listed in :attr:`created_folders`, removed again by :meth:`discard`
        while empty).  Raises InputError naming ``flag`` when it is a file or cannot be made or
        written."""
        absolute = Path(os.path.abspath(path))
        what = f"{flag} {path}"
        if absolute.exists() and not absolute.is_dir():
            raise InputError(f"{what}: a file; name the folder the outputs go in")
        self.created_folders.extend(_ensure_folder(absolute, what))
        return absolute

    def check_inputs(self, files: dict[Path, str]) -> None:
        """Refuse any output that is one of ``files``, the files the run reads (path -> what it is,
        e.g. ``"the input shot.usda"``, ``"a layer of the layer stack of shot.usda"``; see
        :func:`input_files`)."""
        for planned in self._outputs:
            for file, role in files.items():
                if _same_file(planned.path, file):
                    if role.startswith("the "):
                        raise InputError(f"{planned.describe()} is {role}; it would be overwritten{planned.hint}")
                    raise InputError(f"{planned.describe()} would overwrite {file}, {role}{planned.hint}")

    # --- writing ------------------------------------------------------------------------------

    def temporary(self, path: Path) -> Path:
        """A new, unique, hidden sibling of the registered output ``path`` (created empty with
        ``O_EXCL``, same extension so USD picks the format from it).  It is renamed onto ``path`` by
        :meth:`commit` and removed by :meth:`discard`."""
        path = Path(path)
        if not any(p.path == path for p in self._outputs):
            raise ValueError(f"{path} is not a planned output")
        previous = self._pending.pop(path, None)
        if previous is not None:
            remove_if_present(previous)
        self._pending[path] = new_sibling(path)
        return self._pending[path]

    def scratch(self, path: Path) -> Path:
        """A new hidden working file beside the registered output ``path`` (named and created like
        :meth:`temporary`), removed by :meth:`commit` and :meth:`discard` and never renamed by the
        plan: a delta layer's periodic saves go there, and the writer makes the output from it."""
        path = Path(path)
        if not any(p.path == path for p in self._outputs):
            raise ValueError(f"{path} is not a planned output")
        scratch = new_sibling(path)
        self._scratch[scratch] = path
        return scratch

    def check_space(self, estimates: dict[Path, int]) -> None:
        """Refuse, before anything is solved, outputs that cannot fit: ``estimates`` gives the bytes
        each registered output is expected to take; they are summed per filesystem and compared with
        its free space (``shutil.disk_usage``).  Raises InputError saying how much is needed and
        free; the estimates also size the message of a disk that fills up anyway."""
        self._estimates = {Path(path): int(size) for path, size in estimates.items()}
        self._free_at_start.clear()
        needed: dict[int, list] = {}
        for path, size in self._estimates.items():
            device = os.stat(path.parent).st_dev
            needed.setdefault(device, [path.parent, 0, []])
            needed[device][1] += size
            needed[device][2].append(path)
        for device, (folder, size, paths) in needed.items():
            free = self._free_at_start[device] = shutil.disk_usage(folder).free
            if size > free:
                names = ", ".join(self._planned(p).describe() for p in paths)
                raise InputError(f"not enough space for {names}: about {format_bytes(size)} needed on the filesystem "
                                 f"of {folder}, {format_bytes(free)} free; free some space or write elsewhere")

    def write_bytes(self, path: Path, data: bytes) -> Path:
        """Write ``data`` to a temporary sibling of ``path`` (committed with the others)."""
        temp = self.temporary(path)
        temp.write_bytes(data)
        return temp

    def size(self, path: Path) -> int:
        """Bytes written so far to the temporary sibling of ``path``."""
        return self._pending[Path(path)].stat().st_size

    def written(self, path: Path) -> Path:
        """The temporary sibling written so far for the registered output ``path``."""
        return self._pending[Path(path)]

    def commit(self) -> None:
        """Rename every written temporary onto its output.  Signals are deferred meanwhile, so a
        run is never stopped with some outputs renamed and others not.  Layers of these paths that
        this process already has open are reloaded."""
        from pxr import Sdf

        raise_if_interrupted()  # a signal whose raise was dropped must not let the outputs land
        try:
            with signals_deferred():
                for final, temp in list(self._pending.items()):
                    os.replace(temp, final)
                    del self._pending[final]
                self._committed = True
            self._remove_scratch()
            raise_if_interrupted()
        except RunInterrupted as exc:  # delivered once the renames were done
            exc.outputs_complete = not self._pending
            raise
        for planned in self._outputs:
            layer = Sdf.Layer.Find(str(planned.path))
            if layer is not None:
                layer.Reload(force=True)

    def __enter__(self) -> "OutputPlan":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        temporaries = {str(temp): final for final, temp in self._pending.items()}
        temporaries.update({str(scratch): final for scratch, final in self._scratch.items()})
        # ... and files a feature writes in place during the run (a dynamics state).
        temporaries.update({str(p.path): p.path for p in self._outputs})
        self.discard()  # after a commit there is nothing left to discard
        if exc is None or isinstance(exc, (ValueError, RunInterrupted, NoSpaceError)):
            return
        # A failure while writing names the user's path, not the hidden temporary.
        for temp, final in temporaries.items():
            planned = self._planned(final)
            if isinstance(exc, OSError) and exc.errno == errno.ENOSPC and temp in f"{exc.filename} {exc}":
                raise self._no_space(planned) from None
            if isinstance(exc, OSError) and exc.filename == temp:
                raise OSError(exc.errno, exc.strerror, str(planned.given)) from None
            if temp in str(exc):
                raise RuntimeError(f"cannot write {planned.describe()}: {str(exc).replace(temp, str(planned.given))}") from None

    def _planned(self, path: Path) -> PlannedOutput:
        return next(p for p in self._outputs if p.path == Path(path))

    def _no_space(self, planned: PlannedOutput) -> "NoSpaceError":
        """The one line for a filesystem that filled up while ``planned`` was written (the space
        others took meanwhile, or more than :meth:`check_space` could foresee)."""
        folder = planned.path.parent
        device = os.stat(folder).st_dev
        needed = sum(size for path, size in self._estimates.items() if os.stat(path.parent).st_dev == device)
        figures = []
        if needed:
            figures.append(f"about {format_bytes(needed)} needed")
        if device in self._free_at_start:
            figures.append(f"{format_bytes(self._free_at_start[device])} free when the run started")
        said = f" ({', '.join(figures)})" if figures else ""
        return NoSpaceError(f"no space left on the filesystem of {folder} while writing {planned.describe()}{said}; "
                            "nothing was written: free some space or write elsewhere")

    def discard(self) -> None:
        """Remove every temporary written so far, and (before a commit) the folders :meth:`add`
        made that are still empty; the outputs themselves were never touched."""
        for temp in self._pending.values():
            remove_if_present(temp)
        self._pending.clear()
        self._remove_scratch()
        if not self._committed:
            for folder in reversed(self.created_folders):
                try:
                    folder.rmdir()
                except OSError:  # something else was put there meanwhile: not ours to remove
                    break
            self.created_folders.clear()


    def _remove_scratch(self) -> None:
        for path in self._scratch:
            remove_if_present(path)
        self._scratch.clear()


class NoSpaceError(OSError):
    """The output's filesystem filled up during the run: one line saying where, how much was
    needed and is free."""

    def __init__(self, message: str):
        super().__init__(errno.ENOSPC, message)

    def __str__(self) -> str:
        return self.strerror


def format_bytes(size: float) -> str:
    """``3.1 MB``: decimal units, as ``df -H`` and file browsers show sizes."""
    units = ("B", "kB", "MB", "GB", "TB")
    scale = 0
    while abs(size) >= 1000 and scale < len(units) - 1:
        size /= 1000
        scale += 1
    return f"{size:.0f} B" if scale == 0 else f"{size:.1f} {units[scale]}"


def input_files(input_path) -> dict[Path, str]:
    """Every local file the input stage is made of or uses -> what it is to the input.

    The root layer, its sublayers, references, payloads and value clips (``UsdUtils``'
    dependency walk, recursively), and the assets they reference (textures and the like).  Files
    inside a ``.usdz`` are represented by the package itself."""
    from pxr import UsdUtils

    input_path = Path(input_path)
    files = {Path(os.path.abspath(input_path)): f"the input {input_path}"}
    # Unresolvable assets (a texture that is not there) are not ours to report: the delegate keeps
    # USD's warnings about them off the screen.
    quiet = UsdUtils.CoalescingDiagnosticDelegate()
    try:
        layers, assets, _unresolved = UsdUtils.ComputeAllDependencies(str(input_path))
    except Exception:  # noqa: BLE001 - an unreadable stack is reported when the stage is opened
        return files
    finally:
        del quiet
    for layer in layers:
        if layer.anonymous or not layer.realPath:
            continue
        files.setdefault(_package_file(layer.realPath), f"a layer of the layer stack of {input_path}")
    for asset in assets:
        files.setdefault(_package_file(asset), f"an asset used by {input_path}")
    return files


def _package_file(path: str) -> Path:
    from pxr import Ar

    if Ar.IsPackageRelativePath(path):  # /shot/char.usdz[model.usdc]: the package is the file
        path = Ar.SplitPackageRelativePathOuter(path)[0]
    return Path(os.path.abspath(path))


def _ensure_folder(folder: Path, what: str) -> list[Path]:
    """The folder must be a folder (made, with its missing parents, when it does not exist) and
    accept new files (probed by creating one).  Returns the folders made, outermost first."""
    created = []
    if not folder.exists():
        blocker = next((p for p in folder.parents if p.exists()), None)
        if blocker is not None and not blocker.is_dir():
            raise InputError(f"{what}: {blocker} is a file, not a folder")
        if folder.is_symlink():
            raise InputError(f"{what}: folder {folder} is a broken symbolic link")
        missing = [folder] + [p for p in folder.parents if not p.exists()]
        for made in reversed(missing):
            try:
                made.mkdir()
            except FileExistsError:  # made meanwhile by another process: use it
                continue
            except OSError as exc:
                for undo in reversed(created):
                    undo.rmdir()
                raise InputError(f"{what}: cannot create folder {made} ({exc.strerror or exc})") from None
            created.append(made)
    if not folder.is_dir():
        raise InputError(f"{what}: {folder} is a file, not a folder")
    try:
        handle, probe = tempfile.mkstemp(prefix=".pyramid-warp-probe.", dir=folder)
    except OSError as exc:
        for undo in reversed(created):
            undo.rmdir()
        raise InputError(f"{what}: cannot write in folder {folder} ({exc.strerror or exc})") from None
    os.close(handle)
    os.unlink(probe)
    return created


def _same_file(a: Path, b: Path) -> bool:
    """Same resolved path, or (both existing) the same inode: symlinks and hard links included."""
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        sa, sb = os.stat(a), os.stat(b)
    except OSError:
        return False
    return (sa.st_dev, sa.st_ino) == (sb.st_dev, sb.st_ino)
