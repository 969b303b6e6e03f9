"""Atomic writes: ``write_atomic`` puts bytes in a temporary file beside the target
(``.NAME.npsr-XXXXXXXX.tmp``, ``TMP_TAG`` / ``temp_name_glob``), flushes it to disk and renames it
into place, so a reader sees the old file or the whole new one; ``check_writable`` refuses, before
any work, a path that could not be written, and ``check_folder`` a folder that a file stands in the
way of; ``hold_folder`` keeps a second run from writing into a folder a run is writing, and lists in
its lock file the temporary files the run makes there, so that the next run removes the ones a kill
left and no other file. Depends on no other ``npsr.io`` module.
"""
from __future__ import annotations

import errno
import os
import re
import secrets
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


_HELD: dict[str, IO[str]] = {}  # folder -> its open lock file (``hold_folder``), which lists the temporary files made there


def _temp_file(path: Path) -> tuple[int, str]:
    """A new temporary file beside ``path``: (fd, name). In a folder this process holds
    (``hold_folder``) the name is written to the lock file before the file is made."""
    folder = path.parent if str(path.parent) else Path(".")
    lock = _HELD.get(os.path.realpath(folder))
    if lock is None or lock.closed:
        return tempfile.mkstemp(prefix=f".{path.name}{TMP_TAG}", suffix=".tmp", dir=folder)
    while True:
        name = f".{path.name}{TMP_TAG}{secrets.token_hex(4)}.tmp"
        lock.write(name + "\n")
        lock.flush()
        try:
            return os.open(folder / name, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600), str(folder / name)
        except FileExistsError:  # another file has the name: draw again (the listed name is not this run's file)
            continue


def _own_temps(listed: list[str], folder: Path) -> list[Path]:
    """The files of ``listed`` (a lock file's lines after the pid) that are this module's temporary
    files in ``folder`` and are still there."""
    pattern = re.compile(rf"\.[^/]+{re.escape(TMP_TAG)}[0-9a-f]{{8}}\.tmp")
    return [folder / n for n in dict.fromkeys(listed) if pattern.fullmatch(n) and (folder / n).is_file()]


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
    the folder is made but not locked.

    The lock file holds the pid, then the name of every temporary file that ``write_atomic`` makes
    in the folder while it is held; taking the lock removes those of the last holder's that are
    still there (a kill's leftovers), and no other file."""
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
        pid = f.readline().strip()
        f.close()
        raise NpsrError(f"{what} {path} is in use by another run{f' (pid {pid})' if pid else ''}: wait for it "
                        f"to end or give this run another {what}") from None
    f.seek(0)
    for stale in _own_temps(f.read().splitlines()[1:], path):
        stale.unlink(missing_ok=True)
    f.seek(0)
    f.truncate()
    f.write(f"{os.getpid()}\n")
    f.flush()
    _HELD[os.path.realpath(path)] = f
    return f


def missing_folders(path: str | Path) -> list[Path]:
    """``path`` and those of its parents that do not exist yet, deepest first: what making it makes."""
    path = Path(path)
    return [p for p in (path, *path.parents) if not p.exists() and not p.is_symlink()]


def remove_empty(folders: list[Path]) -> None:
    """Remove each of ``folders`` (deepest first, e.g. ``missing_folders``) that is empty, stopping at
    the first that is not: a refused run leaves no folder it made."""
    for p in folders:
        try:
            p.rmdir()
        except OSError:
            break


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
