"""A run's history: the event stream, read forwards, backwards and per job."""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator
from typing import Any

from farm.scheduler.ledger.base import LedgerBase, event_from_fields
from farm.scheduler.ledger.records import Event


class EventsMixin(LedgerBase):
    """A run's history: the event stream, read forwards, backwards and per job."""

    def note(self, run: str, job_id: str, kind: str, **fields: Any) -> None:
        """Append a non-state event to the run's history (e.g. a dropped duplicate)."""
        entry = {"job": job_id, "type": kind, "ts": self.now_ms()}
        entry.update({k: str(v) for k, v in fields.items()})
        self.r.xadd(
            self._run_key(run, "events"),
            entry,
            maxlen=self.settings.event_stream_maxlen,
            approximate=True,
        )

    def _walk_events(
        self, run: str, start: str, *, newest_first: bool, page: int, limit: int | None = None
    ) -> Iterator[Event]:
        """The run's events from the stream bound ``start`` on (oldest first, or newest
        first), read back in pages of ``page`` and at most ``limit`` entries; lazily, so
        a reader that has seen enough stops the reads."""
        key = self._run_key(run, "events")
        seen = 0
        while True:
            n = page if limit is None else min(page, limit - seen)
            if newest_first:
                rows = self.r.xrevrange(key, start, "-", count=n)
            else:
                rows = self.r.xrange(key, start, "+", count=n)
            for eid, f in rows:
                yield event_from_fields(eid, f)
            seen += len(rows)
            if len(rows) < n or (limit is not None and seen >= limit):
                return
            start = "(" + rows[-1][0]

    def events(self, run: str, *, after: str = "-", count: int = 100) -> list[Event]:
        """Events of a run, oldest first, strictly after the stream id ``after``."""
        start = after if after == "-" else f"({after}"
        return list(self._walk_events(run, start, newest_first=False, page=count, limit=count))

    def changes(
        self, run: str, *, after: str = "-", count: int = 5000
    ) -> tuple[str | None, int, list[tuple[str, float]]]:
        """The jobs the run's history names strictly after the stream id ``after``,
        oldest first: (last entry id read or None, entries read, [(job, seconds)]). What
        :meth:`events` gives, minus every field but the job and the time (a reader that
        re-reads the jobs itself parses a fifth of it)."""
        flat = json.loads(self._call("changes", run, after, count))
        last, rest = flat[0], flat[1:]
        pairs = [(job, int(ts) / 1000.0) for job, ts in zip(rest[::2], rest[1::2], strict=True)]
        return (last or None), len(pairs), pairs

    def job_events(self, run: str, job_id: str) -> list[Event]:
        """Every event of one job (scans the run's history: for tests and detail views)."""
        return [
            e for e in self._walk_events(run, "-", newest_first=False, page=5000) if e.job == job_id
        ]

    def recent_events(
        self, run: str, *, count: int = 20, types: Iterable[str] | None = None, scan: int = 2000
    ) -> list[Event]:
        """The newest events of a run, newest first, optionally of some types only
        (reads back in pages and at most ``scan`` entries, so it stays cheap on a long
        history and stops as soon as ``count`` are found)."""
        wanted = set(types) if types is not None else None
        out: list[Event] = []
        if count <= 0 or scan <= 0:
            return out
        for e in self._walk_events(run, "+", newest_first=True, page=250, limit=scan):
            if wanted is None or e.type in wanted:
                out.append(e)
                if len(out) >= count:
                    break
        return out

    def last_event_id(self, run: str) -> str | None:
        """The id of the run's newest event (where an incremental reader resumes)."""
        page = self.r.xrevrange(self._run_key(run, "events"), "+", "-", count=1)
        return page[0][0] if page else None

    def first_event_id(self, run: str) -> str | None:
        """The id of the oldest event still kept (the history is capped)."""
        page = self.r.xrange(self._run_key(run, "events"), "-", "+", count=1)
        return page[0][0] if page else None
