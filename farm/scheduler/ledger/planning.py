"""Adding planned jobs to a run and moving them to the queue."""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence

from farm.scheduler.ledger.base import LedgerBase
from farm.scheduler.ledger.records import JobState, job_fields
from farm.scheduler.plan import PlannedJob


class PlanningMixin(LedgerBase):
    """Adding planned jobs to a run and moving them to the queue."""

    def add_jobs(
        self, jobs: Iterable[PlannedJob], *, enqueue: bool = False, batch: int = 500
    ) -> list[str]:
        """Create jobs that do not exist yet; returns the ids created (in order).

        With ``enqueue`` they go straight to ``queued`` (the caller then publishes
        their messages); otherwise they wait in ``planned``. Per batch: the ids the
        ledger has already are looked up first (:meth:`new_jobs`), so re-submitting a
        run does not even build their fields, then one script adds the others
        (:meth:`add_job_args`; it checks again, so a concurrent submit adds nothing
        twice).
        """
        added: list[str] = []
        chunk: list[PlannedJob] = []
        for job in jobs:
            chunk.append(job)
            if len(chunk) >= batch:
                added += self.add_job_args(self.job_args(self.new_jobs(chunk)), enqueue=enqueue)
                chunk = []
        if chunk:
            added += self.add_job_args(self.job_args(self.new_jobs(chunk)), enqueue=enqueue)
        return added

    def new_jobs(self, jobs: Sequence[PlannedJob], *, batch: int = 2000) -> list[PlannedJob]:
        """Those of ``jobs`` the ledger does not have (one ZMSCORE per run and batch)."""
        known: set[str] = set()
        for i in range(0, len(jobs), batch):
            by_run: dict[str, list[str]] = {}
            for job in jobs[i : i + batch]:
                by_run.setdefault(job.spec.run, []).append(job.job_id)
            pipe = self.r.pipeline(transaction=False)
            for run, ids in by_run.items():
                pipe.zmscore(self._run_key(run, "jobs"), ids)
            for ids, scores in zip(by_run.values(), pipe.execute(), strict=True):
                known.update(i for i, sc in zip(ids, scores, strict=True) if sc is not None)
        return [job for job in jobs if job.job_id not in known] if known else list(jobs)

    @staticmethod
    def job_args(jobs: Iterable[PlannedJob]) -> list[str]:
        """The add_jobs script's arguments for these jobs (pure Python: a submitter can
        build the next batch's while the ledger adds this one)."""
        argv: list[str] = []
        for job in jobs:
            fields = job_fields(job)
            spec = fields.pop("spec")
            argv += (job.job_id, json.dumps(fields), spec)
        return argv

    def add_job_args(self, argv: Sequence[str], *, enqueue: bool = False) -> list[str]:
        """Run the add_jobs script on :meth:`job_args`; returns the ids it created."""
        state = JobState.QUEUED if enqueue else JobState.PLANNED
        return self._call("add_jobs", state.value, *argv) if argv else []

    def enqueue(
        self,
        ids: Sequence[str],
        *,
        from_states: Iterable[JobState] = (JobState.PLANNED,),
        reset: bool = False,
        batch: int = 1000,
        who: str = "",
    ) -> list[str]:
        """Move jobs to ``queued`` from the given states; returns the ids that moved.
        ``who`` (a person's re-queue) is recorded in each event and job (``requeued_by``)."""
        allowed = ",".join(JobState(s).value for s in from_states)
        moved: list[str] = []
        flag = "1" if reset else "0"
        for i in range(0, len(ids), batch):
            moved += self._call("enqueue", allowed, flag, who, *ids[i : i + batch])
        return moved

    def requeue(self, ids: Sequence[str], *, reset: bool = True, who: str = "") -> list[str]:
        """A person's requeue of failed or excluded jobs, clearing their failure history."""
        return self.enqueue(
            ids, from_states=(JobState.FAILED, JobState.EXCLUDED), reset=reset, who=who
        )

    def due_retries(self, *, limit: int = 1000) -> list[str]:
        """Queued jobs whose retry back-off is over (taken off the back-off index; the
        caller publishes them)."""
        due: list[str] = []
        while True:
            ids = self._call("due_retries", limit)
            due += ids
            if len(ids) < limit:
                return due

    def waiting_retries(self, ids: Sequence[str]) -> set[str]:
        """Those of ``ids`` that wait out a back-off (published when due, not before)."""
        if not ids:
            return set()
        scores = self.r.zmscore(f"{self.p}:retries", list(ids))
        return {i for i, sc in zip(ids, scores, strict=True) if sc is not None}
