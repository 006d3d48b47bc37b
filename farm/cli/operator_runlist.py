"""``farm runs``: the ledger's runs, one row each; and ``farm runs archive RUN``, which
moves a finished (or paused) run out of the ledger's way, under the operator's name."""

from __future__ import annotations

from typing import Annotated

import typer
from rich.table import Table

from farm.cli.exit_codes import ExitCode
from farm.cli.operator_common import console, err_console, open_ledger, print_json, report, when
from farm.cli.options import ByOpt, FarmOutOpt, JsonOpt, RedisOpt
from farm.operator import actions
from farm.operator.runs import COUNTED, archive_run, run_rows

runs_app = typer.Typer(
    help="The ledger's runs: their table (no command), or archive one by name.",
    no_args_is_help=False,
)

RunNameArg = Annotated[str, typer.Argument(help="The run's name (as `farm runs` lists it).")]
YesOpt = Annotated[bool, typer.Option("--yes", "-y", help="Archive without asking.")]


@runs_app.callback(invoke_without_command=True)
def runs_command(
    ctx: typer.Context,
    redis_url: RedisOpt = None,
    farm_out: FarmOutOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Every run of the ledger: its jobs per state, priority, pause, when and by whom it
    was submitted."""
    if ctx.invoked_subcommand is not None:
        return
    with open_ledger(redis_url, farm_out) as conn:
        rows = run_rows(conn.ledger)
    if as_json:
        print_json({"runs": [r.as_json() for r in rows]})
        return
    if not rows:
        console.print("no runs in the ledger (submit one with `farm run` or `farm submit`)")
        return
    t = Table()
    t.add_column("run", overflow="fold")
    for s in COUNTED:
        t.add_column(s.value, justify="right")
    for col in ("priority", "paused", "created", "by"):
        t.add_column(col, overflow="fold")
    for r in rows:
        t.add_row(
            r.name,
            *(str(r.counts[s.value]) for s in COUNTED),
            r.priority,
            f"yes ({r.paused_by})" if r.paused and r.paused_by else "yes" if r.paused else "-",
            when(r.created_at),
            r.created_by or "-",
        )
    console.print(t)


@runs_app.command("archive")
def archive_command(
    run: RunNameArg,
    by: ByOpt = None,
    yes: YesOpt = False,
    redis_url: RedisOpt = None,
    farm_out: FarmOutOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Move a run out of the ledger's way (its videos stay).

    The run leaves `farm runs`, status and the dashboard; its keys are kept under the
    archive (ARCHITECTURE.md). Refused while a job of it runs, and while jobs wait in it
    unless it is paused."""
    with open_ledger(redis_url, farm_out) as conn:
        if run not in conn.ledger.runs():
            raise LookupError(f"no run {run!r} in the ledger")
        if not yes and not typer.confirm(f"archive run {run}?", err=True):
            err_console.print("nothing archived", highlight=False)
            raise typer.Exit(ExitCode.FAILED)
        who = by or actions.default_operator()
        archive = archive_run(conn.ledger, run, who=who)
    report(
        as_json,
        {
            "run": run,
            "archived": archive.n,
            "by": archive.by,
            "at": archive.at,
            "jobs": archive.jobs,
            "keys": archive.keys,
            "under": archive.under,
        },
        f"archived {run} (by {archive.by}): {archive.jobs} jobs, {archive.keys} keys moved"
        f" under {archive.under}; its videos are where they were",
    )
