"""Alerts of a run that stopped making progress: the one stall check every surface uses.

A run is *stalled* when work of a stage (``simulate``, ``render``, or ``all``: combined
jobs) is queued and no alive worker can take it: none alive serves that stage
(``no_workers``), or every one that does is quarantined (``quarantined``), paused on a
full or read-only disk (``disk_paused``), draining or stopping (``draining``), or a mix
of those (``stalled``). It is stalled too when nothing was claimed for
:data:`STALL_AFTER_LEASES` leases while claimable work is queued and nothing runs
(``idle_with_queue``: a stuck consumer, a lost broker message). Workers that cannot take
work while others still do raise a warning of their own kind, not a stall.

:func:`stall_alerts` is the pure check over worker rows; :func:`run_alerts` reads what
it needs from the ledger. ``farm status``, the dashboard's overview and ``/metrics`` all
show what :func:`run_alerts` returns.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Protocol

from pydantic import BaseModel

from farm.broker.queues import serves
from farm.scheduler.ledger import JobState, Ledger
from farm.scheduler.plan import is_simulation

#: Nothing claimed for this many leases while claimable work waits: ``idle_with_queue``.
STALL_AFTER_LEASES = 3.0
#: Worker states (the registry's ``state``) in which a worker takes no job, and the
#: alert kind each one gives.
UNAVAILABLE: dict[str, str] = {
    "quarantined": "quarantined",
    "paused": "disk_paused",
    "draining": "draining",
    "stopping": "draining",
}
#: Every alert kind (the metrics expose each, zero included).
ALERT_KINDS = (
    "stalled",
    "no_workers",
    "quarantined",
    "disk_paused",
    "draining",
    "idle_with_queue",
)
#: Job stages as alerts name them: a combined job is ``all``.
STAGES = ("simulate", "render", "all")


class Alert(BaseModel):
    """One thing an operator must look at, as ``farm status --json`` lists it."""

    kind: str
    #: ``critical`` when the run is stalled, ``warning`` when it still moves.
    severity: str
    #: True when work of ``stage`` cannot go on until someone acts.
    stalled: bool
    #: The job stage it is about (``simulate``, ``render``, ``all``), or ``any``.
    stage: str
    message: str
    workers: list[str] = []
    #: Since when (seconds since the epoch), when the ledger tells; else None.
    since: float | None = None


class WorkerLike(Protocol):
    """What the check reads of a worker (:class:`~farm.operator.views.WorkerRow`)."""

    name: str
    alive: bool
    state: str
    state_reason: str
    heartbeat_age_s: float
    fields: dict[str, str]


def worker_stages(w: WorkerLike) -> str:
    """The stages a worker takes (``farm worker --stages``; ``all`` when unrecorded)."""
    return w.fields.get("stages") or "all"


def _state_since(w: WorkerLike) -> float | None:
    raw = w.fields.get("state_since", "")
    return int(raw) / 1000.0 if raw.isdigit() else None


def _names(workers: Iterable[WorkerLike], *, reasons: bool = False) -> str:
    parts = []
    for w in workers:
        why = f" ({w.state}: {w.state_reason})" if reasons and w.state_reason else ""
        parts.append(f"{w.name}{why}" if why else f"{w.name} ({w.state})" if reasons else w.name)
    return ", ".join(parts)


def _jobs(stage: str, n: int) -> str:
    what = "combined" if stage == "all" else stage
    return f"{n} queued {what} job{'s' if n != 1 else ''}"


def _stage_alert(
    stage: str, queued: int, workers: Sequence[WorkerLike], now: float, lease_s: float
) -> Alert | None:
    """The alert of one stage with ``queued`` jobs waiting, or None when some alive
    worker can take them."""
    takers = [w for w in workers if serves(worker_stages(w), stage)]
    alive = [w for w in takers if w.alive]
    able = [w for w in alive if w.state not in UNAVAILABLE]
    out = [w for w in alive if w.state in UNAVAILABLE]
    if not alive:
        dead = [w for w in takers if not w.alive]
        others = [w for w in workers if w.alive]
        msg = f"{_jobs(stage, queued)} and no live worker takes them"
        if dead:
            msg += f"; silent: {_names(dead)}"
        if others:
            msg += "; alive for other stages: " + ", ".join(
                f"{w.name} (--stages {worker_stages(w)})" for w in others
            )
        last = [now - w.heartbeat_age_s + lease_s for w in dead]
        return Alert(
            kind="no_workers",
            severity="critical",
            stalled=True,
            stage=stage,
            message=msg,
            workers=[w.name for w in dead],
            since=max(last) if last else None,
        )
    kinds = {UNAVAILABLE[w.state] for w in out}
    if able:
        if not out:
            return None
        kind = kinds.pop() if len(kinds) == 1 else "stalled"
        return Alert(
            kind=kind,
            severity="warning",
            stalled=False,
            stage=stage,
            message=f"{stage} workers out of work: {_names(out, reasons=True)};"
            f" {len(able)} of {len(alive)} still take {stage} jobs",
            workers=[w.name for w in out],
            since=max((s for w in out if (s := _state_since(w)) is not None), default=None),
        )
    kind = kinds.pop() if len(kinds) == 1 else "stalled"
    who = "the only worker that takes" if len(out) == 1 else f"all {len(out)} workers that take"
    return Alert(
        kind=kind,
        severity="critical",
        stalled=True,
        stage=stage,
        message=f"{_jobs(stage, queued)} and {who} them cannot: {_names(out, reasons=True)}",
        workers=[w.name for w in out],
        since=max((s for w in out if (s := _state_since(w)) is not None), default=None),
    )


def stall_alerts(
    queued_by_stage: Mapping[str, int],
    workers: Sequence[WorkerLike],
    *,
    now: float,
    lease_s: float,
    running: int = 0,
    claimable: int | None = None,
    last_claim_at: float | None = None,
    queued_since: float | None = None,
) -> list[Alert]:
    """The alerts of a run from its queued jobs per stage and the registry's workers.

    ``claimable``: queued jobs not waiting out a retry back-off (all of them when
    None); ``last_claim_at``: the run's newest claim; ``queued_since``: since when jobs
    wait in the queue (its oldest). The idle check needs both times: without them it
    is not made."""
    alerts = [
        a
        for stage in STAGES
        if (n := queued_by_stage.get(stage, 0)) > 0
        and (a := _stage_alert(stage, n, workers, now, lease_s)) is not None
    ]
    queued = sum(queued_by_stage.values())
    claimable = queued if claimable is None else claimable
    if any(a.stalled for a in alerts) or running or claimable <= 0:
        return alerts
    if last_claim_at is None and queued_since is None:
        return alerts
    since = max(t for t in (last_claim_at, queued_since) if t is not None)
    idle_s = now - since
    if idle_s >= STALL_AFTER_LEASES * lease_s:
        able = [w for w in workers if w.alive and w.state not in UNAVAILABLE]
        last = "nothing claimed yet" if last_claim_at is None else "nothing claimed"
        alerts.append(
            Alert(
                kind="idle_with_queue",
                severity="critical",
                stalled=True,
                stage="any",
                message=f"{claimable} queued job{'s' if claimable != 1 else ''} and"
                f" {last} for {idle_s:.0f} s ({STALL_AFTER_LEASES:g} leases) although"
                f" {len(able)} worker{'s' if len(able) != 1 else ''} could take them"
                + (f": {_names(able)}" if able else ""),
                workers=[w.name for w in able],
                since=since,
            )
        )
    return alerts


def stalled_stages(alerts: Iterable[Alert]) -> set[str]:
    return {a.stage for a in alerts if a.stalled}


def queued_by_stage(ledger: Ledger, run: str, queued: int, *, split: bool) -> dict[str, int]:
    """Queued jobs per stage: a combined run's are all ``all`` (no read); a split run's
    queue is read to tell simulations from renders."""
    if queued <= 0:
        return {}
    if not split:
        return {"all": queued}
    out = {"simulate": 0, "render": 0}
    for job_id, _ in ledger.state_members(run, JobState.QUEUED):
        out["simulate" if is_simulation(job_id) else "render"] += 1
    return out


def run_alerts(
    ledger: Ledger,
    run: str,
    by_state: Mapping[str, int],
    workers: Sequence[WorkerLike],
    *,
    now: float,
    paused: bool | None = None,
    split: bool | None = None,
) -> list[Alert]:
    """The run's alerts (:func:`stall_alerts`) from the ledger. A run an operator
    paused, or one with nothing queued, has none: it waits on purpose, or for nobody.
    ``paused`` and ``split`` are read from the ledger unless the caller knows them."""
    queued = by_state.get(JobState.QUEUED.value, 0)
    if queued <= 0:
        return []
    if paused is None:
        paused = ledger.run_paused(run) is not None
    if paused:
        return []
    if split is None:
        settings = ledger.get_run(run)
        split = bool(settings is not None and settings.split)
    able = [w for w in workers if w.alive and w.state not in UNAVAILABLE]
    healthy = all(w.state not in UNAVAILABLE for w in workers if w.alive)
    if split and healthy and all(any(serves(worker_stages(w), st) for w in able)
                                 for st in ("simulate", "render")):  # fmt: skip
        # Every stage has a taker and no worker is out: no stage can be stalled, so the
        # queue of a big split run is not read (the idle check needs its total only).
        per_stage = {"render": queued}
    else:
        per_stage = queued_by_stage(ledger, run, queued, split=split)
    running = by_state.get(JobState.RUNNING.value, 0)
    lease_s = ledger.settings.lease_s
    alerts = stall_alerts(per_stage, workers, now=now, lease_s=lease_s, running=1)
    if running or any(a.stalled for a in alerts):
        return alerts
    # Idle with a queue: only worth its reads when nothing runs.
    members = ledger.state_members(run, JobState.QUEUED)
    waiting = ledger.waiting_retries([i for i, _ in members])
    claimable = len(members) - len(waiting)
    queued_since = min((ts for i, ts in members if i not in waiting), default=None)
    claims = ledger.recent_events(run, count=1, types=["claimed"])
    last_claim = claims[0].ts if claims else None
    return stall_alerts(
        per_stage,
        workers,
        now=now,
        lease_s=lease_s,
        claimable=claimable,
        last_claim_at=last_claim,
        queued_since=queued_since,
    )
