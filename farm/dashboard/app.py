"""The dashboard's web application (FastAPI, Jinja2 templates rendered on the server):
this module assembles it; every page is live through one polled-fragment mechanism
(ARCHITECTURE.md, "The dashboard").
"""

from __future__ import annotations

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles

from farm.dashboard.errors import install_error_handlers
from farm.dashboard.hosts import HostGuard
from farm.dashboard.routes import ROUTERS
from farm.dashboard.routes.metrics import router as metrics_router
from farm.dashboard.state import Dashboard
from farm.dashboard.templating import HERE, make_templates

__all__ = ["Dashboard", "create_app"]


def create_app(dash: Dashboard) -> FastAPI:
    """The ASGI app for one ledger (``farm dashboard`` serves it with uvicorn)."""
    app = FastAPI(title="blanketgen-farm dashboard", docs_url=None, redoc_url=None)
    app.state.dashboard = dash
    app.state.templates = make_templates(dash)
    install_error_handlers(app)
    app.add_middleware(HostGuard, allowed=dash.hosts)  # DNS rebinding: farm.dashboard.hosts
    app.mount("/static", StaticFiles(directory=str(HERE / "static")), name="static")
    for router in ROUTERS:
        app.include_router(router)
    app.include_router(metrics_router)  # /metrics (Prometheus)
    return app
