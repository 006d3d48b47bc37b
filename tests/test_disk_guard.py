"""The disk check before a claim (:class:`farm.worker.disk_guard.DiskGuard`): a full disk
and a read-only (or otherwise unwritable) one are told apart and clear differently. A
full disk is fine again at enough free space, twice what a job that ran out of room had;
a read-only one as soon as it takes writes again, whatever its free space.

The filesystem is faked here (its free space, the write probe), except in the last test,
which remounts a real tmpfs read-only and back (root only, as CI and the dev containers
run).
"""

from __future__ import annotations

import errno
import os
import subprocess
import threading
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
from farm_testing import real_tmpfs

from farm.worker import disk_guard
from farm.worker.disk_guard import (
    DiskFault,
    DiskGuard,
    disk_fault,
    message_fault,
    probe_write,
)
from farm.worker.gate import ClaimGate
from farm.worker.job_outcome import Outcome

MIB = 2**20


class FakeDisk:
    """A disk's free space and whether it takes writes, patched into the guard."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch, free_mb: float):
        self.free = int(free_mb * MIB)
        self.write_errors: list[int] = []  # errno values the next probes raise, in turn
        self.probes = 0
        monkeypatch.setattr(DiskGuard, "_free", lambda _guard, where: self._free(where))
        monkeypatch.setattr(disk_guard, "probe_write", self._probe)

    def _free(self, where: Path) -> tuple[os.statvfs_result, int]:
        return os.statvfs(where), self.free

    def _probe(self, where: Path) -> None:
        self.probes += 1
        if self.write_errors:
            code = self.write_errors.pop(0)
            raise OSError(code, os.strerror(code), str(where))


def _ten_mib_free(
    monkeypatch: pytest.MonkeyPatch, folder: Path
) -> tuple[FakeDisk, DiskGuard, list[Path]]:
    """A fake disk with 10 MiB free under ``folder`` and a guard that wants 4 MiB."""
    return FakeDisk(monkeypatch, free_mb=10), DiskGuard(min_free_mb=4), [folder]


def test_a_read_only_disk_resumes_once_writable_although_free_space_is_low(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    disk, guard, folders = _ten_mib_free(monkeypatch, tmp_path)
    erofs = OSError(errno.EROFS, "Read-only file system")
    # What the worker does after a job failed on it (procedure.py, gate.ran_out_of_room).
    guard.ran_out(folders, disk_fault(erofs) or DiskFault.FULL)
    disk.write_errors = [errno.EROFS, errno.EROFS]
    for _ in range(2):
        found = guard.fault(folders)
        assert found is not None and found[0] is DiskFault.UNWRITABLE, found
        assert found[1].startswith(f"disk read-only at {tmp_path}"), found
    # Writable again with the same 10 MiB free, under the 20 MiB a full disk would need.
    assert guard.problem(folders) is None
    assert disk.probes == 3


def test_a_full_disk_still_waits_for_twice_the_room(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    disk, guard, folders = _ten_mib_free(monkeypatch, tmp_path)
    guard.ran_out(folders, disk_fault(OSError(errno.ENOSPC, "No space left on device")))
    found = guard.fault(folders)
    assert found is not None and found[0] is DiskFault.FULL, found
    assert found[1].startswith("disk full: only 10.0 MiB free"), found
    assert "needs 20.0 MiB" in found[1] and "twice" in found[1], found
    disk.free = 19 * MIB
    assert guard.problem(folders) is not None, "still short of twice the room"
    disk.free = 20 * MIB
    assert guard.problem(folders) is None
    # A job that fit resets it: under FARM_MIN_FREE_MB it is full, at it fine.
    guard.job_fit()
    disk.free = 3 * MIB
    assert "FARM_MIN_FREE_MB" in (guard.problem(folders) or "")
    disk.free = 4 * MIB
    assert guard.problem(folders) is None


def test_a_probe_that_finds_no_room_is_a_full_disk(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    disk = FakeDisk(monkeypatch, free_mb=100)
    disk.write_errors = [errno.ENOSPC, errno.EACCES]
    guard = DiskGuard(min_free_mb=4)
    assert guard.fault([tmp_path]) == (
        DiskFault.FULL,
        f"disk full at {tmp_path}: No space left on device",
    )
    found = guard.fault([tmp_path])
    assert found is not None and found[0] is DiskFault.UNWRITABLE, found
    assert found[1].startswith(f"disk not writable at {tmp_path}"), found
    assert guard.fault([tmp_path]) is None


def test_faults_are_told_apart_from_errnos_and_messages() -> None:
    for code in (errno.ENOSPC, errno.EDQUOT):
        assert disk_fault(OSError(code, os.strerror(code))) is DiskFault.FULL
    for code in (errno.EROFS, errno.EACCES, errno.EPERM):
        assert disk_fault(OSError(code, os.strerror(code))) is DiskFault.UNWRITABLE
    assert disk_fault(OSError(errno.ENOENT, "No such file")) is None
    try:
        try:
            raise OSError(errno.EROFS, "Read-only file system")
        except OSError as inner:
            raise RuntimeError("copy failed") from inner
    except RuntimeError as outer:
        assert disk_fault(outer) is DiskFault.UNWRITABLE
    assert message_fault("write: [Errno 28] No space left on device") is DiskFault.FULL
    assert message_fault("Disk quota exceeded") is DiskFault.FULL
    assert message_fault("local disk error: Read-only file system (errno 30)") is (
        DiskFault.UNWRITABLE
    )
    assert message_fault("Blender crashed") is None and message_fault(None) is None


def test_the_real_probe_leaves_nothing_behind(tmp_path: Path) -> None:
    probe_write(tmp_path)
    assert list(tmp_path.iterdir()) == []


class _Ledger:
    def __init__(self) -> None:
        self.states: list[tuple[str, str]] = []
        self.notes: list[dict[str, Any]] = []

    def set_worker_fields(self, name: str, **fields: Any) -> None:
        self.states.append((fields["state"], fields["state_reason"]))

    def now_ms(self) -> int:  # the ledger's clock (Redis TIME)
        return 1_800_000_000_000

    def note(self, run: str, job_id: str, event: str, **fields: Any) -> None:
        self.notes.append({"event": event, **fields})


def test_the_gate_pauses_as_read_only_and_resumes_when_writable(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """The worker's registry state says ``paused`` with a read-only reason (alerts treat a
    paused worker as one that cannot take work), and clears once the disk takes writes."""
    disk = FakeDisk(monkeypatch, free_mb=10)
    disk.write_errors = [errno.EROFS] * 3
    ledger = _Ledger()
    published: list[list[str]] = []
    places = SimpleNamespace(run=lambda run: run, work_folders=lambda run: [tmp_path])
    settings = SimpleNamespace(min_free_mb=4.0, disk_check_interval_s=0.0)
    gate = ClaimGate(
        ledger,  # type: ignore[arg-type]
        published.append,
        SimpleNamespace(name="w1"),  # type: ignore[arg-type]
        settings,  # type: ignore[arg-type]
        places,  # type: ignore[arg-type]
    )
    gate.ran_out_of_room("r", DiskFault.UNWRITABLE)
    rec = SimpleNamespace(id="job-1", run="r")
    shutdown = SimpleNamespace(requested=False)
    out = gate.pause_while_disks_are_full(rec, threading.Event(), shutdown)  # type: ignore[arg-type]
    assert out is not None and out.outcome is Outcome.DROPPED, out
    assert published == [["job-1"]], "the job went back to the queue"
    state, reason = ledger.states[0]
    assert state == "paused" and reason.startswith(f"disk read-only at {tmp_path}"), ledger.states
    assert ledger.states[-1] == ("", ""), "resumed"
    assert "disk read-only" in ledger.notes[0]["reason"], ledger.notes
    assert gate.pause_while_disks_are_full(rec, threading.Event(), shutdown) is None  # type: ignore[arg-type]


@pytest.fixture
def tmpfs(tmp_path: Path) -> Iterator[Path]:
    """A real small tmpfs (root only, asserted)."""
    with real_tmpfs(tmp_path / "disk", "8m") as mnt:
        yield mnt


def test_a_real_read_only_remount_pauses_and_a_writable_one_resumes(tmpfs: Path) -> None:
    # 8 MiB of tmpfs and FARM_MIN_FREE_MB 3: twice the free space would never be there.
    guard = DiskGuard(min_free_mb=3)
    folders = [tmpfs / "work", tmpfs / "out"]
    subprocess.run(["mount", "-o", "remount,ro", str(tmpfs)], check=True)
    try:
        with pytest.raises(OSError) as failed:
            (tmpfs / "frame.png").write_bytes(b"x")
        guard.ran_out(folders, disk_fault(failed.value) or DiskFault.FULL)
        found = guard.fault(folders)
        assert found == (DiskFault.UNWRITABLE, f"disk read-only at {tmpfs}"), found
    finally:
        subprocess.run(["mount", "-o", "remount,rw", str(tmpfs)], check=True)
    assert guard.problem(folders) is None
    assert list(tmpfs.iterdir()) == []
