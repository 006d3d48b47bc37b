"""Read models of a run: the numbers ``farm status`` prints and the dashboard draws.

:func:`overview` (``farm status``, the dashboard's overview) reads no job's row: every
number it shows comes from the ledger's own counters, kept by its transitions
(:meth:`Ledger.run_stats`), so a cold overview of 100,000 jobs is a few reads. The
per-job rows the job table and the review page read are kept by
:class:`~farm.operator.tracker.RunTracker`.

Frames: a finished video counts the frames it has (``frames_done``); a job still to run
counts the frames it would make if nothing stops it early (``frames_expected``). When a
video stops early its follow-up job appears with the rest, so ``frames_expected`` of a
run can grow while it runs; the ETA is therefore a lower bound, and says so.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable
from typing import Any

from pydantic import BaseModel

from farm.operator.alerts import Alert, run_alerts
from farm.operator.tracker import JobRow, RunTracker, int_field
from farm.scheduler.ledger import TERMINAL_STATES, Event, GroupStats, JobState, Ledger
from farm.scheduler.priority import RunPriority
from farm.scheduler.run_config import settings_tables

#: Throughput is measured over this much recent time (or since the run started).
THROUGHPUT_WINDOW_S = 900.0


class GroupProgress(BaseModel):
    """Jobs by state and frames of one split or one ``split/sequence``."""

    name: str
    jobs: dict[str, int]
    total: int
    frames_done: int = 0
    frames_expected: int = 0
    #: Succeeded videos whose ground truth the 2D check flagged, for review.
    gt_suspect: int = 0

    @property
    def finished(self) -> int:
        return sum(self.jobs.get(s.value, 0) for s in TERMINAL_STATES)


class Throughput(BaseModel):
    window_s: float
    jobs: int
    frames: int
    jobs_per_hour: float | None
    frames_per_min: float | None


class FailureItem(BaseModel):
    job: str
    type: str  # failed (final) | retry (will run again) | lost (infrastructure)
    failure_class: str
    message: str
    ts: float
    worker: str = ""


class WorkerRow(BaseModel):
    name: str
    host: str = ""
    device: str = ""
    gpu: str = ""
    current_job: str | None = None
    heartbeat_age_s: float
    alive: bool
    started_at: float | None = None
    #: "working", "idle", "paused" (a full or read-only disk), "quarantined" (its render
    #: device failed job after job) or "silent" (no heartbeat for a lease).
    state: str = "idle"
    state_reason: str = ""
    #: Counted by the worker itself (its registry entry) since it started.
    jobs_done: int = 0
    jobs_failed: int = 0
    frames_written: int = 0
    uptime_s: float | None = None
    frames_per_min: float | None = None  # frames written over its uptime
    #: The software it renders with: farm, Blender (from its device probe), Python.
    versions: dict[str, str] = {}
    fields: dict[str, str] = {}


class RunOverview(BaseModel):
    """Everything ``farm status`` shows, as one JSON-able object (``--json``)."""

    run: str
    at: float
    total: int
    by_state: dict[str, int]
    done: bool
    frames_done: int
    frames_expected: int
    splits: list[GroupProgress]
    sequences: list[GroupProgress]
    throughput: Throughput
    eta_s: float | None
    #: Succeeded videos of the run whose ground truth the 2D check flagged (the
    #: ledger's count, :attr:`RunSummary.gt_suspect`): for review, never excluded
    #: without an operator.
    gt_suspect: int
    failed_by_class: dict[str, int]
    excluded_by_reason: dict[str, int]
    recent_failures: list[FailureItem]
    workers: list[WorkerRow]
    #: Jobs wait (queued) and no live worker is registered: nothing will happen until
    #: one is started. ``farm status`` says so instead of an ETA, and so do the
    #: dashboard and ``farm requeue``.
    nobody_working: bool = False
    #: What stops the run (:mod:`farm.operator.alerts`): queued work no alive worker can
    #: take, or nothing claimed for several leases; and workers out of work while
    #: others still take it. ``farm status``, the dashboard and ``/metrics`` show them.
    alerts: list[Alert] = []
    #: Who paused the run (``farm pause``) and since when; None while it runs.
    paused_by: str | None = None
    paused_at: float | None = None
    #: The run's priority (:class:`~farm.scheduler.priority.RunPriority`): which run's
    #: jobs free workers take first.
    priority: str = RunPriority.NORMAL.value
    #: The run's effective settings in ``--config`` layout (``[scene]``, ``[blanket]``,
    #: ``[cloth]``, ``[render]``: :func:`farm.scheduler.run_config.settings_tables`).
    settings: dict[str, dict[str, Any]] = {}


def _run_control(ledger: Ledger, run: str) -> dict[str, Any]:
    """What operators set on a run while it goes on: pause and priority."""
    p = ledger.run_paused(run)
    paused = {} if p is None else {"paused_by": p[0], "paused_at": p[1]}
    return {**paused, "priority": ledger.run_priority(run).value}


def nobody_working(by_state: dict[str, int], workers: list[WorkerRow]) -> bool:
    """Queued jobs, and no live worker that could take them."""
    return by_state.get("queued", 0) > 0 and not any(w.alive for w in workers)


def run_settings_tables(ledger: Ledger, run: str) -> dict[str, dict[str, Any]]:
    settings = ledger.get_run(run)
    return {} if settings is None else settings_tables(settings)


def _groups(rows: Iterable[JobRow], key: str) -> list[GroupProgress]:
    acc: dict[str, GroupProgress] = {}
    for row in rows:
        name = row.split if key == "split" else row.group
        g = acc.get(name)
        if g is None:
            g = acc[name] = GroupProgress(name=name, jobs={}, total=0)
        g.jobs[row.state.value] = g.jobs.get(row.state.value, 0) + 1
        g.total += 1
        done, expected = row.frames_counted
        g.frames_done += done
        g.frames_expected += expected
        if row.state is JobState.SUCCEEDED and row.gt_suspect:
            g.gt_suspect += 1
    return [acc[k] for k in sorted(acc)]


def worker_rows(ledger: Ledger, *, now: float | None = None) -> list[WorkerRow]:
    """Registered workers with the age of their last heartbeat.

    A worker counts as alive while its heartbeat is younger than a job lease: past
    that, the reaper would already hand its job to someone else.
    """
    now = ledger.server_time() if now is None else now
    out = []
    for w in ledger.workers():
        f = w.fields
        age = max(0.0, now - w.heartbeat_at)
        gpu = f.get("gpu") or f.get("gpu_index") or ""
        started = f.get("started_at")
        alive = age <= ledger.settings.lease_s
        state = f.get("state") or ("working" if w.current_job else "idle")
        if not alive:
            state = "silent"
        started_s = int(started) / 1000.0 if started and started.isdigit() else None
        uptime = max(0.0, (now if alive else w.heartbeat_at) - started_s) if started_s else None
        frames = int_field(f.get("frames_written"))
        versions = {
            k.removeprefix("version_"): v for k, v in f.items() if k.startswith("version_") and v
        }
        out.append(
            WorkerRow(
                name=w.name,
                host=f.get("host", ""),
                device=f.get("device", ""),
                gpu=gpu,
                current_job=w.current_job,
                heartbeat_age_s=round(age, 1),
                alive=alive,
                started_at=int(started) / 1000.0 if started and started.isdigit() else None,
                state=state,
                state_reason=f.get("state_reason", "") if f.get("state") else "",
                jobs_done=int_field(f.get("jobs_done")),
                jobs_failed=int_field(f.get("jobs_failed")),
                frames_written=frames,
                uptime_s=round(uptime, 1) if uptime is not None else None,
                frames_per_min=round(frames / (uptime / 60.0), 2) if uptime and frames else None,
                versions=versions,
                fields=dict(f),
            )
        )
    return out


def _failure_items(events: Iterable[Event]) -> list[FailureItem]:
    return [
        FailureItem(
            job=e.job,
            type=e.type,
            failure_class=e.fields.get("failure_class", ""),
            message=e.fields.get("message", ""),
            ts=e.ts,
            worker=e.fields.get("worker", ""),
        )
        for e in events
    ]


def _throughput(
    window: float, jobs: int, frames: int, remaining: int, done: bool
) -> tuple[Throughput, float | None]:
    """The throughput of ``jobs`` and ``frames`` finished over ``window`` seconds, and
    the ETA of the ``remaining`` frames at that rate (0 once the run is done, None while
    nothing measures it)."""
    jobs_per_hour = jobs / window * 3600.0 if jobs else None
    frames_per_min = frames / window * 60.0 if frames else None
    eta = None
    if remaining <= 0:
        eta = 0.0 if done else None
    elif frames_per_min:
        eta = remaining / (frames_per_min / 60.0)
    throughput = Throughput(
        window_s=round(window, 1),
        jobs=jobs,
        frames=frames,
        jobs_per_hour=jobs_per_hour,
        frames_per_min=frames_per_min,
    )
    return throughput, eta


def _live_fields(tracker: RunTracker, failures: int, by_state: dict[str, int]) -> dict[str, Any]:
    """What both overviews read the same way: the newest failures (the run's failure
    stream: one read), the workers, the run's settings, pause and priority."""
    ledger, run = tracker.ledger, tracker.run
    events = tracker.recent_failures(failures)
    now = ledger.server_time()  # the ledger's clock, not this host's
    workers = worker_rows(ledger, now=now)
    control = _run_control(ledger, run)
    settings = ledger.get_run(run)
    split = bool(settings is not None and settings.split)
    paused = "paused_by" in control
    alerts = run_alerts(ledger, run, by_state, workers, now=now, paused=paused, split=split)
    return {
        "recent_failures": _failure_items(events),
        "workers": workers,
        "nobody_working": nobody_working(by_state, workers),
        "alerts": alerts,
        "settings": {} if settings is None else settings_tables(settings),
        **control,
    }


def overview(tracker: RunTracker, *, failures: int = 10) -> RunOverview:
    """The run's progress, throughput, ETA, failures and workers, right now.

    From the ledger's counters (:meth:`Ledger.run_stats`), the run's failure stream and
    the worker registry: a few reads whatever the run's size, and the tracker's rows are
    neither read nor refreshed (the job table and the review page use those). The same
    numbers as :func:`overview_by_scan`, which reads every job."""
    ledger, run = tracker.ledger, tracker.run
    st = ledger.run_stats(run, window_s=THROUGHPUT_WINDOW_S)
    now = st.at
    # A finished run's window ends at its last job, so its throughput stays put.
    window = max(st.until - st.since, 1e-3)
    remaining = st.frames_expected - st.frames_done
    throughput, eta = _throughput(window, st.succeeded_since, st.frames_since, remaining, st.done)
    return RunOverview(
        run=run,
        at=now,
        total=st.total,
        by_state=st.by_state,
        done=st.done,
        frames_done=st.frames_done,
        frames_expected=st.frames_expected,
        splits=_stat_groups(st.groups, by_split=True),
        sequences=_stat_groups(st.groups, by_split=False),
        throughput=throughput,
        eta_s=eta,
        gt_suspect=st.gt_suspect,
        failed_by_class=st.failed_by_class,
        excluded_by_reason=st.excluded_by_reason,
        **_live_fields(tracker, failures, st.by_state),
    )


def _stat_groups(groups: dict[str, GroupStats], *, by_split: bool) -> list[GroupProgress]:
    acc: dict[str, GroupProgress] = {}
    for group, g in groups.items():
        name = group.split("/", 1)[0] if by_split else group
        p = acc.get(name)
        if p is None:
            p = acc[name] = GroupProgress(name=name, jobs={}, total=0)
        for state, n in g.jobs.items():
            p.jobs[state] = p.jobs.get(state, 0) + n
            p.total += n
        p.frames_done += g.frames_done
        p.frames_expected += g.frames_expected
        p.gt_suspect += g.gt_suspect
    return [acc[k] for k in sorted(acc)]


def overview_by_scan(tracker: RunTracker, *, failures: int = 10) -> RunOverview:
    """:func:`overview` computed from every job's row (the tracker's full read and
    the history scanned back for failures), as it was before the ledger kept the
    counters: the reference the counters are tested against, and the bench's "before"."""
    ledger, run = tracker.ledger, tracker.run
    rows = tracker.refresh()
    now = ledger.server_time()
    summary = ledger.summary(run)
    frames_done = frames_expected = remaining = 0
    failed_by_class: Counter[str] = Counter()
    excluded_by_reason: Counter[str] = Counter()
    for row in rows.values():
        done, expected = row.frames_counted
        frames_done += done
        frames_expected += expected
        if row.state in (JobState.PLANNED, JobState.QUEUED, JobState.RUNNING):
            remaining += expected - done
        elif row.state is JobState.FAILED:
            failed_by_class[row.failure_class or "unknown"] += 1
        elif row.state is JobState.EXCLUDED:
            excluded_by_reason[row.exclude_reason or "unknown"] += 1

    until = now
    if summary.done:
        until = min(now, max((r.entered_at for r in rows.values()), default=now))
    created = ledger.run_created_at(run) or until - THROUGHPUT_WINDOW_S
    since = max(until - THROUGHPUT_WINDOW_S, created)
    window = max(until - since, 1e-3)
    recent = [
        r for r in rows.values() if r.state is JobState.SUCCEEDED and since <= r.entered_at <= until
    ]
    recent_frames = sum(r.frames_done for r in recent)
    throughput, eta = _throughput(window, len(recent), recent_frames, remaining, summary.done)

    return RunOverview(
        run=run,
        at=now,
        total=summary.total,
        by_state=summary.by_state,
        done=summary.done,
        frames_done=frames_done,
        frames_expected=frames_expected,
        splits=_groups(rows.values(), "split"),
        sequences=_groups(rows.values(), "sequence"),
        throughput=throughput,
        eta_s=eta,
        gt_suspect=summary.gt_suspect,
        failed_by_class=dict(failed_by_class.most_common()),
        excluded_by_reason=dict(excluded_by_reason.most_common()),
        **_live_fields(tracker, failures, summary.by_state),
    )


def several_runs(runs: list[str], what: str = "several runs") -> str:
    """The one message of every command that needs ``--run`` and was not given it."""
    return f"{what}: give --run NAME (runs: {', '.join(runs)})"


def pick_run(ledger: Ledger, run: str | None) -> str:
    """The run an operator means: the one named, or the only one in the ledger."""
    runs = ledger.runs()
    if run is not None:
        if run not in runs:
            raise LookupError(
                f"no run {run!r} in the ledger; runs: {', '.join(runs) if runs else '(none)'}"
            )
        return run
    if not runs:
        raise LookupError(
            "the ledger has no runs yet (submit one with `farm run` or `farm submit`). If it"
            " had runs and was wiped or restarted empty, their videos are still in their"
            " output roots: submitting a run again reuses them"
            " (`farm submit ... --take-over-output-root`)"
        )
    if len(runs) > 1:
        raise LookupError(several_runs(runs))
    return runs[0]


def format_duration(seconds: float | None) -> str:
    """``1 d 2 h``, ``3 h 04 min``, ``5 min 06 s``, ``7 s``; ``-`` when unknown."""
    if seconds is None:
        return "-"
    s = int(round(seconds))
    d, s = divmod(s, 86400)
    h, s = divmod(s, 3600)
    m, s = divmod(s, 60)
    if d:
        return f"{d} d {h} h"
    if h:
        return f"{h} h {m:02d} min"
    if m:
        return f"{m} min {s:02d} s"
    return f"{s} s"
