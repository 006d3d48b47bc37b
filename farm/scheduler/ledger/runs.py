"""A run's settings and its operator controls: pause, priority, routes."""

from __future__ import annotations

import json
from collections.abc import Mapping

from farm.broker.queues import stage_queue
from farm.contract import JobSpec
from farm.scheduler.ledger.base import LedgerBase, broker_priority_of
from farm.scheduler.ledger.records import JobState, LedgerError
from farm.scheduler.plan import ROOT_FIELDS, RunSettings, is_simulation
from farm.scheduler.priority import RunPriority

#: The states of a run's unfinished jobs: those a relocation points at the new roots.
UNFINISHED = (JobState.PLANNED, JobState.QUEUED, JobState.RUNNING, JobState.FAILED)


def _flat(d: Mapping[str, object], prefix: str = "") -> dict[str, object]:
    """A settings dict as dotted keys (``profile.max_samples``)."""
    out: dict[str, object] = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def settings_changes(old: RunSettings, new: RunSettings) -> list[tuple[str, object, object]]:
    """(key, old, new) of each setting that differs, the roots left out."""
    a, b = _flat(old.comparable()), _flat(new.comparable())
    missing = object()
    return [
        (k, a.get(k, missing), b.get(k, missing))
        for k in sorted(set(a) | set(b))
        if a.get(k, missing) != b.get(k, missing)
    ]


def settings_conflict(old: RunSettings, new: RunSettings, *, shown: int = 6) -> str:
    """The refusal of a re-submission with other settings: a few lines, the keys that
    differ (old -> new) and the way out."""
    changes = settings_changes(old, new)
    lines = [
        f"run {new.name!r} already exists with other settings"
        f" ({len(changes)} differ{'s' if len(changes) == 1 else ''}, recorded -> new):"
    ]
    for key, a, b in changes[:shown]:
        lines.append(f"  {key}: {json.dumps(a, default=str)} -> {json.dumps(b, default=str)}")
    if len(changes) > shown:
        lines.append(f"  ... and {len(changes) - shown} more")
    lines.append(
        "resume it with its own settings, or use another --run name (and another --out if"
        " it renders the same videos: runs never share them)"
    )
    return "\n".join(lines)


class RunsMixin(LedgerBase):
    """A run's settings and its operator controls: pause, priority, routes."""

    def create_run(self, run: RunSettings, *, who: str = "") -> bool:
        """Record a run's settings once (and ``who`` submitted it, ``created_by``).
        Returns True if it is new.

        Re-submitting with the same settings is a no-op; with different settings it is
        refused, since the jobs already planned would not match the new ones. The roots
        (dataset, SMPL folder) are not part of a run's identity: a re-submission with
        other roots is a relocation (:meth:`relocate_run`, the submitter's part).
        """
        key = self._run_key(run.name)
        payload = run.model_dump_json()
        created = self.r.hsetnx(key, "settings", payload)
        if created:
            self.r.hset(
                key,
                mapping={
                    "name": run.name,
                    "created_at": self.now_ms(),
                    "created_by": who,
                    "stages": "split" if run.split else "combined",
                },
            )
            self.r.sadd(f"{self.p}:runs", run.name)
            return True
        existing = RunSettings.model_validate_json(self.r.hget(key, "settings"))
        if existing.comparable() != run.comparable():
            raise LedgerError(settings_conflict(existing, run))
        return False

    def relocate_run(self, run: RunSettings, *, who: str = "") -> list[str]:
        """Point an existing run and its unfinished jobs (planned, queued, running,
        failed) at ``run``'s dataset root and SMPL folder; returns the ids of the jobs
        rewritten. A running job keeps what it started with; its retry reads the new
        spec. The relocation is recorded on the run (``relocated_at``, ``_by``,
        ``_from``: the roots before)."""
        key = self._run_key(run.name)
        raw = self.r.hget(key, "settings")
        if raw is None:
            raise LookupError(f"no run {run.name!r}")
        existing = RunSettings.model_validate_json(raw)
        if existing.comparable() != run.comparable():
            raise LedgerError(settings_conflict(existing, run))
        roots = {f: getattr(run, f) for f in ROOT_FIELDS}
        moved = existing.model_copy(update=roots)
        members = self.states_members(run.name, UNFINISHED)  # type: ignore[attr-defined]
        ids = [i for st in UNFINISHED for i, _ in members[st]]
        rewritten: list[str] = []
        pipe = self.r.pipeline(transaction=False)
        for i in range(0, len(ids), 1000):
            chunk = ids[i : i + 1000]
            for job_id in chunk:
                pipe.hget(self._job_key(job_id), "spec")
            for job_id, raw_spec in zip(chunk, pipe.execute(), strict=True):
                if raw_spec:
                    spec = JobSpec.model_validate_json(raw_spec).model_copy(update=roots)
                    pipe.hset(self._job_key(job_id), "spec", spec.model_dump_json())
                    rewritten.append(job_id)
            pipe.execute()
        before = {f: str(getattr(existing, f)) for f in ROOT_FIELDS}
        pipe.hset(
            key,
            mapping={
                "settings": moved.model_dump_json(),
                "relocated_at": self.now_ms(),
                "relocated_by": who,
                "relocated_from": json.dumps(before),
            },
        )
        pipe.execute()
        return rewritten

    def get_run(self, name: str) -> RunSettings | None:
        raw = self.r.hget(self._run_key(name), "settings")
        return RunSettings.model_validate_json(raw) if raw else None

    def runs(self) -> list[str]:
        return sorted(self.r.smembers(f"{self.p}:runs"))

    def run_created_at(self, run: str) -> float | None:
        v = self.r.hget(self._run_key(run), "created_at")
        return int(v) / 1000.0 if v else None

    def run_created_by(self, run: str) -> str:
        """Who submitted the run ('' where that was not recorded)."""
        return self.r.hget(self._run_key(run), "created_by") or ""

    def _ctl_key(self, run: str) -> str:
        """The run's operator-only control hash (pause flags). Apart from the run's own
        hash, which workers write as jobs finish, so that Redis ACLs can give workers
        read-only access to it (a worker's password cannot pause a run)."""
        return f"{self.p}:ctl:run:{run}"

    def _exclusions_key(self, run: str) -> str:
        """The run's exclusions (job id -> the operator's record, JSON), a control key:
        workers may read it, only an operator's password writes it (the Lua scripts'
        ``xkey``), so a worker's password cannot exclude a video."""
        return f"{self.p}:ctl:excluded:{run}"

    def _priority_key(self, run: str) -> str:
        """The run's priority (set at submit, changed by an operator), in a control hash
        of its own: workers read it (to publish follow-ups) but may not write it, and
        `farm submit` may write it without being able to pause a run (redis-acl.sh)."""
        return f"{self.p}:ctl:priority:{run}"

    def pause_run(self, name: str, *, who: str = "") -> bool:
        """Stop workers from claiming the run's jobs (running ones finish). False: no
        such run. Their messages are dropped; :meth:`resume_run` publishes them again."""
        if not self.r.exists(self._run_key(name)):
            return False
        now_ms = self.now_ms()
        self.r.hset(
            self._ctl_key(name), mapping={"paused": "1", "paused_by": who, "paused_at": now_ms}
        )
        return True

    def resume_run(self, name: str, *, who: str = "") -> list[str]:
        """Let workers claim the run's jobs again; returns its queued jobs, for the
        caller to publish (their messages were dropped while it was paused)."""
        key = self._ctl_key(name)
        if self.r.hget(key, "paused") != "1":
            return []
        self.r.hset(key, mapping={"paused": "0", "resumed_by": who})
        self.r.hdel(key, "paused_at", "paused_by")
        ids = [i for i, _ in self.state_members(name, JobState.QUEUED)]
        waiting = self.waiting_retries(ids)  # the maintenance publishes those when due
        return [i for i in ids if i not in waiting]

    def run_paused(self, name: str) -> tuple[str, float] | None:
        """(who, since) while the run is paused, else None."""
        h = self.r.hmget(self._ctl_key(name), "paused", "paused_by", "paused_at")
        if h[0] != "1":
            return None
        return h[1] or "", int(h[2] or 0) / 1000.0

    def set_run_priority(self, name: str, priority: RunPriority, *, who: str = "") -> RunPriority:
        """Give a run another priority; returns the one it had. Jobs published from now
        on carry it; moving the messages already waiting is the caller's part
        (:func:`farm.broker.celery_app.reprioritise`). LookupError: no such run."""
        if not self.r.exists(self._run_key(name)):
            raise LookupError(f"no run {name!r}")
        key = self._priority_key(name)
        before = RunPriority.parse(self.r.hget(key, "priority"))
        now_ms = self.now_ms()
        self.r.hset(
            key,
            mapping={"priority": priority.value, "priority_by": who, "priority_at": now_ms},
        )
        return before

    def run_priority_set_by(self, name: str) -> tuple[str, float] | None:
        """(who, when) of the run's last priority change; None if it never had one."""
        by, at = self.r.hmget(self._priority_key(name), "priority_by", "priority_at")
        return None if at is None else (by or "", int(at) / 1000.0)

    def run_priority(self, name: str) -> RunPriority:
        """The run's priority (normal unless one was set)."""
        return RunPriority.parse(self.r.hget(self._priority_key(name), "priority"))

    def broker_routes(self, job_ids: list[str]) -> list[str]:
        """The queue of each job's message: a simulation's goes to the simulate queue,
        the other jobs of a split run to the render queue, a combined job to the farm's
        queue itself (one read for the runs of the batch)."""
        runs = sorted({job_id.split("/", 1)[0] for job_id in job_ids})
        pipe = self.r.pipeline(transaction=False)
        for run in runs:
            pipe.hget(self._run_key(run), "stages")
        split = {run for run, st in zip(runs, pipe.execute(), strict=True) if st == "split"}
        q = self.settings.queue
        return [
            stage_queue(q, "simulate")
            if is_simulation(job_id)
            else stage_queue(q, "render")
            if job_id.split("/", 1)[0] in split
            else q
            for job_id in job_ids
        ]

    def broker_priorities(self, job_ids: list[str]) -> list[int]:
        """The message priority of each job (its run's), for a publish: one read for the
        runs of the batch, whatever its size. A job id starts with its run's name."""
        runs = sorted({job_id.split("/", 1)[0] for job_id in job_ids})
        pipe = self.r.pipeline(transaction=False)
        for run in runs:
            pipe.hget(self._priority_key(run), "priority")
        level = {
            run: broker_priority_of(raw) for run, raw in zip(runs, pipe.execute(), strict=True)
        }
        return [level[job_id.split("/", 1)[0]] for job_id in job_ids]
