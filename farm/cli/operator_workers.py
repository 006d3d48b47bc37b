"""``farm workers``: the workers' table, and an operator's drain, resume and stop of one
worker by name, recorded under the operator's name (:mod:`farm.operator.workers`).

The commands go through the ledger (the worker's control key), so they reach a worker
wherever it runs; it acts at its next heartbeat (a few seconds).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated

import typer
from rich.console import Group
from rich.text import Text

from farm.cli.operator_common import console, open_ledger, print_json, report, when
from farm.cli.options import FarmOutOpt, JsonOpt, RedisOpt, Target, with_target
from farm.operator import actions
from farm.operator.views import format_duration
from farm.operator.workers import WorkerCommand, WorkerStatus, command_worker, worker_statuses
from farm.util.tables import Col, FitTable

workers_app = typer.Typer(
    help="The workers: their table (no command), or drain, resume or stop one by name.",
    no_args_is_help=False,
)

WorkerArg = Annotated[str, typer.Argument(help="The worker's name (as `farm workers` lists it).")]

#: How many of the last commands to workers the table shows under it.
HISTORY_SHOWN = 10

_STYLES = {
    "paused": "yellow",
    "draining": "yellow",
    "stopping": "yellow",
    "quarantined": "red",
    "silent": "red",
    "working": "green",
}


@workers_app.callback(invoke_without_command=True)
def workers_command(
    ctx: typer.Context,
    redis_url: RedisOpt = None,
    farm_out: FarmOutOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Every registered worker: state, current job, jobs done, frames per minute, uptime,
    versions, and the operator's last command to it; then the last commands given."""
    if ctx.invoked_subcommand is not None:
        return
    with open_ledger(redis_url, farm_out) as conn:
        rows = worker_statuses(conn.ledger)
        history = conn.ledger.worker_control_history(HISTORY_SHOWN)
    if as_json:
        print_json(
            {
                "workers": [r.model_dump(exclude={"fields"}) for r in rows],
                "history": [
                    {"worker": h.worker, "command": h.command.value, "by": h.by, "at": h.at}
                    for h in history
                ],
            }
        )
        return
    parts: list[FitTable | Text] = [_table(rows)]
    if history:
        lines = [f"{when(h.at)}  {h.command.value:<6}  {h.worker}  by {h.by}" for h in history]
        parts.append(Text("last commands to workers:\n" + "\n".join(lines)))
    console.print(Group(*parts))


def _table(rows: list[WorkerStatus]) -> FitTable:
    cols = [
        Col("worker", kind="name"),
        Col("host", kind="name"),
        Col("state", kind="text"),
        Col("current job", "job", kind="name"),
        Col("jobs done", "done"),
        Col("frames/min", "f/min"),
        Col("uptime", "up"),
        Col("versions", kind="text"),
        Col("asked", kind="text"),
    ]
    cells: list[list[str | Text]] = []
    for w in rows:
        state = w.state + (f": {w.state_reason}" if w.state_reason else "")
        cells.append(
            [
                w.name,
                w.host,
                Text(state, style=_STYLES.get(w.state, "")),
                w.current_job or "-",
                str(w.jobs_done),
                "-" if w.frames_per_min is None else f"{w.frames_per_min:.1f}",
                "-" if w.uptime_s is None else format_duration(w.uptime_s),
                ", ".join(f"{k} {v}" for k, v in w.versions.items()),
                _asked(w),
            ]
        )
    if not rows:
        cells.append(["(none registered)", *[""] * 8])
    return FitTable("workers", cols, cells)


def _asked(w: WorkerStatus) -> str:
    if not w.control:
        return "-"
    seen = "done" if w.control_done_at is not None else "not yet seen"
    return f"{w.control} by {w.control_by} at {when(w.control_at)} ({seen})"


_SAYS = {
    WorkerCommand.DRAIN: "finishes its current job and claims no more; `farm workers resume`"
    " to go on",
    WorkerCommand.RESUME: "claims jobs again (a quarantined worker once its device probe"
    " passes again)",
    WorkerCommand.STOP: "hands its current job back and exits",
}


def _command(command: WorkerCommand, name: str, target: Target) -> None:
    who = target.by or actions.default_operator()
    with open_ledger(target.redis_url, target.farm_out) as conn:
        ctl = command_worker(conn, name, command, who=who)
    report(
        target.as_json,
        {"worker": name, "command": command.value, "by": who, "at": ctl.at},
        f"[bold]{command.value}[/bold] {name} (by {who}): it {_SAYS[command]}.",
    )


def _worker_command(command: WorkerCommand, doc: str) -> Callable[..., None]:
    """The ``farm workers <command> NAME`` command that gives the worker ``command``."""

    @with_target(run=False)
    def give(name: WorkerArg, *, target: Target) -> None:
        _command(command, name, target)

    give.__doc__ = doc
    give.__name__ = f"{command.value}_command"
    return give


for _command_, _doc in (
    (
        WorkerCommand.DRAIN,
        """Let the worker finish its current job and claim no more.

    Messages it receives meanwhile go back to the queue for other workers.""",
    ),
    (
        WorkerCommand.RESUME,
        """Let a drained or quarantined worker claim jobs again.

    A quarantined worker re-runs its device probe first and claims only if it passes.""",
    ),
    (
        WorkerCommand.STOP,
        """Hand the worker's current job back, as SIGTERM does, and make it exit.

    Another worker takes the job at once.""",
    ),
):
    workers_app.command(_command_.value)(_worker_command(_command_, _doc))
