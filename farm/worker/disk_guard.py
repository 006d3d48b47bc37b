"""Is there room to work? The check a worker makes before it claims a job.

A full or read-only disk fails every job in seconds, so a worker whose scratch disk or
(local) output root cannot take writes must stop claiming rather than burn through the
queue: :class:`DiskGuard` names the first of its folders that is read-only, not
writable, or has less free space than ``FarmSettings.min_free_mb``, and the worker
pauses until it is fine again (:mod:`farm.worker.procedure`).

The two faults are told apart (:class:`DiskFault`), because they clear differently: a
full disk is fine again once it has room enough, a read-only or otherwise unwritable one
once a small file can be created and removed in it again, whatever its free space.
"""

from __future__ import annotations

import contextlib
import enum
import errno
import os
import tempfile
from collections.abc import Iterable
from pathlib import Path


class DiskFault(enum.Enum):
    """Why a disk cannot take writes now."""

    FULL = "full"  # out of space or over quota: fine again once it has room enough
    UNWRITABLE = "unwritable"  # read-only, or refused: fine again once a write works


#: errno values that mean "this disk has no room", not "this job is bad".
FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})
#: errno values that mean "this disk refuses writes" (a read-only remount, permissions).
UNWRITABLE_ERRNOS = frozenset({errno.EROFS, errno.EACCES, errno.EPERM})


def errno_fault(code: int | None) -> DiskFault | None:
    """The disk fault an errno value says, if any."""
    if code in FULL_ERRNOS:
        return DiskFault.FULL
    if code in UNWRITABLE_ERRNOS:
        return DiskFault.UNWRITABLE
    return None


def disk_fault(exc: BaseException) -> DiskFault | None:
    """The disk fault an OSError (or one in its cause chain) says, if any."""
    seen: BaseException | None = exc
    while seen is not None:
        if isinstance(seen, OSError):
            fault = errno_fault(seen.errno)
            if fault is not None:
                return fault
        seen = seen.__cause__ or seen.__context__
    return None


def _existing(path: Path) -> Path:
    """The nearest existing folder at or above ``path`` (a work root may not exist yet)."""
    path = Path(path).absolute()
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


#: Words of a failure message that say a disk ran out of room.
_FULL_WORDS = ("ENOSPC", "EDQUOT", "No space left", "Disk quota")
#: Words of a failure message that say a disk turned read-only.
_UNWRITABLE_WORDS = ("EROFS", "Read-only file")


def message_fault(message: str | None) -> DiskFault | None:
    """The disk fault a failure's message says, if any (full wins: it waits longer)."""
    if not message:
        return None
    if any(w in message for w in _FULL_WORDS):
        return DiskFault.FULL
    if any(w in message for w in _UNWRITABLE_WORDS):
        return DiskFault.UNWRITABLE
    return None


def probe_write(where: Path) -> None:
    """Create and remove a small file in ``where``; raises the OSError if it cannot."""
    fd, name = tempfile.mkstemp(prefix=".farm-write-probe-", dir=where)
    try:
        os.write(fd, b"\0")
    finally:
        os.close(fd)
        with contextlib.suppress(OSError):
            os.unlink(name)


class DiskGuard:
    """The local folders one worker writes into, and whether they can take a job.

    A disk must be writable (a small file can be created and removed in it) and have
    ``min_free_mb``, and more once a job has run out of room on it: a job that filled it
    has freed, when its attempt was cleaned up, exactly the room it had and that was not
    enough, so the disk must then have twice that before the worker claims again
    (:meth:`ran_out` with :attr:`DiskFault.FULL`); a job that succeeds resets it. A job
    that met a read-only or unwritable disk asks for no more room: the disk is fine again
    as soon as it takes writes.
    """

    def __init__(self, min_free_mb: float):
        self.min_free_bytes = int(min_free_mb * 1024 * 1024)
        self._needed: dict[int, int] = {}  # st_dev -> bytes, after a job ran out there
        self._pending: set[Path] = set()

    def _free(self, where: Path) -> tuple[os.statvfs_result, int]:
        st = os.statvfs(where)
        return st, st.f_bavail * st.f_frsize

    def ran_out(self, folders: Iterable[Path], fault: DiskFault = DiskFault.FULL) -> None:
        """A job met ``fault`` in one of ``folders``. Out of room: what it needs is
        measured at the next :meth:`problem`, once its attempt has been cleaned up.
        Unwritable: nothing to remember, :meth:`problem` probes the disk each time."""
        if fault is DiskFault.FULL:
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

    def fault(self, folders: Iterable[Path]) -> tuple[DiskFault, str] | None:
        """Why these folders cannot take a job now, and which fault it is (None: they
        can). A read-only or unwritable disk says ``disk read-only at ...`` or ``disk not
        writable at ...``, a full one ``disk full: ...``."""
        self._measure_pending()
        for folder in folders:
            where = _existing(folder)
            try:
                st, free = self._free(where)
                dev = where.stat().st_dev
            except OSError as exc:
                return DiskFault.UNWRITABLE, f"disk not readable at {where}: {exc.strerror}"
            if st.f_flag & os.ST_RDONLY:
                return DiskFault.UNWRITABLE, f"disk read-only at {where}"
            if not os.access(where, os.W_OK):
                return DiskFault.UNWRITABLE, f"disk not writable at {where} by this worker"
            try:
                probe_write(where)
            except OSError as exc:
                fault = errno_fault(exc.errno) or DiskFault.UNWRITABLE
                if fault is DiskFault.UNWRITABLE:
                    what = "read-only" if exc.errno == errno.EROFS else "not writable"
                    return fault, f"disk {what} at {where}: {exc.strerror}"
                return fault, f"disk full at {where}: {exc.strerror}"
            needed = self._needed.get(dev, self.min_free_bytes)
            if free < needed:
                why = (
                    "FARM_MIN_FREE_MB"
                    if needed == self.min_free_bytes
                    else "twice what the last job that ran out of room there had"
                )
                return DiskFault.FULL, (
                    f"disk full: only {free / 2**20:.1f} MiB free on {where}"
                    f" (the worker needs {needed / 2**20:.1f} MiB: {why})"
                )
        return None

    def problem(self, folders: Iterable[Path]) -> str | None:
        """Why these folders cannot take a job now (None: they can)."""
        found = self.fault(folders)
        return None if found is None else found[1]
