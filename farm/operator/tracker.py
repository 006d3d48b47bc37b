"""The per-job rows of a run, kept up to date cheaply: the job table, its filters and
the review page read them.

A run of 3DPW is about 1,300 jobs and a big one 100,000, and the dashboard refreshes
every second or two, so reading every job's hash each time is out. :class:`RunTracker`
keeps a few small fields per job (group, frames, failure class) and refreshes only what
changed: each refresh reads the per-state index sets (ids and the time each job
entered its state), and re-reads a job's fields only when it moved or is running.
"""

from __future__ import annotations

import re
import threading
import time
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass

from farm.scheduler.ledger import Event, JobState, Ledger

#: Fields read per job (HMGET, never the spec). Split, sequence, subject and start come
#: from the job id itself (``<run>/<split>/<sequence>_s<subject>_f<start>``).
ROW_FIELDS = (
    "state",
    "frames_done",
    "frames_expected",
    "failure_class",
    "exclude_reason",
    "gt_suspect",
)
#: Read as well for the rare id that does not parse.
ID_FIELDS = ("split", "sequence", "subject", "start_frame", "video")
_VIDEO = re.compile(r"^(?P<sequence>.+)_s(?P<subject>\d+)_f(?P<start>\d+)(?:_v\d+|\.sim)?$")

#: A tracker re-reads every job's state from the index sets this often (a safety net
#: under the incremental refresh from the event history).
FULL_REFRESH_S = 300.0

#: Event types that are a failed attempt, and how many of the newest a tracker keeps.
FAILURE_EVENTS = ("failed", "retry", "lost")
FAILURES_KEPT = 50


@dataclass(slots=True)
class JobRow:
    """The few fields of one job that tables, filters and totals need (a plain
    dataclass: a run's tracker holds one per job, 100,000 of them)."""

    id: str
    state: JobState
    entered_at: float
    split: str
    sequence: str
    subject: int
    start_frame: int
    video: str
    frames_done: int = 0
    frames_expected: int = 0
    failure_class: str | None = None
    exclude_reason: str | None = None
    #: The last completion's 2D check flagged the ground truth (counted while succeeded).
    gt_suspect: bool = False

    @property
    def group(self) -> str:
        return f"{self.split}/{self.sequence}"

    @property
    def frames_counted(self) -> tuple[int, int]:
        """(done, expected) as the run's progress counts them."""
        if self.state is JobState.SUCCEEDED:
            return self.frames_done, self.frames_done
        if self.state in (JobState.PLANNED, JobState.QUEUED, JobState.RUNNING):
            done = self.frames_done if self.state is JobState.RUNNING else 0
            return done, max(self.frames_expected, done)
        return 0, 0  # failed or excluded: not part of what the run will deliver


def int_field(v: str | None, default: int = 0) -> int:
    """A ledger field as a whole number; ``default`` when empty or not a number."""
    try:
        return int(v) if v not in (None, "") else default
    except ValueError:
        return default


class RunTracker:
    """Incrementally refreshed per-job rows of one run (see the module docstring).

    The first refresh reads every job's few fields. Later ones read the run's event
    history since the last refresh (every state change of the ledger is one event)
    and re-read only the jobs named there, plus the running ones, whose progress moves
    without events. Every :data:`FULL_REFRESH_S`, or when the history was trimmed past
    the last event seen, the per-state index sets are compared in full instead.
    """

    def __init__(self, ledger: Ledger, run: str):
        self.ledger = ledger
        self.run = run
        self._rows: dict[str, JobRow] = {}
        self._last_event: str | None = None
        self._full_at = 0.0
        self._touched: set[str] = set()
        self._failures: deque[Event] | None = None  # newest last
        self._lock = threading.Lock()

    def touch(self, ids: Iterable[str]) -> None:
        """Re-read these jobs on the next refresh (after an action changed a field that
        no event reports, e.g. a new reason on an excluded job)."""
        with self._lock:
            self._touched.update(ids)

    def refresh(self) -> dict[str, JobRow]:
        """Bring the rows up to date; returns id -> row (a fresh dict, safe to keep)."""
        with self._lock:
            if self._needs_full():
                self._full()
            else:
                self._incremental()
            return dict(self._rows)

    def recent_failures(self, count: int) -> list[Event]:
        """The newest failed attempts, newest first: the run's failure stream (one read,
        :meth:`Ledger.recent_failures`); for a run planned before it existed, the
        history scanned back (cached here, extended by the refreshes)."""
        found = self.ledger.recent_failures(self.run, count)
        if found is not None:
            return found
        with self._lock:
            if self._failures is None or count > FAILURES_KEPT:
                found = self.ledger.recent_events(
                    self.run, count=max(count, FAILURES_KEPT), types=FAILURE_EVENTS, scan=20_000
                )
                self._failures = deque(reversed(found), maxlen=FAILURES_KEPT)
                return found[:count]
            return list(reversed(self._failures))[:count]

    def _needs_full(self) -> bool:
        if self._last_event is None or time.monotonic() - self._full_at > FULL_REFRESH_S:
            return True
        first = self.ledger.first_event_id(self.run)
        if first is not None and _stream_id(first) > _stream_id(self._last_event):
            self._failures = None  # events were missed: scan the history again
            return True
        return False

    def _full(self) -> None:
        # Take the history's position first: changes made while we read are replayed.
        self._last_event = self.ledger.last_event_id(self.run) or "0-0"
        members: dict[str, tuple[JobState, float]] = {}
        for st, pairs in self.ledger.states_members(self.run).items():
            for job_id, ts in pairs:
                members[job_id] = (st, ts)
        stale = {
            job_id: ts
            for job_id, (st, ts) in members.items()
            if st is JobState.RUNNING
            or (row := self._rows.get(job_id)) is None
            or row.state is not st
            or row.entered_at != ts
        }
        for gone in set(self._rows) - set(members):
            del self._rows[gone]
        self._touched.clear()
        self._fetch(stale)
        self._full_at = time.monotonic()

    def _incremental(self) -> None:
        changed: dict[str, float] = {}
        after = self._last_event or "-"
        if self._failures is not None:  # a run without a failure stream: read in full
            while True:
                page = self.ledger.events(self.run, after=after, count=5000)
                for e in page:
                    changed[e.job] = e.ts
                    if e.type in FAILURE_EVENTS:
                        newest = self._failures[-1].id if self._failures else "0-0"
                        if _stream_id(e.id) > _stream_id(newest):  # not already scanned
                            self._failures.append(e)
                if page:
                    after = page[-1].id
                if len(page) < 5000:
                    break
        else:  # only which jobs changed: the events' other fields are not needed
            while True:
                last, n, pairs = self.ledger.changes(self.run, after=after, count=5000)
                changed.update(pairs)
                after = last or after
                if n < 5000:
                    break
        self._last_event = after if after != "-" else self._last_event
        for job_id, row in self._rows.items():
            if row.state is JobState.RUNNING and job_id not in changed:
                changed[job_id] = row.entered_at
        for job_id in self._touched:
            changed.setdefault(
                job_id, self._rows[job_id].entered_at if job_id in self._rows else 0.0
            )
        self._touched.clear()
        self._fetch(changed)

    def _fetch(self, ids: dict[str, float]) -> None:
        """Re-read ``ids`` (id -> when it entered its state, if it changed state)."""
        todo = list(ids)
        for i in range(0, len(todo), 5000):
            chunk = todo[i : i + 5000]
            for job_id, f in zip(chunk, self.ledger.field_rows(chunk, ROW_FIELDS), strict=True):
                if not f["state"]:  # no such job (any more)
                    self._rows.pop(job_id, None)
                    continue
                state = JobState(f["state"])
                old = self._rows.get(job_id)
                entered = ids[job_id] if old is None or old.state is not state else old.entered_at
                ident = self._identity(job_id, old)
                self._rows[job_id] = JobRow(
                    id=job_id,
                    state=state,
                    entered_at=entered,
                    split=ident[0],
                    sequence=ident[1],
                    subject=ident[2],
                    start_frame=ident[3],
                    video=ident[4],
                    frames_done=int_field(f["frames_done"]),
                    frames_expected=int_field(f["frames_expected"]),
                    failure_class=f["failure_class"] or None,
                    exclude_reason=f["exclude_reason"] or None,
                    gt_suspect=f["gt_suspect"] == "1",
                )

    def _identity(self, job_id: str, old: JobRow | None) -> tuple[str, str, int, int, str]:
        """(split, sequence, subject, start, video) from the id (or the hash)."""
        if old is not None:
            return old.split, old.sequence, old.subject, old.start_frame, old.video
        parts = job_id.split("/")
        m = _VIDEO.match(parts[-1]) if len(parts) == 3 else None
        if m:
            return parts[1], m["sequence"], int(m["subject"]), int(m["start"]), parts[2]
        (f,) = self.ledger.field_rows([job_id], ID_FIELDS)
        return (
            f["split"] or "",
            f["sequence"] or "",
            int_field(f["subject"]),
            int_field(f["start_frame"]),
            f["video"] or parts[-1],
        )


def _stream_id(eid: str) -> tuple[int, int]:
    ms, _, seq = eid.partition("-")
    return int(ms), int(seq or 0)


def filter_rows(
    rows: Iterable[JobRow],
    *,
    state: JobState | str | None = None,
    sequence: str | None = None,
    subject: int | None = None,
    failure_class: str | None = None,
    split: str | None = None,
    text: str | None = None,
) -> list[JobRow]:
    """The job table's filters, in id order (a sequence name matches with or without
    its split; ``text`` is a substring of the video name)."""
    st = JobState(state) if state else None
    out = []
    for row in rows:
        if st is not None and row.state is not st:
            continue
        if sequence and sequence not in (row.sequence, row.group):
            continue
        if subject is not None and row.subject != subject:
            continue
        if failure_class and row.failure_class != failure_class:
            continue
        if split and row.split != split:
            continue
        if text and text not in row.video:
            continue
        out.append(row)
    out.sort(key=lambda r: r.id)
    return out
