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


class DiskGuard:
    """The local folders one worker writes into, and whether they can take a job."""

    def __init__(self, min_free_mb: float):
        self.min_free_bytes = int(min_free_mb * 1024 * 1024)

    def problem(self, folders: Iterable[Path]) -> str | None:
        """Why these folders cannot take a job now (None: they can)."""
        for folder in folders:
            where = _existing(folder)
            try:
                st = os.statvfs(where)
            except OSError as exc:
                return f"cannot inspect {where}: {exc.strerror}"
            if st.f_flag & os.ST_RDONLY:
                return f"{where} is on a read-only filesystem"
            if not os.access(where, os.W_OK):
                return f"{where} is not writable by this worker"
            free = st.f_bavail * st.f_frsize
            if free < self.min_free_bytes:
                return (
                    f"only {free / 2**20:.1f} MiB free on {where}"
                    f" (the worker needs {self.min_free_bytes / 2**20:.0f} MiB, FARM_MIN_FREE_MB)"
                )
        return None
