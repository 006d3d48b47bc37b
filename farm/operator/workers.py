"""The operator's control of workers: drain, resume and stop one by name, and the
workers' table with who asked what. ``farm workers`` and the dashboard's workers page
both use these, so they behave alike.

A command is a record in the worker's control key (the ledger:
:mod:`farm.scheduler.ledger.worker_control`), so it reaches a worker wherever it runs
(Slurm, Kubernetes, compose); the worker acts at its next heartbeat.
"""

from __future__ import annotations

from farm.operator.views import WorkerRow, worker_rows
from farm.scheduler.connection import LedgerConnection
from farm.scheduler.ledger import Ledger, WorkerCommand, WorkerControl


class WorkerStatus(WorkerRow):
    """A worker's row with the operator's last command to it and the worker's answer."""

    #: The last command (drain, resume, stop), who gave it and when; "" if none.
    control: str = ""
    control_by: str = ""
    control_at: float | None = None
    #: When the worker acted on that command (its registry entry); None: not yet.
    control_done_at: float | None = None


def worker_statuses(ledger: Ledger) -> list[WorkerStatus]:
    """Every registered worker (:func:`~farm.operator.views.worker_rows`), with its
    control record."""
    rows = worker_rows(ledger)
    controls = ledger.worker_controls([r.name for r in rows])
    return [_status(row, ctl) for row, ctl in zip(rows, controls, strict=True)]


def _status(row: WorkerRow, ctl: WorkerControl | None) -> WorkerStatus:
    out = WorkerStatus(**row.model_dump())
    if ctl is None:
        return out
    out.control, out.control_by, out.control_at = ctl.command.value, ctl.by, ctl.at
    done, seen = row.fields.get("control_done_at", ""), row.fields.get("control_at", "")
    if done.isdigit() and seen == str(ctl.at_ms):
        out.control_done_at = int(done) / 1000.0
    return out


def resolve_worker(ledger: Ledger, name: str) -> str:
    """``name`` if it is a registered worker; LookupError naming the known ones."""
    known = sorted(w.name for w in ledger.workers())
    if name not in known:
        raise LookupError(
            f"no worker {name!r} in the registry; known workers: {', '.join(known) or '(none)'}"
        )
    return name


def command_worker(
    conn: LedgerConnection, name: str, command: WorkerCommand | str, *, who: str
) -> WorkerControl:
    """Give worker ``name`` a command (drain, resume, stop) under ``who``'s name."""
    resolve_worker(conn.ledger, name)
    return conn.ledger.set_worker_control(name, WorkerCommand(command), who=who)


__all__ = ["WorkerCommand", "WorkerStatus", "command_worker", "resolve_worker", "worker_statuses"]
