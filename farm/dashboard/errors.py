"""How the dashboard answers when a request fails: JSON for the API and files, an
error page for a person.

A refused or unknown thing (:class:`HTTPException`) is answered in the form its caller
reads: ``/api/``, ``/files/`` and ``/evidence/`` get ``{"error": ...}``, a page gets
``error.html``. A lost ledger connection (a local run's Redis stops when the run ends)
is not an error the operator should see: the dashboard finds the ledger again and has
the browser repeat a GET; an action is answered 503, to be retried.
"""

from __future__ import annotations

from typing import Any

import redis
from fastapi import FastAPI, HTTPException, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, RedirectResponse

from farm.dashboard.state import dashboard_of
from farm.dashboard.templating import error_page
from farm.errors import FarmError

#: Paths a program (a fetch, an <img>) reads: their errors are JSON, not a page.
JSON_PATHS = ("/api/", "/files/", "/evidence/")


async def _http_error(request: Request, exc: HTTPException) -> Any:
    if request.url.path.startswith(JSON_PATHS):
        return JSONResponse({"error": exc.detail}, status_code=exc.status_code)
    return error_page(request, exc.status_code, exc.detail)


async def _ledger_gone(request: Request, exc: Exception) -> Any:
    # A local run's Redis stops when the run ends: serve its data ourselves from now
    # on, and have the browser repeat a GET; an action is answered 503 to retry.
    try:
        ok = await run_in_threadpool(dashboard_of(request).reconnect)
    except FarmError as e:
        ok, exc = False, e
    detail = (
        "the ledger's Redis went away and was found again: try again"
        if ok
        else f"the ledger's Redis does not answer: {exc}"
    )
    if ok and request.method == "GET" and not request.url.path.startswith("/api/"):
        return RedirectResponse(str(request.url), status_code=307)
    if request.url.path.startswith(JSON_PATHS) or "partial" in request.url.path:
        return JSONResponse({"error": detail}, status_code=503)
    return error_page(request, 503, detail)


def install_error_handlers(app: FastAPI) -> None:
    """Register the handlers above on ``app``."""
    app.add_exception_handler(HTTPException, _http_error)
    app.add_exception_handler(redis.ConnectionError, _ledger_gone)
    app.add_exception_handler(redis.TimeoutError, _ledger_gone)
