"""The operator's state changes: exclude, include, re-queue, cancel, and a run's pause,
resume and priority. The CLI and the dashboard both call these, so they behave alike.

Re-queueing is deliberately narrow: only *failed* jobs move. The ledger's enqueue
script would also take excluded ones, but an exclusion is a person's decision about a
video, and a bulk "requeue everything that failed in this sequence" must never undo
it; an excluded job comes back only through :func:`include`. Every job that moves to
``queued`` gets its Celery message at once, through the farm's own publisher.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

from farm.broker.celery_app import reprioritise
from farm.contract import SPLITS
from farm.operator.views import several_runs
from farm.scheduler.connection import LedgerConnection
from farm.scheduler.ledger import JobRecord, JobState, LedgerError
from farm.scheduler.priority import RunPriority
from farm.scheduler.submit import submitter


class ExcludeReason(StrEnum):
    """Why a person took a video out (the paper's two classes, and anything else)."""

    CLOTH_FAILURE = "cloth_failure"
    GT_ERROR = "gt_error"
    OTHER = "other"


def default_operator() -> str:
    """``user@host``: who is recorded when no name is given (as for a submit)."""
    return submitter()


def resolve_job(conn: LedgerConnection, ref: str, run: str | None = None) -> JobRecord:
    """A job from its id (``run/split/video``) or, within a run, its video name."""
    ledger = conn.ledger
    ref = ref.strip().strip("/")
    if "/" in ref:
        rec = ledger.job(ref)
        if rec is None:
            raise LookupError(f"no job {ref!r} in the ledger")
        return rec
    runs = [run] if run else ledger.runs()
    found = [
        rec
        for r in runs
        for split in SPLITS
        if (rec := ledger.job(f"{r}/{split}/{ref}")) is not None
    ]
    if not found:
        where = f"run {run!r}" if run else f"runs {', '.join(runs) or '(none)'}"
        raise LookupError(
            f"no video {ref!r} in {where}; give a job id (run/split/video) or a video name"
            " like <sequence>_s<subject>_f<start>"
        )
    if len(found) > 1:
        raise LookupError(
            several_runs(sorted({r.run for r in found}), f"video {ref!r} is in several runs")
        )
    return found[0]


@dataclass
class RequeueOutcome:
    queued: list[str] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)  # id -> why
    published: int = 0


def requeue(
    conn: LedgerConnection, job_ids: list[str], *, clear: bool = False, who: str | None = None
) -> RequeueOutcome:
    """Send failed jobs back to the queue (and publish their messages).

    With ``clear`` the failure counters, class, message and flag are reset, so the job
    gets the full attempt cap again; without it, one more content failure fails it.
    The attempt list is kept either way: it is the job's history. ``who`` is recorded
    (default ``user@host``).
    """
    ledger = conn.ledger
    out = RequeueOutcome()
    candidates = []
    for job_id, rec in zip(job_ids, _records(conn, job_ids), strict=True):
        if rec is None:
            out.skipped[job_id] = "no such job"
        elif rec.state is JobState.EXCLUDED:
            out.skipped[job_id] = (
                f"excluded ({rec.exclude_reason or '?'} by {rec.excluded_by or '?'});"
                " `farm include` it first"
            )
        elif rec.state is not JobState.FAILED:
            out.skipped[job_id] = f"not failed (it is {rec.state.value})"
        else:
            candidates.append(job_id)
    # The script moves only jobs that are still failed at this instant.
    out.queued = ledger.enqueue(
        candidates, from_states=(JobState.FAILED,), reset=clear, who=who or default_operator()
    )
    for job_id in set(candidates) - set(out.queued):
        out.skipped[job_id] = "changed state meanwhile"
    out.published = conn.publish(out.queued)
    return out


def failed_jobs(
    conn: LedgerConnection, run: str, *, sequence: str | None = None, split: str | None = None
) -> list[str]:
    """Ids of a run's failed jobs, optionally of one sequence (or ``split/sequence``)."""
    ledger = conn.ledger
    ids = [i for i, _ in ledger.state_members(run, JobState.FAILED)]
    if not (sequence or split):
        return ids
    rows = ledger.field_rows(ids, ("split", "sequence"))
    return [
        job_id
        for job_id, f in zip(ids, rows, strict=True)
        if (not sequence or sequence in (f["sequence"], f"{f['split']}/{f['sequence']}"))
        and (not split or f["split"] == split)
    ]


def exclude(
    conn: LedgerConnection, job_id: str, reason: ExcludeReason | str, *, note: str = "", who: str
) -> str:
    """Take a video out of the run; returns the state it was in. Export skips it."""
    try:
        reason = ExcludeReason(reason)
    except ValueError:
        raise ValueError(
            f"exclusion reason must be one of {[r.value for r in ExcludeReason]}, got {reason!r}"
        ) from None
    if len(note) > 2000:
        raise ValueError(f"exclusion note is {len(note)} characters; at most 2000")
    return conn.ledger.exclude(job_id, reason.value, note=note, who=who)


def cancel(conn: LedgerConnection, job_id: str, *, who: str) -> str:
    """Cancel a queued or running job; returns the state it was in. It ends as failed
    (``cancelled``), and ``farm requeue`` brings it back."""
    return conn.ledger.cancel(job_id, who=who)


def pause(conn: LedgerConnection, run: str, *, who: str) -> None:
    """Stop workers from starting the run's jobs (running ones finish)."""
    if not conn.ledger.pause_run(run, who=who):
        raise LookupError(f"no run {run!r}")


def resume(conn: LedgerConnection, run: str, *, who: str) -> int | None:
    """Let workers start a paused run's jobs again; returns how many queued jobs were
    published (their messages were dropped while it was paused), None if it was not
    paused."""
    ledger = conn.ledger
    if ledger.run_paused(run) is None:
        if run not in ledger.runs():
            raise LookupError(f"no run {run!r}")
        return None
    ids = ledger.resume_run(run, who=who)
    return conn.publish(ids) if ids else 0


def set_priority(
    conn: LedgerConnection, run: str, priority: RunPriority | str, *, who: str
) -> tuple[RunPriority, int]:
    """Give a run another priority; returns the one it had and how many waiting
    messages of its jobs moved to the new priority's list (so that they are taken in
    the new order at once, not only the jobs published from now on)."""
    try:
        level = RunPriority(priority)
    except ValueError:
        raise ValueError(
            f"priority must be one of {[p.value for p in RunPriority]}, got {priority!r}"
        ) from None
    before = conn.ledger.set_run_priority(run, level, who=who)
    moved = reprioritise(conn.celery, conn.settings.queue, f"{run}/", level.broker_priority)
    return before, moved


def include(conn: LedgerConnection, job_id: str, *, who: str) -> str:
    """Take an excluded video back; returns its new state (published if ``queued``)."""
    state = conn.ledger.include(job_id, who=who)
    if state == JobState.QUEUED.value:
        conn.publish([job_id])
    return state


def _records(conn: LedgerConnection, ids: list[str]) -> list[JobRecord | None]:
    ledger = conn.ledger
    return [ledger.job(i) for i in ids]


__all__ = [
    "ExcludeReason",
    "LedgerError",
    "RequeueOutcome",
    "RunPriority",
    "cancel",
    "default_operator",
    "exclude",
    "failed_jobs",
    "include",
    "pause",
    "requeue",
    "resolve_job",
    "resume",
    "set_priority",
]
