"""``farm pause``, ``resume`` and ``priority``: what operators set on a whole run while
it goes on, under their name (:func:`farm.cli.operator_common.change_run`)."""

from __future__ import annotations

from typing import Annotated

import typer

from farm.cli.exit_codes import ExitCode
from farm.cli.operator_common import change_run, err_console, report
from farm.cli.options import Target, with_target
from farm.operator import actions
from farm.scheduler.priority import RunPriority


@with_target()
def pause_command(*, target: Target) -> None:
    """Stop workers from starting the run's jobs; running jobs finish. `farm resume` undoes it."""
    name, who, _ = change_run(target, lambda conn, name, who: actions.pause(conn, name, who=who))
    report(
        target.as_json,
        {"run": name, "paused": True, "by": who},
        f"[yellow]paused[/yellow] {name} (by {who}): no new job of it starts; running ones"
        " finish. `farm resume` to go on.",
    )


@with_target()
def resume_command(*, target: Target) -> None:
    """Let workers start a paused run's jobs again (its queued jobs are published).

    A run that is not paused is left as it is, with exit status 3 (a conflict)."""
    name, who, published = change_run(
        target, lambda conn, name, who: actions.resume(conn, name, who=who)
    )
    sent = published or 0
    if published is None and not target.as_json:
        err_console.print(f"{name} is not paused: nothing to resume", highlight=False)
    else:
        report(
            target.as_json,
            {"run": name, "was_paused": published is not None, "published": sent, "by": who},
            f"[green]resumed[/green] {name} (by {who}): {sent} queued jobs published",
            highlight=True,
        )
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


@with_target()
def priority_command(level: PriorityArg, *, target: Target) -> None:
    """Give a run another priority: free workers take the jobs of the most urgent run first.

    The jobs already waiting move to the new priority at once; running jobs finish."""
    name, who, (before, moved) = change_run(
        target,
        lambda conn, name, who: actions.set_priority(conn, name, level, who=who),
    )
    report(
        target.as_json,
        {
            "run": name,
            "priority": level.value,
            "previous": before.value,
            "moved": moved,
            "by": who,
        },
        f"{name}: priority [bold]{level.value}[/bold] (was {before.value}, by {who});"
        f" {moved} waiting jobs moved",
    )
