"""The actions: exclude, include, re-queue and cancel a job, pause, resume and set the
priority of a run, drain, resume and stop a worker: the only requests that change the
ledger.

Each is a JSON POST under ``/api/`` and the whole router sits behind
:func:`require_token` (the ``X-Farm-Token`` header, and a same-origin check; see
:mod:`farm.dashboard.auth`). The work itself is :mod:`farm.operator.actions`, the same
code as ``farm exclude`` / ``include`` / ``requeue``; its errors become HTTP statuses
in one place (:func:`_act`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any
from urllib.parse import urlsplit

from fastapi import APIRouter, Depends, HTTPException, Request
from pydantic import BaseModel, Field

from farm.dashboard import auth
from farm.dashboard.routes.api import job_json
from farm.dashboard.state import DashboardDep, dashboard_of
from farm.errors import FarmError
from farm.operator import actions
from farm.operator.workers import WorkerCommand, command_worker
from farm.scheduler.ledger import LedgerError
from farm.scheduler.priority import RunPriority


def require_token(request: Request) -> None:
    """Refuse (403) a request without the dashboard token or from another site."""
    # Defence in depth next to the token: a browser's cross-site POST says where it
    # comes from (Sec-Fetch-Site, Origin, or at least Referer), and that must be here.
    if not same_origin(request):
        raise HTTPException(403, "cross-origin request refused")
    if not auth.header_ok(request, dashboard_of(request).token):
        raise HTTPException(
            403, "this action needs the dashboard token (open the login link printed at start)"
        )


def same_origin(request: Request) -> bool:
    """False when the browser says the request comes from another site.

    ``Sec-Fetch-Site`` (every current browser) is believed first; without it the
    ``Origin``, and a POST without an ``Origin`` (older browsers, some form posts) is
    judged by its ``Referer``. A client that sends none of them (curl, a script) is not
    a browser tricked by a page, and the token decides."""
    fetch_site = request.headers.get("sec-fetch-site")
    if fetch_site is not None and fetch_site not in ("same-origin", "none"):
        return False
    host = request.headers.get("host")
    for header in ("origin", "referer"):
        value = request.headers.get(header)
        if value:
            return value != "null" and urlsplit(value).netloc == host
    return True


router = APIRouter(dependencies=[Depends(require_token)])


class ExcludeBody(BaseModel):
    job: str = Field(min_length=1, max_length=400)
    reason: actions.ExcludeReason
    note: str = Field("", max_length=2000)
    who: str = Field("", max_length=80)


class IncludeBody(BaseModel):
    job: str = Field(min_length=1, max_length=400)
    who: str = Field("", max_length=80)


class CancelBody(BaseModel):
    jobs: list[str] = Field(min_length=1, max_length=10_000)
    who: str = Field("", max_length=80)


class RunBody(BaseModel):
    run: str = Field(min_length=1, max_length=64)
    who: str = Field("", max_length=80)


class WorkerBody(BaseModel):
    worker: str = Field(min_length=1, max_length=200)
    who: str = Field("", max_length=80)


class PriorityBody(RunBody):
    priority: RunPriority


class RequeueBody(BaseModel):
    jobs: list[str] = Field(min_length=1, max_length=10_000)
    clear: bool = False
    who: str = Field("", max_length=80)


def _who(request: Request, given: str) -> str:
    """Who the ledger records for a dashboard action: the reviewer's name if they gave
    one (kept in their browser), else the dashboard and the client's address."""
    name = "".join(ch for ch in given.strip() if ch.isprintable())[:80]
    client = request.client.host if request.client else "?"
    return name or f"dashboard@{client}"


def _act(fn: Callable[[], Any]) -> Any:
    """``fn()``, with the operator's errors as HTTP statuses: 404 for a job that cannot
    be found, 409 for an action its state or the arguments refuse, 500 for any other
    of the farm's errors."""
    try:
        return fn()
    except LookupError as exc:
        raise HTTPException(404, str(exc)) from None
    except (LedgerError, ValueError) as exc:
        raise HTTPException(409, str(exc)) from None
    except FarmError as exc:
        raise HTTPException(500, str(exc)) from None


@router.post("/api/exclude")
def api_exclude(request: Request, dash: DashboardDep, body: ExcludeBody) -> Any:
    def go() -> Any:
        rec = actions.resolve_job(dash.conn, body.job)
        prev = actions.exclude(
            dash.conn, rec.id, body.reason, note=body.note, who=_who(request, body.who)
        )
        dash.touch(rec.run, [rec.id])
        after = dash.ledger.job(rec.id)
        assert after is not None
        return {"ok": True, "previous": prev, "job": job_json(after)}

    return _act(go)


@router.post("/api/include")
def api_include(request: Request, dash: DashboardDep, body: IncludeBody) -> Any:
    def go() -> Any:
        rec = actions.resolve_job(dash.conn, body.job)
        state = actions.include(dash.conn, rec.id, who=_who(request, body.who))
        after = dash.ledger.job(rec.id)
        assert after is not None
        return {"ok": True, "state": state, "job": job_json(after)}

    return _act(go)


@router.post("/api/requeue")
def api_requeue(dash: DashboardDep, body: RequeueBody, request: Request) -> Any:
    def go() -> Any:
        res = actions.requeue(
            dash.conn,
            list(dict.fromkeys(body.jobs)),
            clear=body.clear,
            who=_who(request, body.who),
        )
        return {
            "ok": bool(res.queued),
            "queued": res.queued,
            "skipped": res.skipped,
            "published": res.published,
        }

    return _act(go)


@router.post("/api/cancel")
def api_cancel(request: Request, dash: DashboardDep, body: CancelBody) -> Any:
    """Cancel queued or running jobs: each one's previous state, or why it was not."""

    def go() -> Any:
        who = _who(request, body.who)
        cancelled: dict[str, str] = {}
        skipped: dict[str, str] = {}
        for ref in dict.fromkeys(body.jobs):
            try:
                rec = actions.resolve_job(dash.conn, ref)
                cancelled[rec.id] = actions.cancel(dash.conn, rec.id, who=who)
                dash.touch(rec.run, [rec.id])
            except (LookupError, LedgerError) as exc:
                skipped[ref] = str(exc)
        if not cancelled:
            raise LedgerError("; ".join(skipped.values()) or "nothing to cancel")
        return {"ok": True, "cancelled": cancelled, "skipped": skipped}

    return _act(go)


@router.post("/api/pause")
def api_pause(request: Request, dash: DashboardDep, body: RunBody) -> Any:
    def go() -> Any:
        who = _who(request, body.who)
        actions.pause(dash.conn, body.run, who=who)
        return {"ok": True, "run": body.run, "paused": True, "by": who}

    return _act(go)


@router.post("/api/resume")
def api_resume(request: Request, dash: DashboardDep, body: RunBody) -> Any:
    def go() -> Any:
        who = _who(request, body.who)
        sent = actions.resume(dash.conn, body.run, who=who)
        if sent is None:
            raise LedgerError(f"run {body.run!r} is not paused")
        return {"ok": True, "run": body.run, "published": sent, "by": who}

    return _act(go)


@router.post("/api/priority")
def api_priority(request: Request, dash: DashboardDep, body: PriorityBody) -> Any:
    def go() -> Any:
        who = _who(request, body.who)
        before, moved = actions.set_priority(dash.conn, body.run, body.priority, who=who)
        return {
            "ok": True,
            "run": body.run,
            "priority": body.priority.value,
            "previous": before.value,
            "moved": moved,
            "by": who,
        }

    return _act(go)


@router.post("/api/workers/{command}")
def api_worker(
    request: Request, dash: DashboardDep, command: WorkerCommand, body: WorkerBody
) -> Any:
    """Drain, resume or stop a worker (``farm workers drain|resume|stop``)."""

    def go() -> Any:
        ctl = command_worker(dash.conn, body.worker, command, who=_who(request, body.who))
        return {"ok": True, "worker": ctl.worker, "command": ctl.command.value, "by": ctl.by,
                "at": ctl.at}  # fmt: skip

    return _act(go)
