"""``farm logs``: one job's attempt history and the tail of its Blender log, read
where its run's workers left it (the output root's folder, or the object store they
uploaded it to)."""

from __future__ import annotations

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
from farm.cli.options import FarmOutOpt, JobArg, JsonOpt, RedisOpt, RunOpt
from farm.operator import actions
from farm.operator.logs import job_logs, store_logs, tail
from farm.operator.views import format_duration
from farm.storage.roots import open_root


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
