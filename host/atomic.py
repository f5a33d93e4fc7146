"""The one atomic writer of quieten: frames (quieten.exr), review pages (quieten.report) and shot
config files (quieten.config) are written to a temp file beside the target and renamed over it,
so a target is whole or as it was; and the one temp-name scheme the farm contract's cleanup
reads (docs/farm.md): ``<folder>/.quieten-tmp-<name>.<host>.<pid>.<random>``.
"""
from __future__ import annotations

import contextlib
import os
import re
import socket
import tempfile
import time
from pathlib import Path

TEMP_PREFIX = ".quieten-tmp-"  # temp files: "<folder>/.quieten-tmp-<name>.<host>.<pid>.<random>"


def umask() -> int:
    # Read it without os.umask(), which sets it process-wide for a moment (unsafe with threads).
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except OSError:
        pass
    return 0o022


def host_name() -> str:
    """This host as temp names carry it (no dots: the name's fields are split on them)."""
    return re.sub(r"[^A-Za-z0-9-]", "-", socket.gethostname() or "host")


def temp_prefix(name: str) -> str:
    """Prefix of the temp file :func:`replacing` writes for target ``name``: it names its
    writer (host and process id), so a cleanup can tell a live writer's temp from a dead one's."""
    return f"{TEMP_PREFIX}{name}.{host_name()}.{os.getpid()}."


def temp_owner(entry: str, name: str) -> tuple[str, int] | None:
    """(host, pid) of the writer of temp file ``entry`` for target ``name``; None when ``entry``
    is not a temp of ``name`` or names no writer (a temp of an older quieten)."""
    head = f"{TEMP_PREFIX}{name}."
    if not entry.startswith(head):
        return None
    parts = entry[len(head):].rsplit(".", 2)  # host (no dots), pid, mkstemp's random part
    if len(parts) != 3 or not parts[1].isdigit():
        return None
    return parts[0], int(parts[1])


def temp_is_stale(folder: str | os.PathLike, entry: str, name: str, max_age_s: float) -> bool:
    """True when temp file ``entry`` (a temp of target ``name``) may be deleted: its writer is a
    process of this host that is gone, or the file was not touched for ``max_age_s`` seconds (a
    writer on another host, or a temp that names none)."""
    head = f"{TEMP_PREFIX}{name}."
    if not entry.startswith(head):
        return False
    owner = temp_owner(entry, name)
    if owner is not None and owner[0] == host_name():
        if owner[1] == os.getpid():
            return False  # this process's own writer thread
        try:
            os.kill(owner[1], 0)
            return False  # alive (or another process reusing the id: left until it is old)
        except ProcessLookupError:
            return True
        except PermissionError:
            return False  # alive, another user's
        except OSError:
            pass
    try:
        age = time.time() - os.stat(os.path.join(folder, entry)).st_mtime
    except OSError:
        return False
    return age > max_age_s


@contextlib.contextmanager
def replacing(path: str | os.PathLike):
    """Yield the name of a temp file beside ``path`` to write; when the block ends normally the
    temp is synced, given the target's mode (an existing target's, else 0666 less the umask)
    and renamed over ``path``. On any failure (KeyboardInterrupt included) the temp is removed
    and an existing ``path`` is left untouched; the exception propagates. A process killed
    outright can leave a temp (named by :func:`temp_prefix`), never a truncated target."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    fd, tmp_name = tempfile.mkstemp(dir=folder, prefix=temp_prefix(path.name))
    os.close(fd)
    try:
        yield tmp_name
        with open(tmp_name, "rb+") as fh:
            os.fsync(fh.fileno())  # the rename must not outlive the data on a power cut
        mode = (path.stat().st_mode & 0o7777) if path.exists() else (0o666 & ~umask())
        os.chmod(tmp_name, mode)
        os.replace(tmp_name, path)
        tmp_name = None
    finally:
        if tmp_name is not None:
            try:
                os.unlink(tmp_name)
            except OSError:
                pass


def write_text(path: str | os.PathLike, text: str) -> Path:
    """``text`` (UTF-8) written to ``path`` atomically (:func:`replacing`); OSError propagates."""
    path = Path(path)
    with replacing(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)
    return path
