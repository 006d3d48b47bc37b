"""Is there room to work? The check a worker makes before it claims a job.

A full or read-only disk fails every job in seconds, so a worker whose scratch disk or
(local) output root is out of space must stop claiming rather than burn through the
queue: :class:`DiskGuard` names the first of its folders that is read-only, not
writable, or has less free space than ``FarmSettings.min_free_mb``, and the worker
pauses until it is fine again (:mod:`farm.worker.procedure`).
"""

from __future__ import annotations

import errno
import os
from collections.abc import Iterable
from pathlib import Path

#: errno values that mean "this disk cannot take writes now", not "this job is bad".
DISK_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS})


def is_disk_error(exc: BaseException) -> bool:
    """An OSError (or one in its cause chain) that says a disk is full or read-only."""
    seen: BaseException | None = exc
    while seen is not None:
        if isinstance(seen, OSError) and seen.errno in DISK_ERRNOS:
            return True
        seen = seen.__cause__ or seen.__context__
    return False


def _existing(path: Path) -> Path:
    """The nearest existing folder at or above ``path`` (a work root may not exist yet)."""
    path = Path(path).absolute()
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


#: Words of a failure message that say a disk ran out of room or turned read-only.
_DISK_WORDS = ("ENOSPC", "EDQUOT", "EROFS", "No space left", "Disk quota", "Read-only file")


def says_disk_full(message: str | None) -> bool:
    """Does a failure's message say that a disk was full or read-only?"""
    return bool(message) and any(w in message for w in _DISK_WORDS)  # type: ignore[operator]


class DiskGuard:
    """The local folders one worker writes into, and whether they can take a job.

    A disk needs ``min_free_mb``, and more once a job has run out of room on it: a job
    that filled it has freed, when its attempt was cleaned up, exactly the room it had
    and that was not enough, so the disk must then have twice that before the worker
    claims again (:meth:`ran_out`); a job that succeeds resets it.
    """

    def __init__(self, min_free_mb: float):
        self.min_free_bytes = int(min_free_mb * 1024 * 1024)
        self._needed: dict[int, int] = {}  # st_dev -> bytes, after a job ran out there
        self._pending: set[Path] = set()

    def _free(self, where: Path) -> tuple[os.statvfs_result, int]:
        st = os.statvfs(where)
        return st, st.f_bavail * st.f_frsize

    def ran_out(self, folders: Iterable[Path]) -> None:
        """A job ran out of room in one of ``folders``. What it needs is measured at the
        next :meth:`problem`, once its attempt has been cleaned up."""
        self._pending.update(folders)

    def _measure_pending(self) -> None:
        for folder in self._pending:
            where = _existing(folder)
            try:
                _, free = self._free(where)
                dev = where.stat().st_dev
            except OSError:
                continue
            self._needed[dev] = max(self.min_free_bytes, 2 * free, self._needed.get(dev, 0))
        self._pending.clear()

    def job_fit(self) -> None:
        """A job finished: the disks had room enough for it."""
        self._needed.clear()
        self._pending.clear()

    def problem(self, folders: Iterable[Path]) -> str | None:
        """Why these folders cannot take a job now (None: they can)."""
        self._measure_pending()
        for folder in folders:
            where = _existing(folder)
            try:
                st, free = self._free(where)
                dev = where.stat().st_dev
            except OSError as exc:
                return f"cannot inspect {where}: {exc.strerror}"
            if st.f_flag & os.ST_RDONLY:
                return f"{where} is on a read-only filesystem"
            if not os.access(where, os.W_OK):
                return f"{where} is not writable by this worker"
            needed = self._needed.get(dev, self.min_free_bytes)
            if free < needed:
                why = (
                    "FARM_MIN_FREE_MB"
                    if needed == self.min_free_bytes
                    else "twice what the last job that ran out of room there had"
                )
                return (
                    f"only {free / 2**20:.1f} MiB free on {where}"
                    f" (the worker needs {needed / 2**20:.1f} MiB: {why})"
                )
        return None
