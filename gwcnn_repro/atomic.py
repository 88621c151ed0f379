"""Atomic file writes and per-entry locks, shared by the shape cache, the Γ cache and checkpoints.

A write goes to a temp file in the target's folder, then ``os.replace``, so a reader (or a rerun
after a kill) sees the old file or the new one, never half of one. An entry lock
(:func:`entry_lock`) is an ``flock`` on ``<entry>.lock`` that lets parallel jobs fill a cache
entry once: the OS drops it when its holder dies, so a crash never leaves an entry locked."""

from __future__ import annotations

import logging
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO

try:
    import fcntl
except ImportError:  # not POSIX: entry locks are no-ops
    fcntl = None  # type: ignore[assignment]

log = logging.getLogger(__name__)


def atomic_write(path: str | os.PathLike, write: Callable[[IO], object], *, text: bool = False,
                 prefix: str = ".") -> Path:
    """Write ``path`` by ``write(file)`` on a temp file beside it, then rename it into place."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=".tmp", dir=p.parent)
    try:
        with os.fdopen(fd, "w" if text else "wb") as f:
            write(f)
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return p


def fsync_dir(path: str | os.PathLike) -> None:
    """Flush a folder's entries (a rename) to disk, where the platform allows it."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return  # not supported on this platform / file system
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


class EntryLock:
    """An exclusive ``flock`` on ``<key>.lock``, held until :meth:`release` or the process ends.

    Closing the descriptor drops the lock, and so does the OS when the holder dies: a crashed job
    never leaves a shape locked. The lock file itself stays (see the module doc).
    """

    def __init__(self, path: Path, fd: int):
        self.path = path
        self._fd: int | None = fd

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> EntryLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    def __del__(self) -> None:  # a lock dropped without release must not stay held
        try:
            self.release()
        except Exception:  # noqa: BLE001 - at interpreter exit os may be gone; the OS frees it
            pass


def entry_lock(path: Path, wait: bool = False) -> EntryLock | None:
    """Take the exclusive ``flock`` on ``path`` (created if missing).

    Args:
        path: the lock file (``<entry>.lock`` beside the entry).
        wait: block until it is free; False: return None at once if another holder (process,
            or open file in this process) has it.

    Returns:
        The held :class:`EntryLock`, or None when ``wait`` is False and the lock is taken. Where
        ``flock`` is unavailable (not POSIX, or a file system that refuses it) the lock is a
        no-op that always succeeds: parallel jobs then may fill an entry twice.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    if fcntl is None:
        return EntryLock(path, fd)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
    except BlockingIOError:
        os.close(fd)
        return None
    except OSError as e:  # ENOLCK / EOPNOTSUPP: no locking here; degrade, do not fail
        log.warning("cannot flock %s (%s); parallel jobs may fill this entry twice", path, e)
    return EntryLock(path, fd)
