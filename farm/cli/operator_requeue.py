"""``farm requeue``: failed jobs back to the queue, named or all of a run's (by
sequence or split), with a dry run; excluded jobs are never re-queued."""

from __future__ import annotations

import difflib
from typing import Annotated

import typer

from farm.cli.exit_codes import ExitCode
from farm.cli.operator_common import console, err_console, fail, open_ledger, print_json
from farm.cli.options import ByOpt, FarmOutOpt, JsonOpt, RedisOpt, RunOpt
from farm.cli.run_options import SplitName
from farm.operator import actions
from farm.operator.views import pick_run, worker_rows
from farm.scheduler.ledger import Ledger


def run_sequences(ledger: Ledger, run: str) -> list[str]:
    """The ``split/sequence`` names of a run's jobs, sorted."""
    ids = list(ledger.iter_jobs(run))
    rows = ledger.field_rows(ids, ("split", "sequence"))
    return sorted({f"{f['split']}/{f['sequence']}" for f in rows if f["sequence"]})


def check_sequence(sequence: str, known: list[str], run: str) -> None:
    """Refuse a ``--sequence`` that names none of the run's sequences (``split/sequence``
    as ``farm status`` prints them, or the sequence alone), with the run's sequences and
    the closest one."""
    plain = {k.split("/", 1)[1] for k in known}
    if sequence in known or sequence in plain:
        return
    close = difflib.get_close_matches(sequence, [*known, *sorted(plain)], n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    shown = ", ".join(known[:20]) + (f" and {len(known) - 20} more" if len(known) > 20 else "")
    raise LookupError(
        f"run {run!r} has no sequence {sequence!r}{hint}; its sequences: {shown or '(none)'}"
    )


def requeue_command(
    jobs: Annotated[
        list[str] | None,
        typer.Argument(help="Job ids (run/split/video) or video names; default: every failed job."),
    ] = None,
    redis_url: RedisOpt = None,
    farm_out: FarmOutOpt = None,
    run: RunOpt = None,
    sequence: Annotated[
        str | None,
        typer.Option(
            "--sequence",
            help="Only failed jobs of this sequence: split/sequence (as farm status prints"
            " it) or the sequence alone.",
        ),
    ] = None,
    split: Annotated[
        SplitName | None, typer.Option("--split", help="Only failed jobs of this split.")
    ] = None,
    clear: Annotated[
        bool,
        typer.Option("--clear", help="Reset the failure history (counters, class, message)."),
    ] = False,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Show what would move.")] = False,
    by: ByOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Send failed jobs back to the queue. Excluded jobs are never re-queued."""
    with open_ledger(redis_url, farm_out) as conn:
        if jobs:
            if sequence or split:
                raise fail(ValueError("give job ids or --sequence/--split, not both"))
            ids = [actions.resolve_job(conn, j, run).id for j in jobs]
            run_name = run or "(by id)"
        else:
            run_name = pick_run(conn.ledger, run)
            if sequence:  # a LookupError: a usage error (open_ledger)
                check_sequence(sequence, run_sequences(conn.ledger, run_name), run_name)
            ids = actions.failed_jobs(conn, run_name, sequence=sequence, split=split)
        if dry_run:
            recs = conn.ledger.jobs(ids)
            out = {r.id: r.state.value for r in recs}
            if as_json:
                print_json({"would_queue": [i for i, s in out.items() if s == "failed"]})
            else:
                for i, s in out.items():
                    console.print(
                        f"{'would queue' if s == 'failed' else 'would skip (' + s + ')'} {i}"
                    )
            return
        res = actions.requeue(conn, ids, clear=clear, who=by)
        # Re-queued work goes nowhere without a worker: say so now, not after an hour.
        idle = bool(res.queued) and not any(w.alive for w in worker_rows(conn.ledger))
    if as_json:
        print_json(
            {
                "queued": res.queued,
                "skipped": res.skipped,
                "published": res.published,
                "clear": clear,
                "nobody_working": idle,
            }
        )
        return
    if not ids:
        console.print(
            f"nothing to re-queue: no failed jobs in {run_name}"
            + (
                f" matching {sequence or ''}{' ' + split if split else ''}"
                if (sequence or split)
                else ""
            )
        )
        return
    for job_id in res.queued:
        console.print(f"[cyan]queued[/cyan] {job_id}", highlight=False)
    for job_id, why in res.skipped.items():
        console.print(f"[yellow]skipped[/yellow] {job_id}: {why}", highlight=False)
    console.print(
        f"{len(res.queued)} re-queued ({res.published} messages sent)"
        + (", failure history cleared" if clear else "")
        + (f", {len(res.skipped)} skipped" if res.skipped else "")
    )
    if idle:
        err_console.print(
            "[yellow]warning:[/yellow] no live worker is registered: the re-queued jobs wait"
            " until one is started (farm worker --redis URL, or farm run --out OUT to resume"
            " a local run)",
            highlight=False,
            soft_wrap=True,
        )
    if jobs and res.skipped and not res.queued:  # none of the jobs named is failed
        raise typer.Exit(ExitCode.CONFLICT)
