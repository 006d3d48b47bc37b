"""Prometheus metrics of the farm, read from the ledger when they are scraped.

:class:`FarmCollector` counts nothing in this process: every scrape reads the ledger
(the attempt and timing figures through an incremental, rate-limited scan of each run),
so there are no global metric objects to keep in step with it. The dashboard serves it
at ``/metrics``; the metric names and what a scrape reads: ARCHITECTURE.md, "Metrics".
"""

from __future__ import annotations

import bisect
import json
import math
import threading
import time
from array import array
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field

from prometheus_client.core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    HistogramMetricFamily,
    Metric,
)
from prometheus_client.utils import floatToGoString

from farm.broker.transport import DROP_REASONS
from farm.contract import StageTimings
from farm.operator.alerts import ALERT_KINDS, run_alerts
from farm.operator.tracker import RunTracker
from farm.operator.views import WorkerRow, worker_rows
from farm.scheduler.ledger import JobState, Ledger

#: The least time between two scans of one run's attempts and timings (seconds).
SCAN_INTERVAL_S = 15.0
#: Jobs re-read per pipeline in a scan.
SCAN_CHUNK = 2000
#: Upper bounds of the stage histogram's buckets (seconds): a tiny test job's stages
#: take well under a second, a 3DPW video's render an hour.
STAGE_BUCKETS: tuple[float, ...] = (
    0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120, 300, 600, 1200, 1800, 3600, 7200,
)  # fmt: skip
#: Timings that are not a stage: the CPU seconds (``*_cpu_s``) measure their stages.
NOT_STAGES = frozenset(n for n in StageTimings.model_fields if n.endswith("_cpu_s"))
#: Stages always exposed (zero observations included), from the worker's StageTimings.
STAGES: tuple[str, ...] = tuple(
    n.removesuffix("_s") for n in StageTimings.model_fields if n not in NOT_STAGES
)
#: Worker states, as :func:`~farm.operator.views.worker_rows` names them.
WORKER_STATES = ("working", "idle", "paused", "quarantined", "silent")


class _Histogram:
    """Counts per bucket (not cumulative; the last is +Inf) and the sum, of one stage."""

    __slots__ = ("counts", "total")

    def __init__(self) -> None:
        self.counts = [0] * (len(STAGE_BUCKETS) + 1)
        self.total = 0.0

    def add(self, value: float, sign: int) -> None:
        self.counts[bisect.bisect_left(STAGE_BUCKETS, value)] += sign
        self.total = self.total + sign * value if self.count else 0.0  # no drift at zero

    def buckets(self) -> list[tuple[str, float]]:
        out, running = [], 0
        for le, n in zip((*STAGE_BUCKETS, math.inf), self.counts, strict=True):
            running += n
            out.append((floatToGoString(le), running))
        return out

    @property
    def count(self) -> int:
        return sum(self.counts)


#: A job's finished attempts as (((outcome, failure class), count), ...), sorted. One
#: shared tuple per distinct history: most jobs of a run have the same one.
Attempts = tuple[tuple[tuple[str, str], int], ...]


@dataclass(slots=True)
class _Job:
    """What one job contributes to its run's figures, as read at the last scan."""

    entered: float  # when it entered its state (the index's score): moves with every change
    attempts: Attempts
    stages: array[float] | None  # its timings while succeeded (NaN: none for that stage)


@dataclass
class _RunScan:
    """One run's attempts by outcome and class and its stage histograms, kept up to date
    job by job (see the module docstring): a few hundred bytes per job."""

    run: str
    jobs: dict[str, _Job] = field(default_factory=dict)
    attempts: Counter[tuple[str, str]] = field(default_factory=Counter)
    stage_names: list[str] = field(default_factory=lambda: list(STAGES))
    stages: dict[str, _Histogram] = field(default_factory=lambda: {s: _Histogram() for s in STAGES})
    last_event: str | None = None
    scanned_at: float | None = None  # time.monotonic() of the last scan
    duration_s: float = 0.0
    _histories: dict[Attempts, Attempts] = field(default_factory=dict)

    def due(self, ledger: Ledger, interval_s: float) -> str | None:
        """The run's newest event id when a scan is due (its history moved, and the last
        scan is ``interval_s`` old), else None."""
        if self.scanned_at is not None and time.monotonic() - self.scanned_at < interval_s:
            return None
        newest = ledger.last_event_id(self.run) or "0-0"
        if self.scanned_at is not None and newest == self.last_event:
            return None
        return newest

    def scan(self, ledger: Ledger, newest: str) -> None:
        t0 = time.monotonic()
        members: dict[str, float] = {}
        for st in JobState:
            members.update(ledger.state_members(self.run, st))
        for gone in set(self.jobs) - set(members):
            self._apply(gone, None)
        stale = [
            i for i, ts in members.items() if (j := self.jobs.get(i)) is None or j.entered != ts
        ]
        for start in range(0, len(stale), SCAN_CHUNK):
            chunk = stale[start : start + SCAN_CHUNK]
            for job_id, (state, timings, attempts) in zip(
                chunk, _read_jobs(ledger, chunk), strict=True
            ):
                if state is None:  # gone since the index was read
                    self._apply(job_id, None)
                    continue
                stages = self._stage_row(timings) if state == JobState.SUCCEEDED.value else None
                self._apply(job_id, _Job(members[job_id], self._history(attempts), stages))
        self.last_event = newest
        self.scanned_at = time.monotonic()
        self.duration_s = self.scanned_at - t0

    def _history(self, records: Iterable[str]) -> Attempts:
        h = tuple(sorted(_finished(records).items()))
        return self._histories.setdefault(h, h)

    def _stage_row(self, timings: str | None) -> array[float] | None:
        values = _stages(timings)
        if not values:
            return None
        for name in values:
            if name not in self.stages:  # a stage the worker's timings gained
                self.stage_names.append(name)
                self.stages[name] = _Histogram()
        return array("d", (values.get(n, math.nan) for n in self.stage_names))

    def _apply(self, job_id: str, new: _Job | None) -> None:
        old = self.jobs.pop(job_id, None)
        if old is not None:
            self.attempts.subtract(dict(old.attempts))
            for name, v in zip(self.stage_names, old.stages or (), strict=False):
                if not math.isnan(v):
                    self.stages[name].add(v, -1)
        if new is not None:
            self.jobs[job_id] = new
            self.attempts.update(dict(new.attempts))
            for name, v in zip(self.stage_names, new.stages or (), strict=False):
                if not math.isnan(v):
                    self.stages[name].add(v, +1)


def _read_jobs(ledger: Ledger, ids: list[str]) -> list[tuple[str | None, str | None, list[str]]]:
    """(state, timings JSON, attempt records) of each job, in one round trip. The keys
    are the ledger's (``<prefix>:job:<id>`` and its ``:attempts`` list, see
    :mod:`farm.scheduler.ledger`): it has no batched read of attempt lists."""
    pipe = ledger.r.pipeline(transaction=False)
    for job_id in ids:
        key = f"{ledger.p}:job:{job_id}"
        pipe.hmget(key, ["state", "timings"])
        pipe.lrange(key + ":attempts", 0, -1)
    raw = pipe.execute()
    return [(raw[i][0], raw[i][1], raw[i + 1]) for i in range(0, len(raw), 2)]


def _finished(records: Iterable[str]) -> Counter[tuple[str, str]]:
    """Finished attempts by (outcome, failure class); the open one is not counted yet."""
    out: Counter[tuple[str, str]] = Counter()
    for raw in records:
        try:
            a = json.loads(raw)
        except ValueError:
            continue
        if not a.get("ended_at") or not a.get("outcome"):
            continue
        out[(str(a["outcome"]), str(a.get("failure_class") or ""))] += 1
    return out


def _stages(timings: str | None) -> dict[str, float]:
    """A job's stage timings (``settle_s`` -> ``settle``), numbers only."""
    if not timings:
        return {}
    try:
        raw = json.loads(timings)
    except ValueError:
        return {}
    if not isinstance(raw, dict):
        return {}
    return {
        k.removesuffix("_s"): float(v)
        for k, v in raw.items()
        if k.endswith("_s") and k not in NOT_STAGES
        and isinstance(v, int | float) and not isinstance(v, bool)
        and math.isfinite(v) and v >= 0
    }  # fmt: skip


class FarmCollector:
    """The farm's metrics for ``prometheus_client``, read from the ledger at each scrape.

    ``ledger`` is called on each scrape (the dashboard's connection can be replaced
    when a local run's Redis goes away); ``tracker`` gives a run's
    :class:`~farm.operator.tracker.RunTracker` (the dashboard's own, so the pages and the
    metrics share one cache); without it the collector keeps trackers of its own.
    Register it on a ``CollectorRegistry``; a ledger that does not answer raises the
    client's error out of :meth:`collect`.
    """

    def __init__(
        self,
        ledger: Callable[[], Ledger],
        tracker: Callable[[str], RunTracker] | None = None,
        *,
        scan_interval_s: float = SCAN_INTERVAL_S,
    ):
        self._ledger = ledger
        self._tracker = tracker
        self.scan_interval_s = scan_interval_s
        self._own_trackers: dict[str, RunTracker] = {}
        self._scans: dict[str, _RunScan] = {}
        self._scans_of: Ledger | None = None
        self._lock = threading.Lock()

    def describe(self) -> Iterator[Metric]:
        """The families, without samples (what a registry checks names with)."""
        return iter(_Families().all())

    def collect(self) -> Iterator[Metric]:
        with self._lock:
            fams = self._read(self._ledger())
        return iter(fams.all())

    def _tracker_of(self, ledger: Ledger, run: str) -> RunTracker:
        if self._tracker is not None:
            return self._tracker(run)
        t = self._own_trackers.get(run)
        if t is None or t.ledger is not ledger:
            t = self._own_trackers[run] = RunTracker(ledger, run)
        return t

    @staticmethod
    def _alerts(
        f: _Families,
        ledger: Ledger,
        run: str,
        by_state: dict[str, int],
        workers: list[WorkerRow],
        now: float,
    ) -> None:
        """The run's alerts (:func:`~farm.operator.alerts.run_alerts`): stalled stages
        (each of the run's stages, 0 or 1) and alerts by kind (every kind, 0 included)."""
        settings = ledger.get_run(run)
        split = bool(settings is not None and settings.split)
        alerts = run_alerts(ledger, run, by_state, workers, now=now, split=split)
        stalled = {a.stage for a in alerts if a.stalled}
        stages = ("simulate", "render") if split else ("all",)
        for stage in (*stages, *sorted(stalled - set(stages))):
            f.run_stalled.add_metric([run, stage], 1 if stage in stalled else 0)
        kinds = Counter(a.kind for a in alerts)
        for kind in (*ALERT_KINDS, *sorted(set(kinds) - set(ALERT_KINDS))):
            f.alerts.add_metric([run, kind], kinds.get(kind, 0))

    def _read(self, ledger: Ledger) -> _Families:
        if ledger is not self._scans_of:  # another connection: read everything again
            self._scans, self._scans_of = {}, ledger
        f = _Families()
        runs = ledger.runs()
        for gone in set(self._scans) - set(runs):
            del self._scans[gone]
        now = ledger.server_time()  # the ledger's clock, not this host's
        workers = worker_rows(ledger, now=now)
        for run in runs:
            summary = ledger.summary(run)
            f.run_jobs.add_metric([run], summary.total)
            for state, n in summary.by_state.items():
                f.jobs.add_metric([run, state], n)
            f.run_done.add_metric([run], 1 if summary.done else 0)
            f.gt_suspect.add_metric([run], summary.gt_suspect)
            self._alerts(f, ledger, run, summary.by_state, workers, now)

            written = rendering = expected = 0
            failed: Counter[str] = Counter()
            for row in self._tracker_of(ledger, run).refresh().values():
                if row.state is JobState.SUCCEEDED:
                    written += row.frames_done
                elif row.state is JobState.RUNNING:
                    rendering += row.frames_done
                elif row.state is JobState.FAILED:
                    failed[row.failure_class or "unknown"] += 1
                expected += row.frames_counted[1]
            f.frames_written.add_metric([run], written)
            f.frames_rendering.add_metric([run], rendering)
            f.frames_expected.add_metric([run], expected)
            for cls, n in sorted(failed.items()):
                f.failed_jobs.add_metric([run, cls], n)

            scan = self._scans.get(run)
            if scan is None:
                scan = self._scans[run] = _RunScan(run)
            newest = scan.due(ledger, self.scan_interval_s)
            if newest is not None:
                scan.scan(ledger, newest)
            for (outcome, cls), n in sorted(scan.attempts.items()):
                if n > 0:
                    f.attempts.add_metric([run, outcome, cls], n)
            for stage, h in scan.stages.items():
                f.stages.add_metric([run, stage], h.buckets(), h.total)
            f.scan_age.add_metric([run], time.monotonic() - (scan.scanned_at or 0.0))
            f.scan_seconds.add_metric([run], scan.duration_s)

        by_state = Counter(w.state for w in workers)
        f.workers_alive.add_metric([], sum(1 for w in workers if w.alive))
        for state in (*WORKER_STATES, *sorted(set(by_state) - set(WORKER_STATES))):
            f.workers.add_metric([state], by_state.get(state, 0))
        for w in workers:
            f.worker_state.add_metric([w.name, w.host, w.state], 1)
        dropped = ledger.broker_dropped()
        for reason in (*DROP_REASONS, *sorted(set(dropped) - set(DROP_REASONS))):
            f.broker_dropped.add_metric([reason], dropped.get(reason, 0))
        f.ledger_up.add_metric([], 1)
        return f


class _Families:
    """Every family one scrape answers, empty until filled."""

    def __init__(self) -> None:
        g, c = GaugeMetricFamily, CounterMetricFamily
        self.ledger_up = g("farm_ledger_up", "1 when the ledger answered this scrape.")
        self.run_jobs = g("farm_run_jobs", "Jobs of the run.", labels=["run"])
        self.jobs = g("farm_jobs", "Jobs of the run by state.", labels=["run", "state"])
        self.run_done = g("farm_run_done", "1 when every job is terminal.", labels=["run"])
        self.gt_suspect = g(
            "farm_gt_suspect_jobs",
            "Succeeded videos whose ground truth the 2D check flagged.",
            labels=["run"],
        )
        self.failed_jobs = g(
            "farm_failed_jobs", "Failed jobs by failure class.", labels=["run", "failure_class"]
        )
        self.frames_written = g(
            "farm_frames_written", "Frames of the run's succeeded videos.", labels=["run"]
        )
        self.frames_rendering = g(
            "farm_frames_rendering", "Frames the running jobs have made so far.", labels=["run"]
        )
        self.frames_expected = g(
            "farm_frames_expected",
            "Frames the run will deliver if no video stops early.",
            labels=["run"],
        )
        self.attempts = c(
            "farm_attempts",
            "Finished attempts by outcome and failure class.",
            labels=["run", "outcome", "failure_class"],
        )
        self.stages = HistogramMetricFamily(
            "farm_stage_seconds",
            "Stage timings of the succeeded jobs (seconds).",
            labels=["run", "stage"],
        )
        self.run_stalled = g(
            "farm_run_stalled",
            "1 while queued jobs of the stage cannot go on: no alive worker can take them, or"
            " nothing was claimed for several leases (stage any).",
            labels=["run", "stage"],
        )
        self.alerts = g(
            "farm_alerts",
            "The run's alerts by kind (farm status lists them).",
            labels=["run", "kind"],
        )
        self.workers_alive = g(
            "farm_workers_alive", "Registered workers with a heartbeat younger than a lease."
        )
        self.workers = g("farm_workers", "Registered workers by state.", labels=["state"])
        self.worker_state = g(
            "farm_worker_state", "1 per registered worker.", labels=["worker", "host", "state"]
        )
        self.scan_age = g(
            "farm_metrics_scan_age_seconds",
            "Age of the attempt and stage figures (read at most every scan interval).",
            labels=["run"],
        )
        self.scan_seconds = g(
            "farm_metrics_scan_seconds",
            "How long the last read of the attempt and stage figures took.",
            labels=["run"],
        )

        self.broker_dropped = c(
            "farm_broker_messages_dropped",
            "Corrupt broker entries the workers dropped (not JSON, not a message"
            " envelope, a body its encoding cannot decode), by reason.",
            labels=["reason"],
        )

    def all(self) -> list[Metric]:
        return list(vars(self).values())


def ledger_down() -> Iterator[Metric]:
    """What a scrape answers when the ledger does not: ``farm_ledger_up 0``."""
    g = GaugeMetricFamily("farm_ledger_up", "1 when the ledger answered this scrape.")
    g.add_metric([], 0)
    yield g
