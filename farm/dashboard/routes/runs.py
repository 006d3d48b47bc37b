"""The run pages: the list of runs, a run's overview and its job table with filters,
each with its live fragment (``/runs/<run>/partial/...``, polled by the page).

Both read the run's :class:`~farm.operator.tracker.RunTracker`, which keeps every job's
row in memory and re-reads only what changed, so a page over 100,000 jobs costs a
filter, not a full ledger read; only the shown page's extra fields are fetched.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from types import SimpleNamespace
from typing import Annotated, Any
from urllib.parse import quote

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.responses import HTMLResponse, RedirectResponse

from farm.dashboard.state import Dashboard, DashboardDep
from farm.dashboard.templating import STATE_ORDER, fragment, page
from farm.operator.tracker import filter_rows
from farm.operator.views import overview

PAGE_SIZE = 100

router = APIRouter()


@router.get("/", response_class=HTMLResponse)
def index(request: Request, dash: DashboardDep) -> Any:
    runs = dash.ledger.runs()
    if dash.default_run and dash.default_run in runs:
        return RedirectResponse(f"/runs/{quote(dash.default_run)}", status_code=303)
    if len(runs) == 1:
        return RedirectResponse(f"/runs/{quote(runs[0])}", status_code=303)
    summaries = [dash.ledger.summary(r) for r in runs]
    return page(request, "runs.html", {"summaries": summaries, "run": None})


@router.get("/runs/{run}", response_class=HTMLResponse)
def run_page(request: Request, dash: DashboardDep, run: str) -> Any:
    ov = overview(dash.tracker(run))
    return page(request, "overview.html", {"run": run, "ov": ov, "nav": "overview"})


@router.get("/runs/{run}/partial/overview", response_class=HTMLResponse)
def run_partial(request: Request, dash: DashboardDep, run: str) -> Any:
    ov = overview(dash.tracker(run))
    return fragment(request, "_overview_body.html", {"run": run, "ov": ov})


@dataclass
class JobsQuery:
    """The job table's filters and page, as the page's and its fragment's query."""

    state: str = ""
    sequence: str = ""
    subject: str = ""
    failure_class: str = ""
    q: str = ""
    page_no: int = 1


def _jobs_context(dash: Dashboard, run: str, query: JobsQuery) -> dict[str, Any]:
    """What the jobs page and its live fragment show: one page of the filtered jobs."""
    state, subject = query.state, query.subject
    if state and state not in STATE_ORDER:
        raise HTTPException(400, f"state must be one of {STATE_ORDER}, got {state!r}")
    try:
        subj = int(subject) if subject.strip() else None
    except ValueError:
        raise HTTPException(400, f"subject must be a number, got {subject!r}") from None
    rows = dash.tracker(run).refresh()
    matched = filter_rows(
        rows.values(),
        state=state or None,
        sequence=query.sequence or None,
        subject=subj,
        failure_class=query.failure_class or None,
        text=query.q or None,
    )
    pages = max(1, math.ceil(len(matched) / PAGE_SIZE))
    page_no = min(max(query.page_no, 1), pages)
    shown = matched[(page_no - 1) * PAGE_SIZE : page_no * PAGE_SIZE]
    extra = {
        r.id: SimpleNamespace(**f)
        for r, f in zip(
            shown,
            dash.ledger.field_rows([r.id for r in shown], ("owner", "attempts")),
            strict=True,
        )
    }
    params = {k: v for k, v in asdict(query).items() if k != "page_no"}
    return {
        "run": run,
        "nav": "jobs",
        "rows": shown,
        "extra": extra,
        "matched": len(matched),
        "page_no": page_no,
        "pages": pages,
        "params": params,
        "sequences": sorted({r.group for r in rows.values()}),
    }


JobsQueryDep = Annotated[JobsQuery, Depends()]


@router.get("/runs/{run}/jobs", response_class=HTMLResponse)
def jobs_page(request: Request, dash: DashboardDep, run: str, query: JobsQueryDep) -> Any:
    return page(request, "jobs.html", _jobs_context(dash, run, query))


@router.get("/runs/{run}/partial/jobs", response_class=HTMLResponse)
def jobs_partial(request: Request, dash: DashboardDep, run: str, query: JobsQueryDep) -> Any:
    return fragment(request, "_jobs_body.html", _jobs_context(dash, run, query))
