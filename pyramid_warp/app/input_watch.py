"""The input's files, as they were when the run opened them: a file rewritten under the run (an
upstream farm job rewriting a cache) is an error naming it, not a crash or a silent mix of frames.

USD reads a usdc layer's values lazily, as the frames ask for them.  The command reads them with
``pread`` (``USDC_USE_PREAD``, set before pxr is imported: :func:`read_usdc_without_mmap`), so that a
truncated file is a read error rather than a SIGBUS; :class:`InputWatch` then says which file
changed, checked before each frame and when a read fails."""

from __future__ import annotations

import os
from pathlib import Path

from ..errors import InputError

#: USD's setting for reading usdc files with pread instead of memory-mapping them.
PREAD_SETTING = "USDC_USE_PREAD"


def read_usdc_without_mmap(environment=None) -> None:
    """Have USD read usdc files with pread (in ``environment``, by default this process's; a value
    the user set is kept).  Effective only before pxr is first imported in that process."""
    (os.environ if environment is None else environment).setdefault(PREAD_SETTING, "1")


def _signature(path: Path) -> tuple[int, int, int] | None:
    try:
        stat = os.stat(path)
    except OSError:
        return None
    return (stat.st_ino, stat.st_size, stat.st_mtime_ns)


class InputWatch:
    """The files a run reads (``outputs.input_files``: path -> what it is to the input), their
    identity, size and modification time when the run opened them; :meth:`check` raises
    InputError naming the first that changed.  Assets the run never reads (textures) are left out."""

    def __init__(self, files: dict[Path, str]):
        self._files = {Path(path): (role, _signature(Path(path))) for path, role in files.items()
                       if not role.startswith("an asset")}

    def check(self) -> None:
        """Raise InputError when a watched file was rewritten, replaced or removed since the run
        opened it (cheap: one stat a file)."""
        for path, (role, before) in self._files.items():
            now = _signature(path)
            if now == before:
                continue
            if now is None:
                how = "was removed"
            elif now[0] != before[0]:
                how = "was replaced by another file"
            elif now[1] != before[1]:
                how = f"was rewritten ({before[1]} bytes when the run opened it, now {now[1]})"
            else:
                how = "was modified"
            what = role if role.startswith("the ") else f"{path} ({role})"
            raise InputError(f"{what} {how} while the run read it; nothing was written: rerun once it is complete")
