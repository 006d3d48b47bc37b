"""A person's decisions about one job: cancel, exclude, include."""

from __future__ import annotations

from farm.scheduler.ledger.base import LedgerBase
from farm.scheduler.ledger.records import Exclusion, LedgerError


class DecisionsMixin(LedgerBase):
    """A person's decisions about one job: cancel, exclude, include."""

    def cancel(self, job_id: str, *, who: str) -> str:
        """Cancel a planned, queued or running job; returns the state it was in. It ends
        failed with class ``cancelled``; a running attempt is fenced off (its worker
        kills Blender at its next heartbeat and hands nothing back)."""
        status, detail = self._call("cancel", job_id, who)
        if status == "missing":
            raise LookupError(f"no job {job_id!r}")
        if status == "state":
            raise LedgerError(f"{job_id} is {detail}: only planned, queued or running jobs")
        return detail

    def exclude(self, job_id: str, reason: str, *, note: str = "", who: str = "") -> str:
        """Take a job out of the run (any state); returns its previous state."""
        status, prev = self._call("exclude", job_id, reason, note, who)
        if status == "missing":
            raise LedgerError(f"no job {job_id!r}")
        return prev

    def include(self, job_id: str, *, who: str = "") -> str:
        """Take an excluded job back into the run; returns its new state.

        ``succeeded`` / ``failed`` when it was excluded after it finished, ``queued``
        otherwise (the caller must then publish its message). Refused for a job that
        is not excluded, so a stray click cannot move a running job.
        """
        status, state = self._call("include", job_id, who)
        if status == "missing":
            raise LedgerError(f"no job {job_id!r}")
        if status == "not_excluded":
            raise LedgerError(f"job {job_id!r} is not excluded (it is {state})")
        return state

    def exclusions(self, run: str) -> dict[str, Exclusion]:
        """Every exclusion of the run by job id (the operator's records)."""
        return {
            job_id: Exclusion.from_json(job_id, raw)
            for job_id, raw in self.r.hscan_iter(self._exclusions_key(run), count=1000)
        }
