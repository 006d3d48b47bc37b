"""The dashboard's web application (FastAPI, Jinja2 templates rendered on the server).

Pages: run overview (``/runs/<run>``), job table with filters (``/runs/<run>/jobs``),
job detail (``/job/<job id>``), workers (``/workers``) and review
(``/runs/<run>/review``). Live numbers come from short polling of the same templates'
fragments (``/runs/<run>/partial/overview``, ``/job-partial/<id>``): no client-side
rendering to keep in step with the server's. Actions are JSON POSTs under ``/api/``
guarded by the token (:mod:`farm.dashboard.auth`); files come only from the run's
output root (:mod:`farm.dashboard.files`); from an object-store root (``s3://``) only
the files of complete videos (those their manifest lists) and published logs.

Everything reads and writes through :mod:`farm.operator`, the same code as the
``farm`` commands, so the page and the command line cannot disagree.
"""

from __future__ import annotations

import contextlib
import math
import mimetypes
import threading
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from types import SimpleNamespace
from typing import Any
from urllib.parse import quote, urlencode, urlsplit

import redis
from fastapi import Depends, FastAPI, HTTPException, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import (
    FileResponse,
    HTMLResponse,
    JSONResponse,
    RedirectResponse,
    Response,
)
from fastapi.staticfiles import StaticFiles
from fastapi.templating import Jinja2Templates
from pydantic import BaseModel, Field

from farm.contract import FailureClass
from farm.dashboard import auth
from farm.dashboard.files import Forbidden, check_served, relative_url_path, resolve_inside
from farm.errors import FarmError
from farm.operator import actions
from farm.operator.logs import job_logs, latest_render, store_logs, tail
from farm.operator.views import (
    JobRow,
    RunTracker,
    filter_rows,
    format_duration,
    overview,
    worker_rows,
)
from farm.render.compositing import PREVIEW_NAME
from farm.scheduler.connection import LedgerConnection
from farm.scheduler.ledger import JobRecord, JobState, LedgerError
from farm.scheduler.plan import RunSettings
from farm.storage.roots import OutputRoot, StorageError, VideoKey

HERE = Path(__file__).resolve().parent
PAGE_SIZE = 100
REVIEW_PAGE_SIZE = 48
#: The review page's views: which jobs each one lists.
REVIEW_VIEWS: dict[str, tuple[JobState, ...]] = {
    "review": (JobState.SUCCEEDED,),
    "excluded": (JobState.EXCLUDED,),
    "failed": (JobState.FAILED,),
    "running": (JobState.RUNNING,),
    "all": tuple(JobState),
}
STATE_ORDER = [s.value for s in JobState]


@dataclass
class Dashboard:
    """What the routes share: the ledger, the token, the output root and caches."""

    conn: LedgerConnection
    token: str
    output_root: Path | None = None  # overrides the run's (a different mount)
    _stores: dict[str, OutputRoot] = field(default_factory=dict)
    _complete: set[tuple[str, str]] = field(default_factory=set)  # (run, video rel)
    default_run: str | None = None
    poll_s: float = 3.0
    _trackers: dict[str, RunTracker] = field(default_factory=dict)
    _runs: dict[str, RunSettings] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def ledger(self):  # noqa: ANN201 - a Ledger
        return self.conn.ledger

    def run_settings(self, run: str) -> RunSettings:
        with self._lock:
            if run not in self._runs:
                rs = self.ledger.get_run(run)
                if rs is None:
                    raise HTTPException(404, f"no run {run!r} in the ledger")
                self._runs[run] = rs
            return self._runs[run]

    def tracker(self, run: str) -> RunTracker:
        self.run_settings(run)
        with self._lock:
            if run not in self._trackers:
                self._trackers[run] = RunTracker(self.ledger, run)
            return self._trackers[run]

    def reconnect(self) -> bool:
        """After the ledger's server went away: find it again (see
        :meth:`LedgerConnection.reconnect`) and drop what was read through the old one."""
        with self._lock:
            ok = self.conn.reconnect()
            if ok:
                self._trackers.clear()
                self._runs.clear()
            return ok

    def warm(self) -> None:
        """Read every run's jobs once, so the first page is quick (a background thread
        at start: at 100,000 jobs the first full read takes seconds)."""
        for run in self.ledger.runs():
            with contextlib.suppress(Exception):
                self.tracker(run).refresh()

    def touch(self, run: str, ids: list[str]) -> None:
        with self._lock:
            tracker = self._trackers.get(run)
        if tracker is not None:
            tracker.touch(ids)

    def root(self, run: str) -> Path:
        return self.output_root or self.run_settings(run).output_root

    def file_url(self, run: str, path: Path | None) -> str | None:
        """URL of a file inside the run's output root (None if it is not there)."""
        if path is None or not Path(path).is_file():
            return None
        rel = relative_url_path(self.root(run), path)
        return f"/files/{quote(run)}/{quote(rel)}" if rel else None

    def video_dir(self, rec: JobRecord | JobRow) -> Path:
        """The video's folder under the root the dashboard serves (the ledger's path
        when it is inside that root; else the standard layout under it)."""
        root = self.root(rec.run if isinstance(rec, JobRecord) else rec.id.split("/", 1)[0])
        if isinstance(rec, JobRecord) and relative_url_path(root, Path(rec.output)):
            return Path(rec.output)
        return root / rec.split / rec.sequence / rec.video

    def object_store(self, run: str) -> OutputRoot | None:
        """The run's output root when it is an object store (None: a path)."""
        location = self.output_root or self.run_settings(run).output_root
        if isinstance(location, Path):
            return None
        with self._lock:
            if run not in self._stores:
                self._stores[run] = OutputRoot.open(location, self.conn.settings)
            return self._stores[run]

    def _object_thumbnail(self, store: OutputRoot, rec: JobRecord) -> tuple[str | None, str]:
        """The contact sheet of a complete video (its manifest is there); a running
        job's frames are on its worker's own disk, out of reach."""
        key = VideoKey(rec.split, rec.sequence, rec.video)
        if (rec.run, key.rel) not in self._complete:
            try:
                if not store.occupied(key):
                    return None, "preview"
            except StorageError:
                return None, "preview"
            self._complete.add((rec.run, key.rel))  # a manifest is never taken back
        return f"/files/{quote(rec.run)}/{quote(f'{key.rel}/{PREVIEW_NAME}')}", "preview"

    def thumbnail(self, rec: JobRecord) -> tuple[str | None, str]:
        """(URL, kind) of the picture that shows a job: its contact sheet once
        promoted, the newest rendered frame while it runs."""
        store = self.object_store(rec.run)
        if store is not None:
            return self._object_thumbnail(store, rec)
        if rec.state is JobState.RUNNING:
            return self.file_url(rec.run, latest_render(self.root(rec.run), rec)), "live"
        return self.file_url(rec.run, self.video_dir(rec) / PREVIEW_NAME), "preview"


# -- request bodies ------------------------------------------------------------------------


class ExcludeBody(BaseModel):
    job: str = Field(min_length=1, max_length=400)
    reason: actions.ExcludeReason
    note: str = Field("", max_length=2000)
    who: str = Field("", max_length=80)


class IncludeBody(BaseModel):
    job: str = Field(min_length=1, max_length=400)
    who: str = Field("", max_length=80)


class RequeueBody(BaseModel):
    jobs: list[str] = Field(min_length=1, max_length=10_000)
    clear: bool = False


# -- template helpers ----------------------------------------------------------------------


def _when(ts: float | None) -> str:
    return datetime.fromtimestamp(ts).strftime("%Y-%m-%d %H:%M:%S") if ts else "-"


def _pct(part: float, whole: float) -> float:
    return round(100.0 * part / whole, 2) if whole else 0.0


def _qs(params: dict[str, Any], **changes: Any) -> str:
    merged = {**params, **changes}
    return urlencode({k: v for k, v in merged.items() if v not in (None, "")})


def _who(request: Request, given: str) -> str:
    """Who the ledger records for a dashboard action: the reviewer's name if they gave
    one (kept in their browser), else the dashboard and the client's address."""
    name = "".join(ch for ch in given.strip() if ch.isprintable())[:80]
    client = request.client.host if request.client else "?"
    return name or f"dashboard@{client}"


def create_app(dash: Dashboard) -> FastAPI:
    """The ASGI app for one ledger (``farm dashboard`` serves it with uvicorn)."""
    app = FastAPI(title="blanketgen-farm dashboard", docs_url=None, redoc_url=None)
    app.state.dashboard = dash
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
        qs=_qs,
        poll_ms=int(dash.poll_s * 1000),
    )
    app.mount("/static", StaticFiles(directory=str(HERE / "static")), name="static")

    def page(request: Request, name: str, ctx: dict[str, Any], status: int = 200) -> HTMLResponse:
        authed = auth.cookie_ok(request, dash.token)
        base = {
            "token": dash.token if authed else None,
            "runs": dash.ledger.runs(),
        }
        return templates.TemplateResponse(request, name, {**base, **ctx}, status_code=status)

    def require_token(request: Request) -> None:
        # Defence in depth next to the token: a browser's cross-site POST says where it
        # comes from, and that must be this dashboard.
        origin = request.headers.get("origin")
        if origin and urlsplit(origin).netloc != request.headers.get("host"):
            raise HTTPException(403, "cross-origin request refused")
        if not auth.header_ok(request, dash.token):
            raise HTTPException(
                403, "this action needs the dashboard token (open the login link printed at start)"
            )

    @app.exception_handler(HTTPException)
    async def _http_error(request: Request, exc: HTTPException) -> Any:
        if request.url.path.startswith(("/api/", "/files/")):
            return JSONResponse({"error": exc.detail}, status_code=exc.status_code)
        return templates.TemplateResponse(
            request,
            "error.html",
            {"status": exc.status_code, "detail": exc.detail, "token": None, "runs": []},
            status_code=exc.status_code,
        )

    async def _ledger_gone(request: Request, exc: Exception) -> Any:
        # A local run's Redis stops when the run ends: serve its data ourselves from now
        # on, and have the browser repeat a GET; an action is answered 503 to retry.
        try:
            ok = await run_in_threadpool(dash.reconnect)
        except FarmError as e:
            ok, exc = False, e
        detail = (
            "the ledger's Redis went away and was found again: try again"
            if ok
            else f"the ledger's Redis does not answer: {exc}"
        )
        if ok and request.method == "GET" and not request.url.path.startswith("/api/"):
            return RedirectResponse(str(request.url), status_code=307)
        if request.url.path.startswith(("/api/", "/files/")) or "partial" in request.url.path:
            return JSONResponse({"error": detail}, status_code=503)
        return templates.TemplateResponse(
            request,
            "error.html",
            {"status": 503, "detail": detail, "token": None, "runs": []},
            status_code=503,
        )

    app.add_exception_handler(redis.ConnectionError, _ledger_gone)
    app.add_exception_handler(redis.TimeoutError, _ledger_gone)

    # -- login -------------------------------------------------------------------------

    @app.get("/login")
    def login(request: Request, token: str = "") -> Any:
        if not auth.matches(token, dash.token):
            raise HTTPException(403, "wrong or missing token")
        resp = RedirectResponse("/", status_code=303)
        resp.set_cookie(
            auth.COOKIE, dash.token, httponly=True, samesite="strict", path="/", max_age=30 * 86400
        )
        return resp

    @app.get("/logout")
    def logout() -> Any:
        resp = RedirectResponse("/", status_code=303)
        resp.delete_cookie(auth.COOKIE, path="/")
        return resp

    # -- pages -------------------------------------------------------------------------

    @app.get("/", response_class=HTMLResponse)
    def index(request: Request) -> Any:
        runs = dash.ledger.runs()
        if dash.default_run and dash.default_run in runs:
            return RedirectResponse(f"/runs/{quote(dash.default_run)}", status_code=303)
        if len(runs) == 1:
            return RedirectResponse(f"/runs/{quote(runs[0])}", status_code=303)
        summaries = [dash.ledger.summary(r) for r in runs]
        return page(request, "runs.html", {"summaries": summaries, "run": None})

    @app.get("/runs/{run}", response_class=HTMLResponse)
    def run_page(request: Request, run: str) -> Any:
        ov = overview(dash.tracker(run))
        return page(request, "overview.html", {"run": run, "ov": ov, "nav": "overview"})

    @app.get("/runs/{run}/partial/overview", response_class=HTMLResponse)
    def run_partial(request: Request, run: str) -> Any:
        ov = overview(dash.tracker(run))
        return page(request, "_overview_body.html", {"run": run, "ov": ov})

    @app.get("/runs/{run}/jobs", response_class=HTMLResponse)
    def jobs_page(
        request: Request,
        run: str,
        state: str = "",
        sequence: str = "",
        subject: str = "",
        failure_class: str = "",
        q: str = "",
        page_no: int = 1,
    ) -> Any:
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
            sequence=sequence or None,
            subject=subj,
            failure_class=failure_class or None,
            text=q or None,
        )
        pages = max(1, math.ceil(len(matched) / PAGE_SIZE))
        page_no = min(max(page_no, 1), pages)
        shown = matched[(page_no - 1) * PAGE_SIZE : page_no * PAGE_SIZE]
        extra = {
            r.id: SimpleNamespace(**f)
            for r, f in zip(
                shown,
                dash.ledger.field_rows([r.id for r in shown], ("owner", "attempts")),
                strict=True,
            )
        }
        params = {
            "state": state,
            "sequence": sequence,
            "subject": subject,
            "failure_class": failure_class,
            "q": q,
        }
        sequences = sorted({r.group for r in rows.values()})
        return page(
            request,
            "jobs.html",
            {
                "run": run,
                "nav": "jobs",
                "rows": shown,
                "extra": extra,
                "matched": len(matched),
                "page_no": page_no,
                "pages": pages,
                "params": params,
                "sequences": sequences,
            },
        )

    def _job_context(
        job_id: str, attempt: int | None, lines: int, *, history: bool = False
    ) -> dict[str, Any]:
        rec = dash.ledger.job(job_id)
        if rec is None:
            raise HTTPException(404, f"no job {job_id!r}")
        attempts = dash.ledger.attempts(job_id)
        store = dash.object_store(rec.run)
        published: dict[int, list[str]] = {}
        if store is not None:
            logs, published = store_logs(store, rec, attempts, lines)
        else:
            logs = job_logs(dash.root(rec.run), rec, attempts)
        if attempt is not None:
            chosen = next((lg for lg in logs if lg.attempt == attempt), None)
        else:
            chosen = next((lg for lg in reversed(logs) if lg.exists), None)
        if store is not None:
            log_lines = published.get(chosen.attempt, []) if chosen else []
            log_url = (
                f"/files/{quote(rec.run)}/{quote(chosen.path.as_posix())}"
                if chosen and chosen.exists
                else None
            )
        else:
            log_lines = tail(chosen.path, lines) if chosen and chosen.exists else []
            log_url = dash.file_url(rec.run, chosen.path) if chosen else None
        events = (
            []
            if not history
            else [
                e
                for e in dash.ledger.recent_events(rec.run, count=5000, scan=5000)
                if e.job == job_id
            ][:50]
        )
        thumb, kind = dash.thumbnail(rec)
        timings = {k: float(v) for k, v in rec.timings.items() if isinstance(v, int | float)}
        total = timings.get("total_s") or sum(v for k, v in timings.items() if k != "total_s")
        return {
            "run": rec.run,
            "job": rec,
            "attempts": attempts,
            "logs": logs,
            "log": chosen,
            "log_url": log_url,
            "log_lines": log_lines,
            "events": events,
            "thumb": thumb,
            "thumb_kind": kind,
            "timings": timings,
            "timings_total": total,
            "now": dash.ledger.server_time(),
        }

    @app.get("/job/{job_id:path}", response_class=HTMLResponse)
    def job_page(request: Request, job_id: str, attempt: int | None = None, lines: int = 60) -> Any:
        ctx = _job_context(job_id, attempt, min(max(lines, 0), 2000), history=True)
        return page(request, "job.html", {**ctx, "nav": "jobs"})

    @app.get("/job-partial/{job_id:path}", response_class=HTMLResponse)
    def job_partial(
        request: Request, job_id: str, attempt: int | None = None, lines: int = 60
    ) -> Any:
        ctx = _job_context(job_id, attempt, min(max(lines, 0), 2000))
        return page(request, "_job_body.html", ctx)

    @app.get("/workers", response_class=HTMLResponse)
    def workers_page(request: Request, run: str | None = None) -> Any:
        rows = worker_rows(dash.ledger)
        return page(request, "workers.html", {"workers": rows, "run": run, "nav": "workers"})

    @app.get("/runs/{run}/review", response_class=HTMLResponse)
    def review_page(
        request: Request, run: str, show: str = "review", sequence: str = "", page_no: int = 1
    ) -> Any:
        if show not in REVIEW_VIEWS:
            raise HTTPException(400, f"show must be one of {list(REVIEW_VIEWS)}, got {show!r}")
        rows = dash.tracker(run).refresh()
        wanted = REVIEW_VIEWS[show]
        matched = [
            r for r in filter_rows(rows.values(), sequence=sequence or None) if r.state in wanted
        ]
        pages = max(1, math.ceil(len(matched) / REVIEW_PAGE_SIZE))
        page_no = min(max(page_no, 1), pages)
        shown = matched[(page_no - 1) * REVIEW_PAGE_SIZE : page_no * REVIEW_PAGE_SIZE]
        records = dash.ledger.jobs([r.id for r in shown])
        cards = []
        for rec in records:
            url, kind = dash.thumbnail(rec)
            cards.append({"job": rec, "thumb": url, "thumb_kind": kind})
        counts = {
            name: sum(1 for r in rows.values() if r.state in states)
            for name, states in REVIEW_VIEWS.items()
        }
        return page(
            request,
            "review.html",
            {
                "run": run,
                "nav": "review",
                "cards": cards,
                "show": show,
                "counts": counts,
                "sequence": sequence,
                "sequences": sorted({r.group for r in rows.values()}),
                "page_no": page_no,
                "pages": pages,
                "matched": len(matched),
                "params": {"show": show, "sequence": sequence},
            },
        )

    # -- JSON --------------------------------------------------------------------------

    @app.get("/api/runs/{run}/overview")
    def api_overview(run: str) -> Any:
        return overview(dash.tracker(run)).model_dump(mode="json")

    @app.get("/api/job/{job_id:path}")
    def api_job(job_id: str) -> Any:
        rec = dash.ledger.job(job_id)
        if rec is None:
            raise HTTPException(404, f"no job {job_id!r}")
        return _job_json(rec)

    def _job_json(rec: JobRecord) -> dict[str, Any]:
        return {
            "id": rec.id,
            "state": rec.state.value,
            "excluded": rec.excluded,
            "exclude_reason": rec.exclude_reason,
            "exclude_note": rec.exclude_note,
            "excluded_by": rec.excluded_by,
            "failure_class": rec.failure_class,
            "frames_done": rec.frames_done,
        }

    def _act(fn: Any) -> Any:
        try:
            return fn()
        except LookupError as exc:
            raise HTTPException(404, str(exc)) from None
        except (LedgerError, ValueError) as exc:
            raise HTTPException(409, str(exc)) from None
        except FarmError as exc:
            raise HTTPException(500, str(exc)) from None

    @app.post("/api/exclude", dependencies=[Depends(require_token)])
    def api_exclude(request: Request, body: ExcludeBody) -> Any:
        def go() -> Any:
            rec = actions.resolve_job(dash.conn, body.job)
            prev = actions.exclude(
                dash.conn, rec.id, body.reason, note=body.note, who=_who(request, body.who)
            )
            dash.touch(rec.run, [rec.id])
            after = dash.ledger.job(rec.id)
            assert after is not None
            return {"ok": True, "previous": prev, "job": _job_json(after)}

        return _act(go)

    @app.post("/api/include", dependencies=[Depends(require_token)])
    def api_include(request: Request, body: IncludeBody) -> Any:
        def go() -> Any:
            rec = actions.resolve_job(dash.conn, body.job)
            state = actions.include(dash.conn, rec.id, who=_who(request, body.who))
            after = dash.ledger.job(rec.id)
            assert after is not None
            return {"ok": True, "state": state, "job": _job_json(after)}

        return _act(go)

    @app.post("/api/requeue", dependencies=[Depends(require_token)])
    def api_requeue(body: RequeueBody) -> Any:
        def go() -> Any:
            res = actions.requeue(dash.conn, list(dict.fromkeys(body.jobs)), clear=body.clear)
            return {
                "ok": bool(res.queued),
                "queued": res.queued,
                "skipped": res.skipped,
                "published": res.published,
            }

        return _act(go)

    # -- files -------------------------------------------------------------------------

    @app.get("/files/{run}/{path:path}")
    def files(run: str, path: str) -> Any:
        if run in (".", "..") or "\x00" in run:
            raise HTTPException(403, "refused: '..' in path")
        headers = {"Cache-Control": "no-cache", "X-Content-Type-Options": "nosniff"}
        store = dash.object_store(run)
        if store is not None:
            return _object_file(store, path, headers)
        root = dash.root(run)
        try:
            full = resolve_inside(root, path)
        except Forbidden as exc:
            raise HTTPException(403, f"refused: {exc}") from None
        except (FileNotFoundError, NotADirectoryError):
            raise HTTPException(404, "no such file") from None
        media = "text/plain; charset=utf-8" if full.suffix in (".log", ".txt") else None
        return FileResponse(full, headers=headers, media_type=media)

    def _object_file(store: OutputRoot, path: str, headers: dict[str, str]) -> Response:
        try:
            rel = check_served(path)
            data = store.read_published(rel.as_posix())
        except Forbidden as exc:
            raise HTTPException(403, f"refused: {exc}") from None
        except (FileNotFoundError, ValueError):
            raise HTTPException(404, "no such file (or not part of a complete video)") from None
        except StorageError as exc:
            raise HTTPException(503, f"the output root cannot be read: {exc}") from None
        if rel.suffix in (".log", ".txt"):
            media = "text/plain; charset=utf-8"
        else:
            media = mimetypes.guess_type(rel.name)[0] or "application/octet-stream"
        return Response(data, headers=headers, media_type=media)

    return app
