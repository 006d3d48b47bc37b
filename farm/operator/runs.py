"""The runs of a ledger, one row each, for ``farm runs``; and an operator's archive of one."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from farm.scheduler.ledger import JobState, Ledger, RunArchive

#: The states ``farm runs`` counts, in its columns' order.
COUNTED = (
    JobState.QUEUED,
    JobState.RUNNING,
    JobState.SUCCEEDED,
    JobState.FAILED,
    JobState.EXCLUDED,
)


@dataclass(frozen=True)
class RunRow:
    """One run: its jobs per state, priority, pause, and when and by whom it was made."""

    name: str
    counts: dict[str, int]
    total: int
    priority: str
    paused: bool
    paused_by: str
    created_at: float | None
    created_by: str

    def as_json(self) -> dict[str, Any]:
        return asdict(self)


def run_rows(ledger: Ledger) -> list[RunRow]:
    """Every run of the ledger, by name (a few reads per run, none per job)."""
    rows = []
    for name in ledger.runs():
        counts = ledger.counts(name)
        paused = ledger.run_paused(name)
        rows.append(
            RunRow(
                name=name,
                counts={s.value: counts.get(s.value, 0) for s in COUNTED},
                total=sum(counts.values()),
                priority=ledger.run_priority(name).value,
                paused=paused is not None,
                paused_by=paused[0] if paused else "",
                created_at=ledger.run_created_at(name),
                created_by=ledger.run_created_by(name),
            )
        )
    return rows


def archive_run(ledger: Ledger, run: str, *, who: str) -> RunArchive:
    """Archive ``run`` (:meth:`Ledger.archive_run`): refused while a job runs, and while
    jobs wait in it unless it is paused."""
    return ledger.archive_run(run, who=who)
