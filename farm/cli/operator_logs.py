"""``farm logs``: one job's attempt history and the tail of its Blender log, read
where its run's workers left it (the output root's folder, or the object store they
uploaded it to); ``--follow`` follows the running attempt's log as it grows, and
``--worker NAME`` shows a worker's own log."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table
from rich.text import Text

from farm.cli.operator_common import (
    STATE_STYLE,
    console,
    fail,
    first_line,
    open_ledger,
    print_json,
    when,
)
from farm.cli.options import FarmOutOpt, JsonOpt, RedisOpt, RunOpt
from farm.errors import SettingsError
from farm.operator import actions
from farm.operator.logs import follow, job_logs, store_logs, tail, worker_log_path
from farm.operator.views import format_duration
from farm.scheduler.connection import LedgerConnection
from farm.scheduler.ledger import JobState, LedgerError
from farm.storage.roots import open_root

#: How often ``--follow`` looks for new lines (seconds).
FOLLOW_POLL_S = 0.5


def _print_lines(lines: Iterator[str] | list[str]) -> None:
    for line in lines:
        console.print(line, markup=False, highlight=False)
        console.file.flush()


def _follow_job(conn: LedgerConnection, job: str, run: str | None, lines: int) -> None:
    """Follow the log of the job's newest attempt until that attempt ends."""
    led = conn.ledger
    rec = actions.resolve_job(conn, job, run)
    run_settings = led.get_run(rec.run)
    if run_settings is None:
        raise LookupError(f"run {rec.run!r} of job {rec.id} is not in the ledger")
    if not isinstance(run_settings.output_root, Path):
        raise SettingsError(
            f"run {rec.run!r} writes to an object store: a running attempt's log is on its"
            " worker's disk until the attempt ends (`farm logs` shows it then)"
        )
    attempts = led.attempts(rec.id)
    if not attempts:
        raise LedgerError(f"job {rec.id} is {rec.state.value} and has not started: no log yet")
    log = job_logs(run_settings.output_root, rec, attempts)[-1]

    def going_on() -> bool:
        now = led.job(rec.id)
        return now is not None and now.state is JobState.RUNNING and now.attempts == log.attempt

    running = going_on()
    console.print(
        f"--- attempt {log.attempt} of {rec.id}: {log.path}"
        + (" (following; Ctrl-C stops) ---" if running else " (it has ended) ---"),
        markup=False,
        highlight=False,
        soft_wrap=True,
    )
    _print_lines(follow(log.path, going_on, lines=lines, poll_s=FOLLOW_POLL_S))
    if running:
        after = led.job(rec.id)
        state = after.state.value if after is not None else "gone from the ledger"
        console.print(f"--- attempt {log.attempt} ended: {state} ---", highlight=False)


def _worker_log(
    conn: LedgerConnection, name: str, farm_out: Path | None, lines: int, follow_it: bool
) -> None:
    """A worker's own log: its tail, or followed while the worker is registered."""
    info = next((w for w in conn.ledger.workers() if w.name == name), None)
    path = worker_log_path(name, info.fields.get("log") if info else None, farm_out)
    if path is None:
        known = "registered" if info is not None else "not registered"
        raise LookupError(
            f"no log of worker {name!r} here ({known}): a local run's are under"
            " OUT/.farm/logs/workers/ (give --farm-out OUT); a cluster worker logs to its"
            " stdout (docker compose logs, kubectl logs, the Slurm job's output file)"
        )
    console.print(f"--- worker {name}: {path} ---", markup=False, highlight=False)
    if not follow_it:
        _print_lines(tail(path, lines))
        return

    def going_on() -> bool:
        w = next((w for w in conn.ledger.workers() if w.name == name), None)
        return w is not None and not w.fields.get("stopped_at")

    _print_lines(follow(path, going_on, lines=lines, poll_s=FOLLOW_POLL_S))


def logs_command(
    job: Annotated[
        str | None,
        typer.Argument(help="Job id (run/split/video) or video name (not with --worker)."),
    ] = None,
    redis_url: RedisOpt = None,
    farm_out: FarmOutOpt = None,
    run: RunOpt = None,
    lines: Annotated[int, typer.Option("--lines", "-n", min=0, help="Log lines shown.")] = 40,
    attempt: Annotated[
        int | None, typer.Option("--attempt", min=1, help="Which attempt's log (default: last).")
    ] = None,
    follow_log: Annotated[
        bool,
        typer.Option(
            "--follow",
            "-f",
            help="Follow the log of the job's current attempt as it grows, until the attempt"
            " ends (or Ctrl-C); with --worker, the worker's log.",
        ),
    ] = False,
    worker: Annotated[
        str | None,
        typer.Option("--worker", help="A worker's own log instead of a job's (its name)."),
    ] = None,
    as_json: JsonOpt = False,
) -> None:
    """The attempt history of one job and the tail of its Blender log; or follow the
    log as the job runs (--follow), or a worker's own log (--worker NAME)."""
    if (job is None) == (worker is None):
        raise fail(SettingsError("give a job (id or video name) or --worker NAME, not both"))
    if as_json and (follow_log or worker):
        raise fail(SettingsError("--json prints a job's logs; not with --follow or --worker"))
    if follow_log or worker:
        try:
            with open_ledger(redis_url, farm_out) as conn:
                if worker is not None:
                    _worker_log(conn, worker, farm_out, lines, follow_log)
                else:
                    assert job is not None
                    _follow_job(conn, job, run, lines)
        except KeyboardInterrupt:  # the way a follow ends, as tail -f's
            console.print()
        return
    assert job is not None
    with open_ledger(redis_url, farm_out) as conn:
        rec = actions.resolve_job(conn, job, run)
        attempts = conn.ledger.attempts(rec.id)
        run_settings = conn.ledger.get_run(rec.run)
        if run_settings is None:
            raise fail(LookupError(f"run {rec.run!r} of job {rec.id} is not in the ledger"))
        store_tails: dict[int, list[str]] | None = None
        if isinstance(run_settings.output_root, Path):
            logs = job_logs(run_settings.output_root, rec, attempts)
        else:  # an object store: the logs its workers uploaded
            store = open_root(run_settings.output_root, conn.settings)
            logs, store_tails = store_logs(store, rec, attempts, lines)
    chosen = None
    if attempt is not None:
        chosen = next((lg for lg in logs if lg.attempt == attempt), None)
        if chosen is None:
            raise fail(
                LookupError(f"job {rec.id} has no attempt {attempt} (it has {len(attempts)})")
            )
    else:
        chosen = next((lg for lg in reversed(logs) if lg.exists), None)
    if store_tails is not None:
        log_lines = store_tails.get(chosen.attempt, []) if chosen is not None else []
    else:
        log_lines = tail(chosen.path, lines) if chosen is not None and chosen.exists else []

    if as_json:
        print_json(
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
        head.append(f"  {rec.failure_class}: {first_line(rec.message)}", style="red")
    console.print(head)
    t = Table(title="attempts", title_justify="left")
    for col in ("#", "worker", "started", "took", "outcome", "class", "message"):
        t.add_column(col, overflow="fold")
    for a in attempts:
        took = format_duration(a.ended_at - a.started_at) if a.ended_at else "running"
        t.add_row(
            str(a.n), a.worker, when(a.started_at), took, a.outcome or "-",
            (a.failure_class or "") + (" (infra)" if a.infrastructure else ""),
            first_line(a.message, 80),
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
