"""What the operator commands share: their consoles, the way they reach the ledger and
report a refusal, and the shape of a command that changes one job or one run.

Every operator command opens the ledger (:func:`open_ledger`), does one thing and
prints the result, as JSON (``--json``) or one line for people (:func:`report`). An
error it reports is one line on stderr, and its exit status says what kind of error
(:func:`~farm.cli.exit_codes.exit_code_for`): a refusal of the ledger because of a
job's or run's state is ``ExitCode.CONFLICT``, bad input ``ExitCode.USAGE``.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import datetime
from pathlib import Path
from typing import Any, TypeVar

import typer
from rich.markup import escape

from farm.cli.console import stderr_console, stdout_console
from farm.cli.exit_codes import exit_code_for
from farm.cli.options import Target
from farm.errors import FarmError
from farm.operator import actions
from farm.operator.views import pick_run
from farm.scheduler.connection import LedgerConnection, connect
from farm.scheduler.ledger import JobRecord

T = TypeVar("T")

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


def fail(exc: BaseException) -> typer.Exit:
    """One line on stderr; the exit status says what kind of error (exit_code_for)."""
    err_console.print(f"[red]error:[/red] {escape(str(exc))}", highlight=False, soft_wrap=True)
    return typer.Exit(exit_code_for(exc))


@contextmanager
def open_ledger(redis_url: str | None, farm_out: Path | None) -> Iterator[LedgerConnection]:
    """The ledger named by ``--redis`` or ``--farm-out``; an error of the input or a
    refusal of the ledger while it is open ends the command (:func:`fail`)."""
    try:
        conn = connect(redis_url, farm_out)
    except FarmError as exc:
        raise fail(exc) from None
    try:
        yield conn
    except (FarmError, LookupError, ValueError) as exc:
        raise fail(exc) from None
    finally:
        conn.close()


def when(ts: float | None) -> str:
    if ts is None:
        return "-"
    return datetime.fromtimestamp(ts).strftime("%Y-%m-%d %H:%M:%S")


def print_json(obj: Any) -> None:
    sys.stdout.write(json.dumps(obj, indent=2, default=str) + "\n")
    sys.stdout.flush()


def first_line(text: str, width: int = 100) -> str:
    line = text.strip().splitlines()[0] if text.strip() else ""
    return line if len(line) <= width else line[: width - 1] + "…"


def report(as_json: bool, doc: dict[str, Any], line: str, *, highlight: bool = False) -> None:
    """The result of an action: ``doc`` as JSON for scripts, else ``line`` (Rich markup)."""
    if as_json:
        print_json(doc)
    else:
        console.print(line, highlight=highlight)


def change_job(
    video: str, target: Target, change: Callable[[LedgerConnection, str, str], str]
) -> tuple[str, str, JobRecord]:
    """What exclude, include and cancel share: find the job, apply ``change(conn, job id,
    who)`` under the operator's name, and read the job back for the who and when the
    ledger recorded. Returns the job id, what ``change`` returned and the job after."""
    with open_ledger(target.redis_url, target.farm_out) as conn:
        rec = actions.resolve_job(conn, video, target.run)
        result = change(conn, rec.id, target.by or actions.default_operator())
        after = conn.ledger.job(rec.id)
    assert after is not None
    return rec.id, result, after


def change_run(
    target: Target, change: Callable[[LedgerConnection, str, str], T]
) -> tuple[str, str, T]:
    """What pause, resume and priority share: pick the run, apply ``change(conn, run,
    who)`` under the operator's name. Returns the run, who and what ``change`` returned."""
    with open_ledger(target.redis_url, target.farm_out) as conn:
        name = pick_run(conn.ledger, target.run)
        who = target.by or actions.default_operator()
        result = change(conn, name, who)
    return name, who, result
