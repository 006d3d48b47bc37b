"""``farm exclude``, ``include`` and ``cancel``: one job's place in its run, changed
under the operator's name (:func:`farm.cli.operator_common.change_job`), with who and
when the ledger recorded it."""

from __future__ import annotations

from typing import Annotated

import typer

from farm.cli.operator_common import change_job, report, when
from farm.cli.options import JobArg, Target, with_target
from farm.operator import actions


@with_target()
def exclude_command(
    video: JobArg,
    reason: Annotated[
        actions.ExcludeReason,
        typer.Option("--reason", help="Why the video is taken out.", case_sensitive=False),
    ],
    note: Annotated[str, typer.Option("--note", help="Free text for the record.")] = "",
    *,
    target: Target,
) -> None:
    """Take a video out of the run (who and when are recorded; export skips it)."""
    job_id, prev, after = change_job(
        video,
        target,
        lambda conn, job_id, who: actions.exclude(conn, job_id, reason, note=note, who=who),
    )
    report(
        target.as_json,
        {
            "job": job_id,
            "previous_state": prev,
            "state": after.state.value,
            "reason": after.exclude_reason,
            "note": after.exclude_note,
            "by": after.excluded_by,
            "at": after.excluded_at,
        },
        f"[magenta]excluded[/magenta] {job_id} (was {prev}): {after.exclude_reason}"
        + (f" - {after.exclude_note}" if after.exclude_note else "")
        + f", by {after.excluded_by} at {when(after.excluded_at)}",
    )


@with_target()
def include_command(
    video: JobArg,
    *,
    target: Target,
) -> None:
    """Take an excluded video back into the run."""
    # A refusal (the job is not excluded) is a LedgerError, reported by open_ledger.
    job_id, state, after = change_job(
        video,
        target,
        lambda conn, job_id, who: actions.include(conn, job_id, who=who),
    )
    included_at = after.raw.get("included_at")
    at = int(included_at) / 1000.0 if included_at else None
    who = after.raw.get("included_by")
    report(
        target.as_json,
        {"job": job_id, "state": state, "by": who, "at": at},
        f"[green]included[/green] {job_id}: now {state}, by {who} at {when(at)}"
        + (" (message sent to the queue)" if state == "queued" else ""),
    )


@with_target()
def cancel_command(
    video: JobArg,
    *,
    target: Target,
) -> None:
    """Cancel a queued or running job: its Blender is killed, nothing of it is kept, and
    it ends as failed (cancelled); `farm requeue` brings it back."""
    job_id, prev, after = change_job(
        video,
        target,
        lambda conn, job_id, who: actions.cancel(conn, job_id, who=who),
    )
    who = after.raw.get("cancelled_by")
    report(
        target.as_json,
        {"job": job_id, "previous_state": prev, "state": after.state.value, "by": who},
        f"[red]cancelled[/red] {job_id} (was {prev}), by {who}"
        + ("; its worker stops it at its next heartbeat" if prev == "running" else ""),
    )
