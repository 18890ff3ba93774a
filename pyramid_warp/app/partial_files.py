"""The hidden files an output is written through before it is renamed into place: new siblings
of the output named after the process that owns them, so a later run can find and remove those a
dead process left behind, and a single file written atomically with one of them.
"""

from __future__ import annotations

import hashlib
import os
import re
import socket
import tempfile
from pathlib import Path

__all__ = ["new_sibling", "remove_dead_partials", "remove_if_present", "write_file_atomically"]


def new_sibling(path: Path) -> Path:
    """A new, empty, hidden file beside ``path`` with its extension (``O_EXCL``), named after it and
    the process that owns it (see :func:`remove_dead_partials`), with the usual permissions."""
    handle, name = tempfile.mkstemp(prefix=f".{path.stem}.{_owner_tag()}.", suffix=f".partial{path.suffix}",
                                    dir=path.parent)
    os.close(handle)
    os.chmod(name, 0o666 & ~_umask())  # mkstemp makes files private
    return Path(name)


def write_file_atomically(path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary sibling and a rename (a single file outside
    a run, such as the example scenes)."""
    path = Path(path)
    temp = new_sibling(path)
    try:
        temp.write_bytes(data)
        os.replace(temp, path)
    except BaseException:
        remove_if_present(temp)
        raise


def _owner_tag() -> str:
    """``host-space-pid``: which process owns a partial file.  The host and its process-id space
    (the boot and the pid namespace: containers of one host may share a hostname, never a pid
    namespace) because an output folder may be shared by processes whose ids mean nothing here."""
    host = re.sub(r"[^A-Za-z0-9-]", "-", socket.gethostname()) or "host"
    return f"{host}-{_process_space()}-{os.getpid()}"


def _process_space() -> str:
    """Eight hex digits naming this boot's pid namespace ("0" where the system does not say)."""
    try:
        boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip()
        namespace = os.stat("/proc/self/ns/pid").st_ino
    except OSError:
        return "0"
    return hashlib.sha1(f"{boot}/{namespace}".encode()).hexdigest()[:8]


def remove_dead_partials(paths) -> list[Path]:
    """Remove the partial files beside each of ``paths`` that a run on this host left when it died
    (killed, or crashed by a signal): those whose owning process no longer exists.  A live run's,
    another host's and any other file are never touched.  Returns the files removed."""
    host = _owner_tag().rsplit("-", 1)[0]  # this host and process-id space
    removed = []
    for path in paths:
        path = Path(path)
        pattern = re.compile(rf"\.{re.escape(path.stem)}\.{re.escape(host)}-(\d+)\.[^.]+"
                             rf"\.partial{re.escape(path.suffix)}")
        try:
            names = os.listdir(path.parent)
        except OSError:
            continue
        for name in names:
            match = pattern.fullmatch(name)
            if match and not _process_exists(int(match.group(1))):
                remove_if_present(path.parent / name)
                removed.append(path.parent / name)
    return removed


def _process_exists(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's: alive
        return True
    return True


def remove_if_present(path: Path) -> None:
    """Remove the file ``path``, which may be gone already."""
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
