"""The Redis job ledger: the one source of truth for every job of every run.

Celery only carries "run job X"; whether X should run, who owns it and what became of
it lives here, each state change one atomic Lua script (``farm/scheduler/lua/``).
One module per concept; ARCHITECTURE.md has the key layout, the states and the script
of each transition.
"""

from __future__ import annotations

from farm.scheduler.ledger.archive import ArchiveMixin, RunArchive
from farm.scheduler.ledger.counters import CountersMixin
from farm.scheduler.ledger.decisions import DecisionsMixin
from farm.scheduler.ledger.events import EventsMixin
from farm.scheduler.ledger.planning import PlanningMixin
from farm.scheduler.ledger.reads import ReadsMixin
from farm.scheduler.ledger.records import (
    LOST_TOO_OFTEN,
    TERMINAL_STATES,
    Attempt,
    ClaimResult,
    Completion,
    Event,
    Exclusion,
    GroupStats,
    JobRecord,
    JobState,
    LedgerError,
    RunStats,
    RunSummary,
    WorkerInfo,
    job_fields,
)
from farm.scheduler.ledger.registry import WorkerRegistryMixin
from farm.scheduler.ledger.runs import RunsMixin
from farm.scheduler.ledger.transitions import TransitionsMixin
from farm.scheduler.ledger.worker_control import (
    WorkerCommand,
    WorkerControl,
    WorkerControlMixin,
)

__all__ = [
    "LOST_TOO_OFTEN",
    "TERMINAL_STATES",
    "Attempt",
    "ClaimResult",
    "Completion",
    "Event",
    "Exclusion",
    "GroupStats",
    "JobRecord",
    "JobState",
    "Ledger",
    "LedgerError",
    "RunArchive",
    "RunStats",
    "RunSummary",
    "WorkerCommand",
    "WorkerControl",
    "WorkerInfo",
    "job_fields",
]


class Ledger(
    RunsMixin,
    PlanningMixin,
    TransitionsMixin,
    DecisionsMixin,
    ReadsMixin,
    CountersMixin,
    EventsMixin,
    WorkerRegistryMixin,
    WorkerControlMixin,
    ArchiveMixin,
):
    """All reads and atomic writes of the job ledger, over one redis-py client: the
    concepts of the package's modules on one connection (:class:`LedgerBase`).

    A client must not cross a fork: build the ledger in the process that uses it.
    """
