"""The owning attempt's transitions: claim, heartbeat, complete, fail, release, reap."""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

from farm.contract import INFRASTRUCTURE_FAILURES, FailureClass
from farm.scheduler.ledger.base import LedgerBase, flat_fields
from farm.scheduler.ledger.records import ClaimResult, Completion, JobState, job_fields
from farm.scheduler.plan import PlannedJob


class TransitionsMixin(LedgerBase):
    """The owning attempt's transitions: claim, heartbeat, complete, fail, release, reap."""

    def claim(self, job_id: str, worker: str, token: str) -> ClaimResult:
        status, detail = self._call(
            "claim", job_id, worker, token, self._lease_ms(), self.settings.lost_cap
        )
        if status == "ok":
            return ClaimResult(True, "", detail, int(detail))
        return ClaimResult(False, status, detail)

    def heartbeat(
        self,
        job_id: str,
        token: str,
        *,
        frames_done: int | None = None,
        frames_expected: int | None = None,
    ) -> bool:
        """Renew the lease (and report progress). False: this attempt no longer owns the job."""
        status, _ = self._call(
            "heartbeat",
            job_id,
            token,
            self._lease_ms(),
            "" if frames_done is None else int(frames_done),
            "" if frames_expected is None else int(frames_expected),
        )
        return status == "ok"

    def owns(self, job_id: str, token: str) -> bool:
        """Whether ``token`` still owns the job (renews the lease as a side effect)."""
        return self.heartbeat(job_id, token)

    def complete(
        self,
        job_id: str,
        token: str,
        fields: dict[str, Any],
        *,
        outcome: str = "succeeded",
        follow_up: PlannedJob | None = None,
        renders: Sequence[PlannedJob] = (),
    ) -> Completion:
        """Mark the job succeeded; in the same step create its follow-up job and, for a
        finished simulation, its render jobs (queued). Refused (``accepted`` False)
        when the token no longer owns the job."""
        args: list[Any] = [job_id, token, json.dumps(flat_fields(fields)), outcome]
        args += [follow_up.job_id, json.dumps(job_fields(follow_up))] if follow_up else ["", ""]
        if renders:
            args.append(json.dumps([[r.job_id, json.dumps(job_fields(r))] for r in renders]))
        status, follow, *rest = self._call("complete", *args)
        if status != "ok":
            return Completion(False, None, [])
        created = json.loads(rest[0]) if rest and rest[0] else []
        return Completion(True, follow or None, created)

    def fail(
        self,
        job_id: str,
        token: str,
        failure_class: FailureClass,
        message: str,
        *,
        fields: dict[str, Any] | None = None,
        final: bool = False,
        backoff_s: float = 0.0,
    ) -> JobState | None:
        """Record a failed attempt; returns the job's new state, or None if refused.

        ``bad_input`` (and ``final=True``) fails the job at once; other content
        failures are retried until the attempt cap; infrastructure failures are
        retried until the lost cap. A returned ``queued`` must be published again,
        unless ``backoff_s`` > 0: then the job waits that long in the ledger's back-off
        index (a claim before then is refused) and :meth:`due_retries` hands it to the
        maintenance for publishing when it is due.
        """
        failure_class = FailureClass(failure_class)
        if final or failure_class is FailureClass.BAD_INPUT:
            kind = "final"
        elif failure_class in INFRASTRUCTURE_FAILURES:
            kind = "infra"
        else:
            kind = "content"
        res = self._call(
            "fail",
            job_id,
            token,
            failure_class.value,
            message,
            kind,
            self.settings.attempt_cap,
            self.settings.lost_cap,
            json.dumps(flat_fields(fields or {})),
            int(max(backoff_s, 0.0) * 1000),
        )
        if res[0] == "stale":
            return None
        return JobState(res[0])

    def release(self, job_id: str, token: str, reason: str) -> bool:
        """Hand an unfinished job back to the queue (shutdown); True if accepted."""
        return self._call("release", job_id, token, reason)[0] == "queued"

    def reap(self, *, limit: int = 1000) -> tuple[list[str], list[str]]:
        """Requeue every job whose lease expired; returns (requeued, failed) ids.

        After a gap in reaping longer than :meth:`outage_gap_s` (the ledger was
        unreachable, or no worker ran) nothing is reaped for one lease, so owners whose
        heartbeats could not reach the ledger either renew before their jobs are taken
        (reap.lua); :attr:`reap_held_until` then says until when (seconds, or None)."""
        requeued: list[str] = []
        failed: list[str] = []
        gap_ms = int(self.outage_gap_s() * 1000)
        while True:
            rq, fl, held = self._call(
                "reap", self.settings.lost_cap, limit, gap_ms, self._lease_ms()
            )
            self.reap_held_until = int(held) / 1000.0 if held else None
            requeued += rq
            failed += fl
            if len(rq) + len(fl) < limit:
                return requeued, failed

    def outage_gap_s(self) -> float:
        """A pause in reaping this long counts as an outage of the ledger: owners'
        heartbeats are due every heartbeat interval, and reapers pass every reaper
        interval, so a longer silence means neither reached it."""
        s = self.settings
        return max(3 * s.reaper_interval_s, s.heartbeat_interval_s)
