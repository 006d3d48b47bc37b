"""``/metrics``: the farm's Prometheus metrics (:mod:`farm.operator.metrics`).

Read-only, so it needs no token, like the pages; it is served by the dashboard, so it
is reachable where the dashboard is (127.0.0.1 unless ``farm dashboard --host`` says
otherwise): run Prometheus beside it or bind the dashboard where Prometheus can reach
it (``deploy/monitoring/README.md``). One :class:`~farm.operator.metrics.FarmCollector`
per app reads the ledger at each scrape through the dashboard's own connection and run
trackers. When the ledger does not answer, the scrape still succeeds with
``farm_ledger_up 0`` (after one try to find a local run's ledger again), so an alert
can tell a dashboard that is down from a ledger that is.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

import redis
from fastapi import APIRouter, FastAPI, Request
from fastapi.responses import Response
from prometheus_client import CollectorRegistry
from prometheus_client.exposition import choose_encoder

from farm.dashboard.state import Dashboard, DashboardDep
from farm.errors import FarmError
from farm.operator.metrics import FarmCollector, ledger_down

log = logging.getLogger(__name__)

router = APIRouter()

_LOCK = threading.Lock()


class _Down:
    """A registry stand-in that answers ``farm_ledger_up 0`` only."""

    def collect(self) -> Any:
        return ledger_down()


def collector_of(app: FastAPI) -> tuple[FarmCollector, CollectorRegistry]:
    """The app's collector and the registry it is on (made at the first scrape)."""
    with _LOCK:
        made = getattr(app.state, "metrics", None)
        if made is None:
            dash: Dashboard = app.state.dashboard
            collector = FarmCollector(lambda: dash.ledger, dash.tracker)
            registry = CollectorRegistry(auto_describe=False)
            registry.register(collector)
            made = app.state.metrics = (collector, registry)
        return made


def _reconnected(dash: Dashboard) -> bool:
    try:
        return dash.reconnect()
    except FarmError as exc:
        log.warning("metrics: the ledger does not answer: %s", exc)
        return False


@router.get("/metrics", include_in_schema=False)
def metrics(request: Request, dash: DashboardDep) -> Response:
    _, registry = collector_of(request.app)
    encode, content_type = choose_encoder(request.headers.get("accept", ""))
    body = None
    for _attempt in range(2):
        try:
            body = encode(registry)
            break
        except (redis.ConnectionError, redis.TimeoutError) as exc:
            log.warning("metrics: the ledger's Redis went away: %s", exc)
            if not _reconnected(dash):
                break
    if body is None:
        body = encode(_Down())  # type: ignore[arg-type]
    return Response(body, media_type=content_type, headers={"Cache-Control": "no-store"})
