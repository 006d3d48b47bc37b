"""The dashboard's routes, one :class:`~fastapi.APIRouter` per area.

Pages (:mod:`.runs`, :mod:`.job`, :mod:`.workers`, :mod:`.review`) read; :mod:`.api`
is the same reads as JSON; :mod:`.actions` holds every request that changes the
ledger, all behind the token; :mod:`.files` serves the output root and
:mod:`.evidence` draws a ground-truth suspect's worst frame from it; :mod:`.login`
trades the printed token for a cookie. :data:`ROUTERS` is the order ``create_app``
includes them in (the order routes are matched and listed in ``/openapi.json``).
"""

from __future__ import annotations

from fastapi import APIRouter

from farm.dashboard.routes import (
    actions,
    api,
    evidence,
    files,
    job,
    login,
    review,
    runs,
    workers,
)

ROUTERS: tuple[APIRouter, ...] = (
    login.router,
    runs.router,
    job.router,
    workers.router,
    review.router,
    api.router,
    actions.router,
    files.router,
    evidence.router,
)
