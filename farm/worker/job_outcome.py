"""How one "run job X" message ended for this worker: the outcome logs, tests and the
ledger's attempt records name."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum


class Outcome(StrEnum):
    """How one message ended for this worker. A ``StrEnum`` so that each member equals,
    formats and serialises as the plain string that logs and the ledger's attempt
    records have always carried (``Outcome.SUCCEEDED == "succeeded"``)."""

    DROPPED = "dropped"  # a duplicate or stale message: nothing was run
    SUCCEEDED = "succeeded"
    ALREADY_PROMOTED = "already_promoted"  # completed from the manifest, not rendered
    FAILED = "failed"
    RETRY = "retry"  # failed, queued again and re-published
    RELEASED = "released"  # handed back on SIGTERM
    LOST = "lost"  # this attempt no longer held the lease


@dataclass
class JobOutcome:
    job_id: str
    outcome: Outcome
    detail: str = ""
    follow_up: str | None = None
