"""Reads of jobs and their attempts, paged lists and state members."""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator, Sequence

from farm.scheduler.ledger.base import LedgerBase
from farm.scheduler.ledger.records import Attempt, Exclusion, JobRecord, JobState


class ReadsMixin(LedgerBase):
    """Reads of jobs and their attempts, paged lists and state members."""

    def job(self, job_id: str) -> JobRecord | None:
        found = self.jobs([job_id])
        return found[0] if found else None

    def jobs(self, ids: Sequence[str]) -> list[JobRecord]:
        """The jobs' records (missing ones left out), each with its exclusion."""
        pipe = self.r.pipeline(transaction=False)
        for job_id in ids:
            pipe.hgetall(self._job_key(job_id))
            pipe.hget(self._exclusions_key(job_id.split("/", 1)[0]), job_id)
        replies = pipe.execute()
        out = []
        for i, job_id in enumerate(ids):
            h, raw = replies[2 * i], replies[2 * i + 1]
            if h:
                x = Exclusion.from_json(job_id, raw) if raw else None
                out.append(JobRecord.from_hash(job_id, h, x))
        return out

    def state(self, job_id: str) -> JobState | None:
        s = self.r.hget(self._job_key(job_id), "state")
        return JobState(s) if s else None

    def attempts(self, job_id: str) -> list[Attempt]:
        out = []
        for raw in self.r.lrange(self._job_key(job_id) + ":attempts", 0, -1):
            a = json.loads(raw)
            out.append(
                Attempt(
                    n=int(a["n"]),
                    token=a["token"],
                    worker=a["worker"],
                    started_at=a["started_at"] / 1000.0,
                    ended_at=a["ended_at"] / 1000.0 if a.get("ended_at") else None,
                    outcome=a.get("outcome"),
                    failure_class=a.get("failure_class"),
                    message=a.get("message", ""),
                    infrastructure=bool(a.get("infrastructure", False)),
                    frames_done=int(a["frames_done"]) if a.get("frames_done") else None,
                )
            )
        return out

    def list_jobs(
        self, run: str, state: JobState | None = None, *, offset: int = 0, limit: int = 100
    ) -> list[str]:
        """Job ids of a run, one page: by time entered for a state, by id otherwise."""
        if state is None:
            return self.r.zrange(self._run_key(run, "jobs"), offset, offset + limit - 1)
        return self.r.zrange(
            self._run_key(run, f"st:{JobState(state).value}"), offset, offset + limit - 1
        )

    def iter_jobs(
        self, run: str, state: JobState | None = None, *, page: int = 1000
    ) -> Iterator[str]:
        """Every job id of a run (or of one state), paged."""
        if state is None:
            # Ids ordered lexicographically: page by id so concurrent additions do not
            # shift the pages.
            key = self._run_key(run, "jobs")
            lo = "-"
            while True:
                ids = self.r.zrangebylex(key, lo, "+", start=0, num=page)
                yield from ids
                if len(ids) < page:
                    return
                lo = "(" + ids[-1]
        else:
            key = self._run_key(run, f"st:{JobState(state).value}")
            # A job may leave the state while we page: read a snapshot of ids.
            yield from self.r.zrange(key, 0, -1)

    def queued_before(self, run: str, before: float) -> list[str]:
        """Queued job ids that entered ``queued`` before ``before`` (seconds)."""
        return self.r.zrangebyscore(self._run_key(run, "st:queued"), "-inf", int(before * 1000))

    def field_rows(
        self, ids: Sequence[str], names: Sequence[str], *, batch: int = 2000
    ) -> list[dict[str, str | None]]:
        """A few hash fields of many jobs, ``batch`` jobs per reply (one script, not one
        HMGET each, and never the spec): what overviews and filtered tables need at
        100,000 jobs. A missing job has every field None."""
        names = list(names)
        n = len(names)
        if n == 0:
            return [{} for _ in ids]
        out: list[dict[str, str | None]] = []
        for i in range(0, len(ids), batch):
            chunk = ids[i : i + batch]
            if not chunk:
                continue
            flat = [
                v if v is not False else None
                for v in json.loads(self._call("fields", n, *names, *chunk))
            ]
            out += [dict(zip(names, flat[k : k + n], strict=True)) for k in range(0, len(flat), n)]
        return out

    def state_members(self, run: str, state: JobState) -> list[tuple[str, float]]:
        """(job id, seconds since the epoch it entered ``state``), oldest first."""
        return self.states_members(run, [state])[JobState(state)]

    def states_members(
        self, run: str, states: Iterable[JobState] = tuple(JobState)
    ) -> dict[JobState, list[tuple[str, float]]]:
        """:meth:`state_members` of several states in one reply (one JSON text per
        state, which a client parses far faster than 200,000 reply elements)."""
        wanted = [JobState(s) for s in states]
        texts = self._call("members", run, *(s.value for s in wanted))
        out: dict[JobState, list[tuple[str, float]]] = {}
        for st, text in zip(wanted, texts, strict=True):
            flat = json.loads(text)
            out[st] = [(i, float(ms) / 1000.0) for i, ms in zip(flat[::2], flat[1::2], strict=True)]
        return out

    def gt_suspects(self, run: str, *, offset: int = 0, limit: int | None = None) -> list[str]:
        """Succeeded job ids of a run whose ground truth the 2D check flagged, in the
        order they succeeded (one page with ``limit``): what a review starts from."""
        stop = -1 if limit is None else offset + limit - 1
        return self.r.zrange(self._run_key(run, "gt_suspect"), offset, stop)
