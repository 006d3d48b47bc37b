"""The JSON reads under ``/api/``: a run's overview and one job's review state.

For scripts and monitoring: they are built from the same objects the pages render
(:func:`~farm.operator.views.overview`), so the JSON and the HTML cannot disagree, and
a job is described as the actions describe it after a change (:func:`job_json`).
Reading needs no token, like the pages.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException

from farm.dashboard.state import DashboardDep
from farm.operator.views import overview
from farm.scheduler.ledger import JobRecord

router = APIRouter()


def job_json(rec: JobRecord) -> dict[str, Any]:
    """A job's review state: what the review page redraws a card from after an action."""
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


@router.get("/api/runs/{run}/overview")
def api_overview(dash: DashboardDep, run: str) -> Any:
    return overview(dash.tracker(run)).model_dump(mode="json")


@router.get("/api/job/{job_id:path}")
def api_job(dash: DashboardDep, job_id: str) -> Any:
    rec = dash.ledger.job(job_id)
    if rec is None:
        raise HTTPException(404, f"no job {job_id!r}")
    return job_json(rec)
