"""The one atomic writer of quieten: frames (quieten.exr), review pages (quieten.report) and shot
config files (quieten.config) are written to a temp file beside the target and renamed over it,
so a target is whole or as it was; and the one temp-name scheme the farm contract's cleanup
reads (docs/farm.md): ``<folder>/.quieten-tmp-<name>.<host>.locked.<random>``.

A writer holds an advisory lock (flock) on its temp from creation to rename; a cleanup deletes
a temp only when it can take that lock, i.e. its writer is gone. Process ids are not used: two
containers with one hostname (or one host's PID namespaces) reuse the same ids.
"""
from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import re
import socket
import stat
import tempfile
import time
from pathlib import Path

TEMP_PREFIX = ".quieten-tmp-"  # temp files: "<folder>/.quieten-tmp-<name>.<host>.locked.<random>"
TEMP_LOCKED = "locked"         # the mark of a temp whose writer holds a lock on it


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
    """Prefix of the temp file :func:`replacing` writes for target ``name``: the host of its
    writer, and the mark of a writer that holds a lock on it."""
    return f"{TEMP_PREFIX}{name}.{host_name()}.{TEMP_LOCKED}."


def _lock(fd: int, blocking: bool) -> bool | None:
    """flock ``fd`` exclusively: True when taken, False when another open file holds it,
    None when this file system has no working locks."""
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
        return True
    except BlockingIOError:
        return False
    except OSError:  # ENOLCK, EOPNOTSUPP, EINVAL, ...: no locks here
        return None


def _same_file(fd: int, path: str) -> bool:
    try:
        a, b = os.fstat(fd), os.lstat(path)
    except OSError:
        return False
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


def locked_temp(folder: str | os.PathLike, prefix: str) -> tuple[int, str]:
    """(fd, name) of a new temp file in ``folder``, locked by ``fd``. A cleanup that took the
    lock between ``mkstemp`` and ``flock`` deletes the file: then a new one is made."""
    for _ in range(100):
        fd, name = tempfile.mkstemp(dir=folder, prefix=prefix)
        got = _lock(fd, blocking=True)  # a cleanup holds it for an unlink at most
        if got is None or _same_file(fd, name):
            return fd, name  # None: no locks on this file system, the age rule protects it
        os.close(fd)  # a cleanup deleted it before the lock was ours
    raise OSError(errno.EAGAIN, "could not lock a temp file (another process keeps deleting it)")


def _temp_host(entry: str, name: str) -> str | None:
    """The writer's host of temp ``entry`` of target ``name`` when its writer locks it (this
    quieten's naming); None for another name (an older quieten's temp: host and pid)."""
    head = f"{TEMP_PREFIX}{name}."
    parts = entry[len(head):].rsplit(".", 2)  # host (no dots), TEMP_LOCKED, mkstemp's part
    if len(parts) != 3 or parts[1] != TEMP_LOCKED:
        return None
    return parts[0]


def remove_stale_temp(folder: str | os.PathLike, entry: str, name: str, max_age_s: float) -> bool:
    """Delete temp file ``entry`` (a temp of target ``name``) in ``folder`` when its writer is
    gone: the lock on it can be taken (a dead process's locks are released). The age rule
    (untouched for ``max_age_s`` seconds) decides instead where this file system has no locks,
    for a writer on another host (a lock on a network file system may not reach across hosts),
    another user's temp (it cannot be opened) and a temp of an older quieten. True when it was
    deleted; a live writer's temp never is."""
    if not entry.startswith(f"{TEMP_PREFIX}{name}."):
        return False
    full = os.path.join(folder, entry)
    try:  # read-write: NFS emulates flock by a write lock; no symlink; no waiting on a FIFO
        fd = os.open(full, os.O_RDWR | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except PermissionError:  # another user's temp: its lock cannot be tried, only its age
        return _remove_if_old(full, max_age_s)
    except OSError:
        return False
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            return False
        got = _lock(fd, blocking=False)
        if got is False:
            return False  # its writer holds the lock: alive
        if got is None or _temp_host(entry, name) != host_name():
            if time.time() - st.st_mtime <= max_age_s:
                return False
        if not _same_file(fd, full):  # replaced meanwhile (a rename over it): not the one locked
            return False
        os.unlink(full)  # under the lock: no writer can have taken this file meanwhile
        return True
    except OSError:
        return False
    finally:
        os.close(fd)


def _remove_if_old(path: str, max_age_s: float) -> bool:
    try:
        st = os.lstat(path)
        if stat.S_ISREG(st.st_mode) and time.time() - st.st_mtime > max_age_s:
            os.unlink(path)
            return True
    except OSError:
        pass
    return False


@contextlib.contextmanager
def replacing(path: str | os.PathLike):
    """Yield the name of a temp file beside ``path`` to write, locked (:func:`locked_temp`) until
    it is renamed; when the block ends normally the temp is synced, given the target's mode (an
    existing target's, else 0666 less the umask) and renamed over ``path``. On any failure
    (KeyboardInterrupt included) the temp is removed and an existing ``path`` is left untouched;
    the exception propagates. A process killed outright can leave a temp (named by
    :func:`temp_prefix`, its lock released: :func:`remove_stale_temp`), never a truncated target."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    # the lock on the temp, held until it is renamed, tells a cleanup this writer lives
    fd, tmp_name = locked_temp(folder, temp_prefix(path.name))
    try:
        yield tmp_name
        os.fsync(fd)  # the rename must not outlive the data on a power cut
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
        os.close(fd)


def write_text(path: str | os.PathLike, text: str) -> Path:
    """``text`` (UTF-8) written to ``path`` atomically (:func:`replacing`); OSError propagates."""
    path = Path(path)
    with replacing(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)
    return path
