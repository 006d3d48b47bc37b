"""``farm status``, ``requeue``, ``exclude``, ``include``, ``cancel``, ``pause``,
``resume``, ``logs``.

Every command reads the ledger the workers write: ``--redis URL`` on a cluster,
``--farm-out OUT`` for a local run (live, or ended: see :mod:`farm.scheduler.connection`),
else ``FARM_REDIS_URL`` (the options: :mod:`farm.cli.options`). ``--json`` prints one
JSON document on stdout for scripts; everything else is Rich tables for people, whose
name columns fold rather than cut a name (:mod:`farm.cli.console`). A refusal of the
ledger because of a job's or run's state exits with ``ExitCode.CONFLICT``
(:mod:`farm.cli.exit_codes`), bad input with ``ExitCode.USAGE``.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import datetime
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Group
from rich.live import Live
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn
from rich.table import Table
from rich.text import Text

from farm.cli import app
from farm.cli.console import stderr_console, stdout_console
from farm.cli.exit_codes import ExitCode, exit_code_for
from farm.cli.options import ByOpt, FarmOutOpt, JobArg, JsonOpt, RedisOpt, RunOpt
from farm.cli.run_options import SplitName
from farm.errors import FarmError
from farm.operator import actions
from farm.operator.logs import job_logs, store_logs, tail
from farm.operator.tracker import RunTracker
from farm.operator.views import (
    RunOverview,
    format_duration,
    overview,
    pick_run,
    worker_rows,
)
from farm.scheduler.connection import LedgerConnection, connect
from farm.scheduler.ledger import JobRecord, JobState
from farm.scheduler.priority import RunPriority
from farm.storage.roots import OutputRoot

console = stdout_console()
err_console = stderr_console()

STATE_STYLE = {
    "planned": "dim",
    "queued": "cyan",
    "running": "yellow",
    "succeeded": "green",
    "failed": "red",
    "excluded": "magenta",
}


def _fail(exc: BaseException) -> typer.Exit:
    """One line on stderr; the exit status says what kind of error (exit_code_for)."""
    err_console.print(f"[red]error:[/red] {escape(str(exc))}", highlight=False, soft_wrap=True)
    return typer.Exit(exit_code_for(exc))


@contextmanager
def _ledger(redis_url: str | None, farm_out: Path | None) -> Iterator[LedgerConnection]:
    try:
        conn = connect(redis_url, farm_out)
    except FarmError as exc:
        raise _fail(exc) from None
    try:
        yield conn
    except (FarmError, LookupError, ValueError) as exc:
        raise _fail(exc) from None
    finally:
        conn.close()


def _when(ts: float | None) -> str:
    if ts is None:
        return "-"
    return datetime.fromtimestamp(ts).strftime("%Y-%m-%d %H:%M:%S")


def _print_json(obj: Any) -> None:
    sys.stdout.write(json.dumps(obj, indent=2, default=str) + "\n")
    sys.stdout.flush()


def _first_line(text: str, width: int = 100) -> str:
    line = text.strip().splitlines()[0] if text.strip() else ""
    return line if len(line) <= width else line[: width - 1] + "…"


# -- status ------------------------------------------------------------------------------


def _state_cells(jobs: dict[str, int]) -> list[Text]:
    return [Text(str(jobs.get(s.value, 0) or ""), style=STATE_STYLE[s.value]) for s in JobState]


def _group_table(title: str, groups: list, label: str) -> Table:
    t = Table(title=title, title_justify="left", expand=False)
    t.add_column(label, overflow="fold")  # a sequence name, whole
    t.add_column("done", justify="right")
    for s in JobState:
        t.add_column(s.value, justify="right", style=STATE_STYLE[s.value])
    t.add_column("frames", justify="right")
    t.add_column("gt suspect", justify="right", style="bold red")
    for g in groups:
        t.add_row(
            g.name,
            f"{g.finished}/{g.total}",
            *_state_cells(g.jobs),
            f"{g.frames_done}/{g.frames_expected}",
            str(g.gt_suspect or ""),
        )
    return t


def _headline(ov: RunOverview) -> Text:
    states = "  ".join(
        f"{s.value} {ov.by_state.get(s.value, 0)}" for s in JobState if ov.by_state.get(s.value)
    )
    tp = ov.throughput
    rate = (
        f"{tp.frames_per_min:.1f} frames/min, {tp.jobs_per_hour:.1f} jobs/h"
        f" over the last {format_duration(tp.window_s)}"
        if tp.frames_per_min and tp.jobs_per_hour
        else "no job finished recently"
    )
    if ov.done:
        eta = "done"
    elif ov.paused_by is not None:
        eta = f"paused by {ov.paused_by} at {_when(ov.paused_at)} (farm resume)"
    elif ov.nobody_working:
        eta = "no live worker: queued jobs wait until one is started (farm worker / farm run)"
    else:
        eta = f"ETA {format_duration(ov.eta_s)} (at least)"
    text = Text()
    text.append(f"run {ov.run}", style="bold")
    text.append(f": {ov.total} jobs  {states}  priority {ov.priority}\n")
    text.append(f"frames {ov.frames_done}/{ov.frames_expected}  {rate}  {eta}")
    # Suspects are for a person to review (the dashboard's review page); nothing is
    # excluded without one.
    text.append(f"\ngt suspect {ov.gt_suspect}", style="bold red" if ov.gt_suspect else "")
    if ov.gt_suspect:
        text.append(
            ": succeeded videos whose ground truth is off the 2D detections; review them"
            " (farm exclude VIDEO --reason gt_error)"
        )
    return text


def _workers_table(ov: RunOverview) -> Table:
    t = Table(title="workers", title_justify="left")
    for col in ("worker", "host", "device", "current job", "heartbeat", "alive", "state"):
        t.add_column(col, overflow="fold")  # names and job ids whole, on more lines
    styles = {"paused": "yellow", "quarantined": "red", "silent": "red", "working": "green"}
    for w in ov.workers:
        device = w.device + (f":{w.gpu}" if w.gpu != "" else "")
        state = w.state + (f": {w.state_reason}" if w.state_reason else "")
        t.add_row(
            w.name,
            w.host,
            device,
            w.current_job or "-",
            f"{format_duration(w.heartbeat_age_s)} ago",
            Text("yes", style="green") if w.alive else Text("no", style="red"),
            Text(state, style=styles.get(w.state, "")),
        )
    if not ov.workers:
        t.add_row("(none registered)", "", "", "", "", "", "")
    return t


def _failures_table(ov: RunOverview) -> Table:
    classes = ", ".join(f"{k} {v}" for k, v in ov.failed_by_class.items()) or "none"
    t = Table(title=f"recent failures (failed jobs by class: {classes})", title_justify="left")
    for col in ("when", "job", "what", "class", "message"):
        t.add_column(col, overflow="fold")
    for f in ov.recent_failures:
        style = "red" if f.type == "failed" else "yellow"
        t.add_row(
            _when(f.ts), f.job, Text(f.type, style=style), f.failure_class, _first_line(f.message)
        )
    return t


def status_renderable(ov: RunOverview, *, sequences: bool = True) -> Group:
    parts: list[Any] = [_headline(ov), _group_table("by split", ov.splits, "split")]
    if sequences:
        parts.append(_group_table("by sequence", ov.sequences, "split/sequence"))
    parts.append(_workers_table(ov))
    if ov.recent_failures or ov.failed_by_class:
        parts.append(_failures_table(ov))
    if ov.excluded_by_reason:
        parts.append(
            Text("excluded: " + ", ".join(f"{k} {v}" for k, v in ov.excluded_by_reason.items()))
        )
    return Group(*parts)


def _progress(ov: RunOverview) -> Progress:
    """Job bars (finished of total) for the run and each split, frames alongside."""
    p = Progress(
        TextColumn("{task.description:<22}"),
        BarColumn(bar_width=40),
        MofNCompleteColumn(),
        TextColumn("jobs  {task.fields[frames]} frames  {task.fields[states]}"),
        auto_refresh=False,
    )

    def add(name: str, total: int, finished: int, fd: int, fe: int, jobs: dict[str, int]) -> None:
        states = " ".join(f"{k[:4]} {v}" for k, v in jobs.items() if v)
        p.add_task(
            name, total=max(total, 1), completed=finished, frames=f"{fd}/{fe}", states=states
        )

    terminal = sum(ov.by_state.get(s, 0) for s in ("succeeded", "failed", "excluded"))
    add(f"run {ov.run}", ov.total, terminal, ov.frames_done, ov.frames_expected, ov.by_state)
    for g in ov.splits:
        add(g.name, g.total, g.finished, g.frames_done, g.frames_expected, g.jobs)
    return p


@app.command("status")
def status_command(
    redis_url: RedisOpt = None,
    farm_out: FarmOutOpt = None,
    run: RunOpt = None,
    watch: Annotated[
        bool, typer.Option("--watch", help="Live progress bars until the run is done.")
    ] = False,
    interval: Annotated[
        float, typer.Option("--interval", min=0.2, help="Seconds between --watch refreshes.")
    ] = 2.0,
    failures: Annotated[int, typer.Option("--failures", min=0, help="Recent failures shown.")] = 10,
    sequences: Annotated[
        bool, typer.Option("--sequences/--no-sequences", help="The per-sequence table.")
    ] = True,
    as_json: JsonOpt = False,
) -> None:
    """Jobs by state per split and sequence, frames, throughput, ETA, workers, failures,
    and the succeeded videos whose ground truth the 2D check flagged (gt_suspect)."""
    with _ledger(redis_url, farm_out) as conn:
        tracker = RunTracker(conn.ledger, pick_run(conn.ledger, run))
        ov = overview(tracker, failures=failures)
        if as_json and not watch:
            _print_json(ov.model_dump(mode="json"))
            return
        if not watch:
            console.print(status_renderable(ov, sequences=sequences))
            return
        try:
            with Live(console=console, auto_refresh=False) as live:
                while True:
                    if as_json:
                        _print_json(ov.model_dump(mode="json"))
                    else:
                        live.update(
                            Group(_progress(ov), status_renderable(ov, sequences=sequences)),
                            refresh=True,
                        )
                    if ov.done:
                        break
                    time.sleep(interval)
                    ov = overview(tracker, failures=failures)
        except KeyboardInterrupt:
            pass


# -- requeue -----------------------------------------------------------------------------


@app.command("requeue")
def requeue_command(
    jobs: Annotated[
        list[str] | None,
        typer.Argument(help="Job ids (run/split/video) or video names; default: every failed job."),
    ] = None,
    redis_url: RedisOpt = None,
    farm_out: FarmOutOpt = None,
    run: RunOpt = None,
    sequence: Annotated[
        str | None, typer.Option("--sequence", help="Only failed jobs of this sequence.")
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
    with _ledger(redis_url, farm_out) as conn:
        if jobs:
            if sequence or split:
                raise _fail(ValueError("give job ids or --sequence/--split, not both"))
            ids = [actions.resolve_job(conn, j, run).id for j in jobs]
            run_name = run or "(by id)"
        else:
            run_name = pick_run(conn.ledger, run)
            ids = actions.failed_jobs(conn, run_name, sequence=sequence, split=split)
        if dry_run:
            recs = conn.ledger.jobs(ids)
            out = {r.id: r.state.value for r in recs}
            if as_json:
                _print_json({"would_queue": [i for i, s in out.items() if s == "failed"]})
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
        _print_json(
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


# -- exclude / include -------------------------------------------------------------------


def _change_membership(
    video: str,
    by: str | None,
    redis_url: str | None,
    farm_out: Path | None,
    run: str | None,
    change: Callable[[LedgerConnection, str, str], str],
) -> tuple[str, str, JobRecord]:
    """What exclude and include share: find the job, apply ``change(conn, job id, who)``
    under the operator's name, and read the job back for the who and when the ledger
    recorded. Returns the job id, what ``change`` returned and the job after."""
    with _ledger(redis_url, farm_out) as conn:
        rec = actions.resolve_job(conn, video, run)
        result = change(conn, rec.id, by or actions.default_operator())
        after = conn.ledger.job(rec.id)
    assert after is not None
    return rec.id, result, after


@app.command("exclude")
def exclude_command(
    video: JobArg,
    reason: Annotated[
        actions.ExcludeReason,
        typer.Option("--reason", help="Why the video is taken out.", case_sensitive=False),
    ],
    note: Annotated[str, typer.Option("--note", help="Free text for the record.")] = "",
    by: ByOpt = None,
    redis_url: RedisOpt = None,
    farm_out: FarmOutOpt = None,
    run: RunOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Take a video out of the run (who and when are recorded; export skips it)."""
    job_id, prev, after = _change_membership(
        video,
        by,
        redis_url,
        farm_out,
        run,
        lambda conn, job_id, who: actions.exclude(conn, job_id, reason, note=note, who=who),
    )
    if as_json:
        _print_json(
            {
                "job": job_id,
                "previous_state": prev,
                "state": after.state.value,
                "reason": after.exclude_reason,
                "note": after.exclude_note,
                "by": after.excluded_by,
                "at": after.excluded_at,
            }
        )
        return
    console.print(
        f"[magenta]excluded[/magenta] {job_id} (was {prev}): {after.exclude_reason}"
        + (f" - {after.exclude_note}" if after.exclude_note else "")
        + f", by {after.excluded_by} at {_when(after.excluded_at)}",
        highlight=False,
    )


@app.command("include")
def include_command(
    video: JobArg,
    by: ByOpt = None,
    redis_url: RedisOpt = None,
    farm_out: FarmOutOpt = None,
    run: RunOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Take an excluded video back into the run."""
    # A refusal (the job is not excluded) is a LedgerError, reported by _ledger.
    job_id, state, after = _change_membership(
        video,
        by,
        redis_url,
        farm_out,
        run,
        lambda conn, job_id, who: actions.include(conn, job_id, who=who),
    )
    included_at = after.raw.get("included_at")
    at = int(included_at) / 1000.0 if included_at else None
    if as_json:
        _print_json({"job": job_id, "state": state, "by": after.raw.get("included_by"), "at": at})
        return
    console.print(
        f"[green]included[/green] {job_id}: now {state}, by {after.raw.get('included_by')}"
        f" at {_when(at)}" + (" (message sent to the queue)" if state == "queued" else ""),
        highlight=False,
    )


@app.command("cancel")
def cancel_command(
    video: JobArg,
    by: ByOpt = None,
    redis_url: RedisOpt = None,
    farm_out: FarmOutOpt = None,
    run: RunOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Cancel a queued or running job: its Blender is killed, nothing of it is kept, and
    it ends as failed (cancelled); `farm requeue` brings it back."""
    job_id, prev, after = _change_membership(
        video,
        by,
        redis_url,
        farm_out,
        run,
        lambda conn, job_id, who: actions.cancel(conn, job_id, who=who),
    )
    who = after.raw.get("cancelled_by")
    if as_json:
        _print_json({"job": job_id, "previous_state": prev, "state": after.state.value, "by": who})
        return
    console.print(
        f"[red]cancelled[/red] {job_id} (was {prev}), by {who}"
        + ("; its worker stops it at its next heartbeat" if prev == "running" else ""),
        highlight=False,
    )


# -- pause / resume ------------------------------------------------------------------------


@app.command("pause")
def pause_command(
    by: ByOpt = None,
    redis_url: RedisOpt = None,
    farm_out: FarmOutOpt = None,
    run: RunOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Stop workers from starting the run's jobs; running jobs finish. `farm resume` undoes it."""
    with _ledger(redis_url, farm_out) as conn:
        name = pick_run(conn.ledger, run)
        who = by or actions.default_operator()
        actions.pause(conn, name, who=who)
    if as_json:
        _print_json({"run": name, "paused": True, "by": who})
        return
    console.print(
        f"[yellow]paused[/yellow] {name} (by {who}): no new job of it starts; running ones"
        " finish. `farm resume` to go on.",
        highlight=False,
    )


@app.command("resume")
def resume_command(
    by: ByOpt = None,
    redis_url: RedisOpt = None,
    farm_out: FarmOutOpt = None,
    run: RunOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Let workers start a paused run's jobs again (its queued jobs are published).

    A run that is not paused is left as it is, with exit status 3 (a conflict)."""
    with _ledger(redis_url, farm_out) as conn:
        name = pick_run(conn.ledger, run)
        who = by or actions.default_operator()
        published = actions.resume(conn, name, who=who)
    sent = published or 0
    if as_json:
        _print_json(
            {"run": name, "was_paused": published is not None, "published": sent, "by": who}
        )
    elif published is None:
        err_console.print(f"{name} is not paused: nothing to resume", highlight=False)
    else:
        console.print(f"[green]resumed[/green] {name} (by {who}): {sent} queued jobs published")
    if published is None:
        raise typer.Exit(ExitCode.CONFLICT)


PriorityArg = Annotated[
    RunPriority,
    typer.Argument(
        help="How soon the run's queued jobs start next to other runs': urgent first, then"
        " high, normal (the default of a run), low.",
        case_sensitive=False,
    ),
]


@app.command("priority")
def priority_command(
    level: PriorityArg,
    by: ByOpt = None,
    redis_url: RedisOpt = None,
    farm_out: FarmOutOpt = None,
    run: RunOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Give a run another priority: free workers take the jobs of the most urgent run first.

    The jobs already waiting move to the new priority at once; running jobs finish."""
    with _ledger(redis_url, farm_out) as conn:
        name = pick_run(conn.ledger, run)
        who = by or actions.default_operator()
        before, moved = actions.set_priority(conn, name, level, who=who)
    if as_json:
        _print_json(
            {"run": name, "priority": level.value, "previous": before.value, "moved": moved,
             "by": who}
        )  # fmt: skip
        return
    console.print(
        f"{name}: priority [bold]{level.value}[/bold] (was {before.value}, by {who});"
        f" {moved} waiting jobs moved",
        highlight=False,
    )


# -- logs --------------------------------------------------------------------------------


@app.command("logs")
def logs_command(
    job: JobArg,
    redis_url: RedisOpt = None,
    farm_out: FarmOutOpt = None,
    run: RunOpt = None,
    lines: Annotated[int, typer.Option("--lines", "-n", min=0, help="Log lines shown.")] = 40,
    attempt: Annotated[
        int | None, typer.Option("--attempt", min=1, help="Which attempt's log (default: last).")
    ] = None,
    as_json: JsonOpt = False,
) -> None:
    """The attempt history of one job and the tail of its Blender log."""
    with _ledger(redis_url, farm_out) as conn:
        rec = actions.resolve_job(conn, job, run)
        attempts = conn.ledger.attempts(rec.id)
        run_settings = conn.ledger.get_run(rec.run)
        if run_settings is None:
            raise _fail(LookupError(f"run {rec.run!r} of job {rec.id} is not in the ledger"))
        store_tails: dict[int, list[str]] | None = None
        if isinstance(run_settings.output_root, Path):
            logs = job_logs(run_settings.output_root, rec, attempts)
        else:  # an object store: the logs its workers uploaded
            store = OutputRoot.open(run_settings.output_root, conn.settings)
            logs, store_tails = store_logs(store, rec, attempts, lines)
    chosen = None
    if attempt is not None:
        chosen = next((lg for lg in logs if lg.attempt == attempt), None)
        if chosen is None:
            raise _fail(
                LookupError(f"job {rec.id} has no attempt {attempt} (it has {len(attempts)})")
            )
    else:
        chosen = next((lg for lg in reversed(logs) if lg.exists), None)
    if store_tails is not None:
        log_lines = store_tails.get(chosen.attempt, []) if chosen is not None else []
    else:
        log_lines = tail(chosen.path, lines) if chosen is not None and chosen.exists else []

    if as_json:
        _print_json(
            {
                "job": rec.id,
                "state": rec.state.value,
                "stop_reason": rec.stop_reason,
                "stop_frame": rec.stop_frame,
                "failure_class": rec.failure_class,
                "message": rec.message,
                "timings": rec.timings,
                "attempts": [a.__dict__ for a in attempts],
                "logs": [
                    {"attempt": lg.attempt, "path": str(lg.path), "exists": lg.exists}
                    for lg in logs
                ],
                "log_attempt": chosen.attempt if chosen else None,
                "log_tail": log_lines,
            }
        )
        return
    head = Text()
    head.append(rec.id, style="bold")
    head.append(f"  {rec.state.value}", style=STATE_STYLE[rec.state.value])
    if rec.stop_reason:
        head.append(
            f"  stop: {rec.stop_reason}"
            + (f" at frame {rec.stop_frame}" if rec.stop_frame is not None else "")
        )
    if rec.failure_class:
        head.append(f"  {rec.failure_class}: {_first_line(rec.message)}", style="red")
    console.print(head)
    t = Table(title="attempts", title_justify="left")
    for col in ("#", "worker", "started", "took", "outcome", "class", "message"):
        t.add_column(col, overflow="fold")
    for a in attempts:
        took = format_duration(a.ended_at - a.started_at) if a.ended_at else "running"
        t.add_row(
            str(a.n), a.worker, _when(a.started_at), took, a.outcome or "-",
            (a.failure_class or "") + (" (infra)" if a.infrastructure else ""),
            _first_line(a.message, 80),
        )  # fmt: skip
    console.print(t)
    if rec.timings:
        console.print(
            "timings: "
            + ", ".join(f"{k.removesuffix('_s')} {v:.1f} s" for k, v in rec.timings.items())
        )
    if chosen is None:
        console.print("no Blender log yet")
        return
    if not chosen.exists:
        console.print(f"the log of attempt {chosen.attempt} is not there: {chosen.path}")
        return
    title = f"attempt {chosen.attempt}: {chosen.path} (last {len(log_lines)} lines)"
    if console.is_terminal:
        console.rule(title)
    else:  # a rule is as wide as the console, which is very wide off a terminal
        console.print(f"--- {title} ---", markup=False, highlight=False, soft_wrap=True)
    for line in log_lines:
        console.print(line, markup=False, highlight=False)
