"""Rendering the dashboard's Jinja2 templates: one environment per app, one way to
render a page.

The environment carries the filters and globals every template relies on (the poll
interval comes from the app's :class:`~farm.dashboard.state.Dashboard`, so it is built
per app and kept on ``app.state.templates``). :func:`page` adds what ``base.html`` needs
on every page -- the run list and, only for a holder of the login cookie, the token the
page's own fetches send -- so no route can forget it.
"""

from __future__ import annotations

import hashlib
from datetime import datetime
from pathlib import Path
from typing import Any
from urllib.parse import quote, urlencode

from fastapi import Request
from fastapi.responses import HTMLResponse, Response
from fastapi.templating import Jinja2Templates

from farm.contract import FailureClass
from farm.dashboard import auth
from farm.dashboard.state import Dashboard, dashboard_of
from farm.operator import actions
from farm.operator.views import format_duration
from farm.scheduler.ledger import JobState

HERE = Path(__file__).resolve().parent
STATE_ORDER = [s.value for s in JobState]


def _when(ts: float | None) -> str:
    return datetime.fromtimestamp(ts).strftime("%Y-%m-%d %H:%M:%S") if ts else "-"


def _pct(part: float, whole: float) -> float:
    return round(100.0 * part / whole, 2) if whole else 0.0


def _qs(params: dict[str, Any], **changes: Any) -> str:
    merged = {**params, **changes}
    return urlencode({k: v for k, v in merged.items() if v not in (None, "")})


def make_templates(dash: Dashboard) -> Jinja2Templates:
    """The templates of ``farm/dashboard/templates`` with the dashboard's filters."""
    templates = Jinja2Templates(directory=str(HERE / "templates"))
    env = templates.env
    env.filters["when"] = _when
    env.filters["duration"] = format_duration
    env.filters["pct"] = _pct
    env.filters["urlpath"] = lambda s: quote(str(s))
    env.globals.update(
        STATES=STATE_ORDER,
        FAILURE_CLASSES=[c.value for c in FailureClass],
        EXCLUDE_REASONS=[r.value for r in actions.ExcludeReason],
        PRIORITIES=[p.value for p in actions.RunPriority],
        qs=_qs,
        poll_ms=int(dash.poll_s * 1000),
    )
    return templates


def templates_of(request: Request) -> Jinja2Templates:
    """The templates of the app serving ``request`` (set by ``create_app``)."""
    return request.app.state.templates


def page(request: Request, name: str, ctx: dict[str, Any], status: int = 200) -> HTMLResponse:
    """Template ``name`` rendered with ``ctx`` and what every page shows."""
    dash = dashboard_of(request)
    authed = auth.cookie_ok(request, dash.token)
    base = {
        "token": dash.token if authed else None,
        "runs": dash.ledger.runs(),
    }
    return templates_of(request).TemplateResponse(
        request, name, {**base, **ctx}, status_code=status
    )


def fragment(request: Request, name: str, ctx: dict[str, Any]) -> Response:
    """A live region's fragment: ``name`` rendered as :func:`page` would, with an ETag of
    its bytes; ``304 Not Modified`` when the poller already has exactly this.

    Every live page (overview, jobs, review, workers, a job) polls its fragment the same
    way (``data-poll`` in ``dashboard.js``); the ETag keeps an unchanged page from being
    re-sent and re-drawn every few seconds, which would reset pictures and scrolling.
    """
    resp = page(request, name, ctx)
    body = bytes(resp.body)
    etag = '"' + hashlib.blake2b(body, digest_size=12).hexdigest() + '"'
    headers = {"ETag": etag, "Cache-Control": "no-cache"}
    if request.headers.get("if-none-match") == etag:
        return Response(status_code=304, headers=headers)
    return HTMLResponse(body, headers=headers)


def error_page(request: Request, status: int, detail: Any) -> HTMLResponse:
    """``error.html``, without touching the ledger (it may be why we are here)."""
    # A logged-in reviewer keeps the page's token (no "read-only" badge): it is the
    # dashboard's own, not the ledger's.
    dash = getattr(request.app.state, "dashboard", None)
    token = dash.token if dash is not None and auth.cookie_ok(request, dash.token) else None
    return templates_of(request).TemplateResponse(
        request,
        "error.html",
        {"status": status, "detail": detail, "token": token, "runs": []},
        status_code=status,
    )
