"""Archiving a run: its keys moved out of the ledger's way, and the record of who did it."""

from __future__ import annotations

import json
from dataclasses import dataclass

from farm.scheduler.ledger.base import LedgerBase
from farm.scheduler.ledger.records import JobState, LedgerError

#: The suffixes of a run's own keys (``<prefix>:run:<run>:<suffix>``), ARCHITECTURE.md's
#: key layout: what an archive moves next to the run's hash, jobs and control keys.
RUN_KEY_SUFFIXES = (
    "jobs",
    *(f"st:{s.value}" for s in JobState),
    "counts",
    "events",
    "failures",
    "tally",
    "failed_by_class",
    "excluded_by_reason",
    "done_frames",
    "gt_suspect",
)


@dataclass(frozen=True)
class RunArchive:
    """One archive of a run: who, when, how many jobs and keys, and where they went."""

    run: str
    n: int
    by: str
    at: float
    jobs: int
    keys: int
    under: str


class ArchiveMixin(LedgerBase):
    """Archiving a run (one script, atomic against every worker and operator)."""

    def _archive_key(self, run: str) -> str:
        return f"{self.p}:ctl:archive:{run}"

    def archive_run(self, run: str, *, who: str = "") -> RunArchive:
        """Move a run's keys under ``<prefix>:ctl:archived:<run>:<n>:`` and take it out
        of the run set; its videos are not touched. Refused (LedgerError) while a job of
        it runs, or while jobs wait in it and it is not paused; LookupError: no such run."""
        status, *rest = self._call("archive_run", run, who, *RUN_KEY_SUFFIXES)
        if status == "missing":
            raise LookupError(f"no run {run!r} in the ledger")
        if status == "running":
            raise LedgerError(
                f"run {run!r} has {rest[0]} running jobs: pause it (`farm pause --run {run}`)"
                " and archive it once they have finished"
            )
        if status == "unpaused":
            raise LedgerError(
                f"run {run!r} has {rest[0]} jobs still to do and is not paused: pause it"
                f" first (`farm pause --run {run}`), or let it finish"
            )
        archive = self.run_archive(run)
        assert archive is not None
        return archive

    def run_archive(self, run: str) -> RunArchive | None:
        """The run's latest archive; None if it was never archived."""
        h = self.r.hgetall(self._archive_key(run))
        if not h.get("count"):
            return None
        return RunArchive(
            run=run,
            n=int(h["count"]),
            by=h.get("by", ""),
            at=int(h.get("at", 0)) / 1000.0,
            jobs=int(h.get("jobs", 0)),
            keys=int(h.get("keys", 0)),
            under=h.get("under", ""),
        )

    def run_archives(self, run: str) -> list[RunArchive]:
        """Every archive of the run, oldest first."""
        h = self.r.hgetall(self._archive_key(run))
        out = []
        for n in range(1, int(h.get("count", 0)) + 1):
            raw = h.get(str(n))
            if raw:
                d = json.loads(raw)
                out.append(
                    RunArchive(
                        run=run,
                        n=n,
                        by=d["by"],
                        at=int(d["at"]) / 1000.0,
                        jobs=int(d["jobs"]),
                        keys=int(d["keys"]),
                        under=d["under"],
                    )
                )
        return out
