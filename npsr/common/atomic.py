"""Atomic writes: ``write_atomic`` puts bytes in a temporary file beside the target
(``.NAME.npsr-XXXXXXXX.tmp``, ``TMP_TAG`` / ``temp_name_glob``), flushes it to disk and renames it
into place, so a reader sees the old file or the whole new one; ``check_writable`` refuses, before
any work, a path that could not be written, and ``check_folder`` a folder that a file stands in the
way of; ``hold_folder`` keeps a second run from writing into a folder a run is writing. Depends on
no other ``npsr.io`` module.
"""
from __future__ import annotations

import errno
import os
import stat
import tempfile
from pathlib import Path
from typing import IO

from npsr.errors import NpsrError


TMP_TAG = ".npsr-"  # temporary files of ``write_atomic`` are named ``.NAME.npsr-XXXXXXXX.tmp``


def temp_name_glob(name: str) -> str:
    """The glob that matches the temporary files ``write_atomic`` makes for a file called ``name``
    (and no other file)."""
    from glob import escape
    return f".{escape(name)}{TMP_TAG}*.tmp"


def _temp_file(path: Path) -> tuple[int, str]:
    """A new temporary file beside ``path``: (fd, name)."""
    folder = path.parent if str(path.parent) else Path(".")
    return tempfile.mkstemp(prefix=f".{path.name}{TMP_TAG}", suffix=".tmp", dir=folder)


def check_writable(path: str | Path, what: str = "output") -> Path:
    """Refuse, before any work, a path that ``write_atomic`` could not write: a folder that is
    missing or read-only, a directory in the way, a name too long for the file system."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise NpsrError(f"{what} folder does not exist: {parent}")
    if path.is_dir():
        raise NpsrError(f"{what} {path} is a directory")
    try:  # the one sure test: make (and remove) the temporary file the write will make
        fd, tmp = _temp_file(path)
    except OSError as e:
        raise NpsrError(f"cannot write {what} {path}: {e.strerror}") from None
    os.close(fd)
    _unlink(tmp)
    return path


def check_folder(path: str | Path, what: str = "folder") -> Path:
    """Refuse, before any work, a folder that could not be made or used: a file in its place or in the
    place of one of its parents. A missing folder is fine (it is made when the work writes)."""
    path = Path(path)
    for p in (path, *path.parents):
        if p.exists():
            if not p.is_dir():
                raise NpsrError(f"{what} {path} is not a folder" + ("" if p == path else f": {p} is a file"))
            break
    return path


LOCK_NAME = ".npsr.lock"  # the file ``hold_folder`` locks, inside the folder


def hold_folder(path: str | Path, what: str = "folder") -> IO[str] | None:
    """Make the folder ``path`` and take its lock (an advisory POSIX lock, ``lockf``, on ``LOCK_NAME``
    in it), or refuse if another process holds it. The system drops the lock when the process ends,
    so a killed run leaves no stale lock, and a POSIX lock belongs to the process, so the workers it
    forks (the training's data loader) do not hold it on after a kill. Returns the open lock file:
    keep it while writing, close it after. None where the platform has no ``fcntl`` (Windows): there
    the folder is made but not locked."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows
        Path(path).mkdir(parents=True, exist_ok=True)
        return None
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        f = open(path / LOCK_NAME, "a+")
    except OSError as e:
        raise NpsrError(f"cannot use {what} {path}: {e.strerror}") from None
    try:
        fcntl.lockf(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.seek(0)
        pid = f.read().strip()
        f.close()
        raise NpsrError(f"{what} {path} is in use by another run{f' (pid {pid})' if pid else ''}: wait for it "
                        f"to end or give this run another {what}") from None
    f.seek(0)
    f.truncate()
    f.write(str(os.getpid()))
    f.flush()
    return f


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_atomic(path: str | Path, data: bytes) -> None:
    """Write bytes to a temporary file beside ``path``, flush it to disk, and rename it into place.

    A reader never sees a half-written file, and an existing file is replaced only whole,
    keeping its permissions. The temporary file is ``.NAME.npsr-XXXXXXXX.tmp``
    (``temp_name_glob``), so that a later run can tell its own leftovers from other files.
    """
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    try:
        mode = stat.S_IMODE(os.stat(path).st_mode)
    except OSError:
        mode = 0o666 & ~_umask()  # the permissions of a plainly created file
    try:
        fd, tmp = _temp_file(path)
    except OSError as e:
        raise NpsrError(f"cannot write {path}: {e.strerror}") from None
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except OSError as e:
        _unlink(tmp)
        if e.errno in (errno.ENOSPC, errno.EDQUOT):
            raise NpsrError(f"no space left on the disk of {folder} writing {path.name} ({len(data) / 2**20:.1f} MiB); "
                            f"nothing was replaced: free some space and run again") from None
        raise NpsrError(f"cannot write {path}: {e.strerror}") from None
    except BaseException:
        _unlink(tmp)
        raise


def _unlink(path: str) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass
