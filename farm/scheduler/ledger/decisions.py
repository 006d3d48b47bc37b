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
        return self._decide("cancel", job_id, who, missing=LookupError)

    def exclude(self, job_id: str, reason: str, *, note: str = "", who: str = "") -> str:
        """Take a job out of the run (any state); returns its previous state."""
        return self._decide("exclude", job_id, reason, note, who)

    def include(self, job_id: str, *, who: str = "") -> str:
        """Take an excluded job back into the run; returns its new state.

        ``succeeded`` / ``failed`` when it was excluded after it finished, ``queued``
        otherwise (the caller must then publish its message). Refused for a job that
        is not excluded, so a stray click cannot move a running job.
        """
        return self._decide("include", job_id, who)

    def exclusions(self, run: str) -> dict[str, Exclusion]:
        """Every exclusion of the run by job id (the operator's records)."""
        return {
            job_id: Exclusion.from_json(job_id, raw)
            for job_id, raw in self.r.hscan_iter(self._exclusions_key(run), count=1000)
        }

    def _decide(
        self, script: str, job_id: str, *args: str, missing: type[Exception] = LedgerError
    ) -> str:
        """Run a decision's script; its detail (a state), or the refusal as a
        :class:`LedgerError` (``missing``: what a job that does not exist raises)."""
        status, detail = self._call(script, job_id, *args)
        if status == "missing":
            raise missing(f"no job {job_id!r}")
        if status == "not_excluded":
            raise LedgerError(f"job {job_id!r} is not excluded (it is {detail})")
        if status == "state":
            raise LedgerError(f"{job_id} is {detail}: only planned, queued or running jobs")
        return detail
