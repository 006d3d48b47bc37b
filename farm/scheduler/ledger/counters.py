"""A run's counts and counters: summary, run statistics, recent failures."""

from __future__ import annotations

import json
from collections import Counter

from farm.scheduler.ledger.base import LedgerBase, event_from_fields
from farm.scheduler.ledger.records import (
    Event,
    GroupStats,
    JobState,
    RunStats,
    RunSummary,
    flat_pairs,
    most_first,
)


class CountersMixin(LedgerBase):
    """A run's counts and counters: summary, run statistics, recent failures."""

    def counts(self, run: str) -> dict[str, int]:
        """Jobs per state (every state present, zeros included)."""
        pipe = self.r.pipeline(transaction=False)
        for s in JobState:
            pipe.zcard(self._run_key(run, f"st:{s.value}"))
        return {s.value: n for s, n in zip(JobState, pipe.execute(), strict=True)}

    def summary(self, run: str) -> RunSummary:
        pipe = self.r.pipeline(transaction=False)
        pipe.hgetall(self._run_key(run, "counts"))
        pipe.zcard(self._run_key(run, "gt_suspect"))
        counts, suspects = pipe.execute()
        raw = {k: int(v) for k, v in counts.items()}
        by_state = {s.value: raw.get(s.value, 0) for s in JobState}
        by_sequence: dict[str, dict[str, int]] = {}
        by_split: dict[str, dict[str, int]] = {}
        for key, n in raw.items():
            if "|" not in key or n == 0:
                continue
            group, st = key.rsplit("|", 1)
            by_sequence.setdefault(group, {})[st] = n
            split = group.split("/", 1)[0]
            by_split.setdefault(split, {})
            by_split[split][st] = by_split[split].get(st, 0) + n
        return RunSummary(
            run=run,
            total=raw.get("total", 0),
            by_state=by_state,
            by_split=by_split,
            by_sequence=by_sequence,
            gt_suspect=int(suspects),
        )

    #: The longest throughput window :meth:`run_stats` can answer (the frames finished
    #: per second are kept an hour, common.lua).
    STATS_WINDOW_MAX_S = 3600.0

    def run_stats(self, run: str, *, window_s: float = 900.0) -> RunStats:
        """A run's counts, frames, failures and recent throughput from its counters:
        one script, whatever the run's size."""
        window_ms = int(min(max(window_s, 0.0), self.STATS_WINDOW_MAX_S) * 1000)
        reply = json.loads(self._call("run_stats", run, window_ms))
        now, since, counts, tally, failed, _excluded, suspects, jobs, frames, until = reply
        t = flat_pairs(tally)
        raw = {k: int(v) for k, v in flat_pairs(counts).items()}
        by_state = {s.value: raw.get(s.value, 0) for s in JobState}
        states = {s.value for s in JobState}
        group_jobs: dict[str, dict[str, int]] = {}
        for key, n in raw.items():
            group, _, st = key.rpartition("|")
            if group and st in states and n > 0:
                group_jobs.setdefault(group, {})[st] = n
        groups = {
            g: GroupStats(
                jobs={s.value: jobs_[s.value] for s in JobState if s.value in jobs_},
                frames_done=int(t.get(f"{g}|fd", 0)),
                frames_expected=int(t.get(f"{g}|fe", 0)),
                gt_suspect=int(t.get(f"{g}|gt", 0)),
            )
            for g, jobs_ in group_jobs.items()
        }
        return RunStats(
            run=run,
            at=int(now) / 1000.0,
            since=int(since) / 1000.0,
            until=int(until) / 1000.0,
            total=raw.get("total", 0),
            by_state=by_state,
            groups=groups,
            frames_done=int(t.get("fd", 0)),
            frames_expected=int(t.get("fe", 0)),
            gt_suspect=int(suspects),
            failed_by_class=most_first(failed),
            excluded_by_reason=dict(
                Counter(x.reason for x in self.exclusions(run).values()).most_common()
            ),
            succeeded_since=int(jobs),
            frames_since=int(frames),
        )

    def recent_failures(self, run: str, count: int = 10) -> list[Event] | None:
        """The run's newest failed attempts (events ``failed``, ``retry``, ``lost``),
        newest first, from its failure stream (one read); None when the run has no
        complete one (planned before it existed and not counted yet)."""
        pipe = self.r.pipeline(transaction=False)
        pipe.hget(self._run_key(run, "tally"), "failures_kept")
        pipe.xrevrange(self._run_key(run, "failures"), "+", "-", count=max(count, 0) or 1)
        kept, rows = pipe.execute()
        if kept != "1":
            return None
        return [event_from_fields(eid, f) for eid, f in rows[: max(count, 0)]]
