"""Every file a run writes: planned and checked before anything is read or solved, written under
temporary siblings, and renamed into place together at the end, or removed.

A run builds one :class:`OutputPlan`.  Each output (``-o``, ``--preview``, ``--report``, and whatever a
feature adds, such as saved solver states) is registered with :meth:`OutputPlan.add`, which checks at
once that its folder exists, is a folder and is writable.  :meth:`OutputPlan.check_inputs` then
refuses any output that is the input or a local file of the input's layer stack (sublayers,
references, payloads, value clips) or an asset it uses.  Paths are compared resolved (symlinks
followed) *and* by inode (hard links), never as strings.

Temporary siblings are created with ``O_EXCL`` in the output's own folder (so the final rename is
atomic and can never replace an existing file by accident); :meth:`OutputPlan.commit` renames them
all with the run's signals deferred, and :meth:`OutputPlan.discard` removes whatever was written.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

from ..errors import InputError
from .interrupt import RunInterrupted, raise_if_interrupted, signals_deferred

__all__ = ["OutputPlan", "PlannedOutput", "input_files", "write_file_atomically"]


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

    @property
    def outputs(self) -> tuple[PlannedOutput, ...]:
        return tuple(self._outputs)

    def add(self, flag: str, path, suffixes: tuple[str, ...] | None = None, hint: str = "") -> Path:
        """Register an output named on the command line by ``flag`` (or, for a derived path, by
        words such as ``"the preview"`` with a ``hint`` on how to choose it); returns its absolute
        path.

        Raises InputError (naming ``flag`` and the path as given) when the path has the wrong
        extension, is a folder, lies in a folder that does not exist, is a file or cannot be
        written, or is the same file as an output registered before."""
        given = Path(path)
        absolute = Path(os.path.abspath(given))
        planned = PlannedOutput(flag, given, absolute, hint)
        what = planned.describe()
        try:
            if suffixes and absolute.suffix not in suffixes:
                raise InputError(f"{what}: the file must end in {', '.join(suffixes)}")
            if absolute.is_dir():
                raise InputError(f"{what} is a folder; name a file")
            _check_folder(absolute.parent, what)
            for other in self._outputs:
                if _same_file(absolute, other.path):
                    raise InputError(f"{what} and {other.describe()} are the same file; give them different paths")
        except InputError as exc:
            raise InputError(f"{exc}{hint}") from None
        self._outputs.append(planned)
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
            _remove(previous)
        handle, name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".partial{path.suffix}", dir=path.parent)
        os.close(handle)
        os.chmod(name, 0o666 & ~_umask())  # mkstemp makes files private; give the usual permissions
        self._pending[path] = Path(name)
        return Path(name)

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
        self.discard()  # after a commit there is nothing left to discard
        if exc is None or isinstance(exc, (ValueError, RunInterrupted)):
            return
        # A failure while writing names the user's path, not the hidden temporary.
        for temp, final in temporaries.items():
            planned = next(p for p in self._outputs if p.path == final)
            if isinstance(exc, OSError) and exc.filename == temp:
                raise OSError(exc.errno, exc.strerror, str(planned.given)) from None
            if temp in str(exc):
                raise RuntimeError(f"cannot write {planned.describe()}: {str(exc).replace(temp, str(planned.given))}") from None

    def discard(self) -> None:
        """Remove every temporary written so far; the outputs themselves were never touched."""
        for temp in self._pending.values():
            _remove(temp)
        self._pending.clear()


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


def _check_folder(folder: Path, what: str) -> None:
    """The folder must exist, be a folder and accept new files (probed by creating one)."""
    if not folder.exists():
        blocker = next((p for p in folder.parents if p.exists()), None)
        if blocker is not None and not blocker.is_dir():
            raise InputError(f"{what}: {blocker} is a file, not a folder")
        if folder.is_symlink():
            raise InputError(f"{what}: folder {folder} is a broken symbolic link")
        raise InputError(f"{what}: folder {folder} does not exist")
    if not folder.is_dir():
        raise InputError(f"{what}: {folder} is a file, not a folder")
    try:
        handle, probe = tempfile.mkstemp(prefix=".pyramid-warp-probe.", dir=folder)
    except OSError as exc:
        raise InputError(f"{what}: cannot write in folder {folder} ({exc.strerror or exc})") from None
    os.close(handle)
    os.unlink(probe)


def _same_file(a: Path, b: Path) -> bool:
    """Same resolved path, or (both existing) the same inode: symlinks and hard links included."""
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        sa, sb = os.stat(a), os.stat(b)
    except OSError:
        return False
    return (sa.st_dev, sa.st_ino) == (sb.st_dev, sb.st_ino)


def write_file_atomically(path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary sibling and a rename (a single file outside
    a run, such as the example scenes)."""
    path = Path(path)
    handle, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent)
    try:
        with os.fdopen(handle, "wb") as stream:
            stream.write(data)
        os.chmod(name, 0o666 & ~_umask())
        os.replace(name, path)
    except BaseException:
        _remove(Path(name))
        raise


def _remove(path: Path) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
