"""The workers page (and its live fragment): every registered worker, its health, the
age of its last heartbeat, the operator's last command to it and the drain, resume and
stop buttons (the POSTs: :mod:`farm.dashboard.routes.actions`).

Workers are not per run (one pool serves every run in the ledger); ``?run=`` only
keeps the navigation pointing back at the run the operator came from.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse

from farm.dashboard.state import DashboardDep
from farm.dashboard.templating import fragment, page
from farm.operator.workers import worker_statuses

router = APIRouter()

#: How many of the last commands to workers the page lists under the table.
HISTORY_SHOWN = 20


@router.get("/workers", response_class=HTMLResponse)
def workers_page(request: Request, dash: DashboardDep, run: str | None = None) -> Any:
    rows = worker_statuses(dash.ledger)
    history = dash.ledger.worker_control_history(HISTORY_SHOWN)
    ctx = {"workers": rows, "history": history, "run": run, "nav": "workers"}
    return page(request, "workers.html", ctx)


@router.get("/partial/workers", response_class=HTMLResponse)
def workers_partial(request: Request, dash: DashboardDep, run: str | None = None) -> Any:
    rows = worker_statuses(dash.ledger)
    history = dash.ledger.worker_control_history(HISTORY_SHOWN)
    return fragment(
        request, "_workers_body.html", {"workers": rows, "history": history, "run": run}
    )
