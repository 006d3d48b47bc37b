"""The review page: a grid of the run's videos (contact sheet once promoted, newest
frame while running) to go through with the keyboard and exclude the bad ones.

Ground-truth suspects (the 2D check of :mod:`farm.labels.gt_check` flagged them, the
ledger's ``gt_suspect``) come first in every view, each with the check's reason and
its evidence: the worst frame with the detections and the projected body drawn over
it (``/evidence/<job>.jpg``). The page only orders and shows them; excluding one is
the reviewer's decision, as for any other video.

Views pick jobs by state (:data:`REVIEW_VIEWS`); the page is cut in pages of
:data:`REVIEW_PAGE_SIZE` cards so that only the shown jobs' full records and pictures
are looked up, whatever the size of the run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Any
from urllib.parse import quote

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.responses import HTMLResponse

from farm.dashboard.state import Dashboard, DashboardDep
from farm.dashboard.templating import fragment, page
from farm.operator.tracker import filter_rows
from farm.scheduler.ledger import JobState
from farm.scheduler.plan import is_simulation

REVIEW_PAGE_SIZE = 48
#: States in which a video's ground-truth flag is about the video shown: a job queued or
#: running again is replacing the video its last check was about.
SUSPECT_STATES = frozenset({JobState.SUCCEEDED, JobState.EXCLUDED})
#: The review page's views: which jobs each one lists.
REVIEW_VIEWS: dict[str, tuple[JobState, ...]] = {
    "review": (JobState.SUCCEEDED,),
    "excluded": (JobState.EXCLUDED,),
    "failed": (JobState.FAILED,),
    "running": (JobState.RUNNING,),
    "all": tuple(JobState),
}

router = APIRouter()


def _review_context(
    dash: Dashboard, run: str, show: str, sequence: str, page_no: int
) -> dict[str, Any]:
    """What the review page and its live fragment show: one page of a view's cards."""
    if show not in REVIEW_VIEWS:
        raise HTTPException(400, f"show must be one of {list(REVIEW_VIEWS)}, got {show!r}")
    # A split run's simulations make no video to review: their renders do.
    rows = {i: r for i, r in dash.tracker(run).refresh().items() if not is_simulation(i)}
    wanted = REVIEW_VIEWS[show]
    matched = [
        r for r in filter_rows(rows.values(), sequence=sequence or None) if r.state in wanted
    ]
    suspects = {r.id for r in rows.values() if r.gt_suspect and r.state in SUSPECT_STATES}
    matched.sort(key=lambda r: r.id not in suspects)  # stable: suspects first, else as before
    pages = max(1, math.ceil(len(matched) / REVIEW_PAGE_SIZE))
    page_no = min(max(page_no, 1), pages)
    shown = matched[(page_no - 1) * REVIEW_PAGE_SIZE : page_no * REVIEW_PAGE_SIZE]
    records = dash.ledger.jobs([r.id for r in shown])
    cards = []
    for rec in records:
        url, kind = dash.thumbnail(rec)
        check = rec.ground_truth
        evidence = (
            f"/evidence/{quote(rec.id)}.jpg"
            if rec.id in suspects and check is not None and check.worst_frames
            else None
        )
        cards.append(
            {
                "job": rec,
                "thumb": url,
                "thumb_kind": kind,
                "suspect": rec.id in suspects,
                "gt": check,
                "evidence": evidence,
            }
        )
    counts = {
        name: sum(1 for r in rows.values() if r.state in states)
        for name, states in REVIEW_VIEWS.items()
    }
    return {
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
        "suspects": sum(1 for r in matched if r.id in suspects),
        "params": {"show": show, "sequence": sequence},
    }


@dataclass
class ReviewQuery:
    """The review page's view, sequence filter and page (the page's and its fragment's)."""

    show: str = "review"
    sequence: str = ""
    page_no: int = 1


ReviewQueryDep = Annotated[ReviewQuery, Depends()]


@router.get("/runs/{run}/review", response_class=HTMLResponse)
def review_page(request: Request, dash: DashboardDep, run: str, query: ReviewQueryDep) -> Any:
    ctx = _review_context(dash, run, query.show, query.sequence, query.page_no)
    return page(request, "review.html", ctx)


@router.get("/runs/{run}/partial/review", response_class=HTMLResponse)
def review_partial(request: Request, dash: DashboardDep, run: str, query: ReviewQueryDep) -> Any:
    ctx = _review_context(dash, run, query.show, query.sequence, query.page_no)
    return fragment(request, "_review_body.html", {**ctx, "live_fragment": True})
