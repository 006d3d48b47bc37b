"""The Redis job ledger: the one source of truth for every job of every run.

Celery only carries "run job X"; whether X should run, who owns it and what became of
it lives here. Each job is a hash (spec, state, owner, attempt token, lease deadline,
progress, timings, output, stop reason, failure class and message, exclusion), with its
attempts in a list next to it. Every state change is one Lua script, so it is atomic
against every other worker, reaper and operator, and it keeps three things in step:

- a sorted set per state per run (scored by the time the job entered the state), so
  counts and paged lists stay fast at 100,000 jobs;
- a counter hash per run (by state, and by ``split/sequence`` and state), so a run
  summary is one HGETALL; and the counters an overview needs beyond states (frames
  done and expected per run and per ``split/sequence``, ground-truth suspects per
  ``split/sequence``, failed jobs by class, excluded jobs by reason, frames finished
  per second of the last hour): each job's hash remembers its share (``tally``) and
  every transition moves it, so :meth:`Ledger.run_stats` answers at 100,000 jobs
  without reading one job;
- the run's event stream (XADD), the history an operator reads back;
- the run's index of ground-truth suspects: a succeeded job whose hash says
  ``gt_suspect = "1"`` (the worker's 2D check, :mod:`farm.labels.gt_check`) is in it
  exactly while it is succeeded. It is kept where every state change happens (the
  scripts' shared ``move``), so an exclusion, a re-queue and a re-run that is no longer
  suspect all take the job out, and an inclusion back to ``succeeded`` puts it back.

Ownership is a lease with a fencing token: :meth:`Ledger.claim` hands out a token,
:meth:`Ledger.heartbeat` renews the lease only for that token, and
:meth:`Ledger.complete` / :meth:`Ledger.fail` / :meth:`Ledger.release` are refused to
any other token. Leases are judged by the Redis server's clock. :meth:`Ledger.reap`
returns jobs whose lease expired to the queue as an infrastructure failure, which does
not use up the attempt cap; content failures do.

Key layout (prefix ``bg`` by default)::

    bg:runs                         set of run names
    bg:run:<run>                    hash: settings (JSON), created_at
    bg:run:<run>:jobs               zset (score 0): every job id, in id order
    bg:run:<run>:st:<state>         zset: job id -> ms when it entered <state>
    bg:run:<run>:counts             hash: <state>, <split>/<sequence>|<state>, total
    bg:run:<run>:events             stream of state changes
    bg:run:<run>:failures           stream: the newest ~1,000 failed attempts (events
                                    failed / retry / lost, under their history ids)
    bg:run:<run>:tally              hash: fd, fe, <split>/<sequence>|fd|fe|gt; counted,
                                    failures_kept (set while both are complete)
    bg:run:<run>:failed_by_class    hash: failure class -> failed jobs
    bg:run:<run>:excluded_by_reason hash: reason -> excluded jobs
    bg:run:<run>:done_frames        hash: epoch second -> frames of the jobs that entered
                                    succeeded then (and are still there), for an hour
    bg:run:<run>:gt_suspect         zset: succeeded job id whose ground truth the worker's
                                    2D check flagged (gt_suspect "1") -> ms it succeeded
    bg:job:<id>                     hash: the job (``tally``: its share of the counters)
    bg:job:<id>:attempts            list of JSON attempt records
    bg:leases                       zset: running job id -> lease deadline (ms)
    bg:workers                      zset: worker name -> last heartbeat (ms)
    bg:worker:<name>                hash: host, pid, device, current job, ...
"""

from __future__ import annotations

import json
import time
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from importlib import resources
from typing import Any

import redis

from farm.broker.queues import stage_queue
from farm.contract import INFRASTRUCTURE_FAILURES, FailureClass, GroundTruthCheck, JobSpec
from farm.errors import FarmError
from farm.scheduler.plan import PlannedJob, RunSettings, is_simulation
from farm.scheduler.priority import RunPriority
from farm.settings import FarmSettings


class JobState(StrEnum):
    PLANNED = "planned"
    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    EXCLUDED = "excluded"


TERMINAL_STATES = frozenset({JobState.SUCCEEDED, JobState.FAILED, JobState.EXCLUDED})

#: Flag set on a job that was lost (infrastructure) ``lost_cap`` times.
LOST_TOO_OFTEN = "lost_too_often"


class LedgerError(FarmError):
    """The ledger refused an operation (e.g. a run re-submitted with other settings)."""


@dataclass(frozen=True)
class ClaimResult:
    ok: bool
    reason: str = ""  # "" | "owned" | "state" | "missing"
    detail: str = ""  # attempt number, owner, or the job's state
    attempt: int = 0


@dataclass(frozen=True)
class Attempt:
    n: int
    token: str
    worker: str
    started_at: float  # seconds since the epoch
    ended_at: float | None = None
    outcome: str | None = None  # succeeded | already_promoted | failed | lost | released | excluded
    failure_class: str | None = None
    message: str = ""
    infrastructure: bool = False
    frames_done: int | None = None


@dataclass(frozen=True)
class Event:
    id: str
    job: str
    type: str
    ts: float
    fields: dict[str, str]


@dataclass(frozen=True)
class Exclusion:
    """An operator's decision to take a video out of the run, as the run's exclusions
    (an operator-only control key) record it: the authority the export, the review
    pages and the counts by reason read, never the job's hash, which workers write."""

    job: str
    split: str
    video: str
    reason: str
    note: str = ""
    by: str = ""
    at: float | None = None  # seconds since the epoch
    previous: str = ""  # the state it was taken from

    @classmethod
    def from_json(cls, job_id: str, raw: str) -> Exclusion:
        d = json.loads(raw)
        at = d.get("at")
        return cls(
            job=job_id,
            split=str(d.get("split") or ""),
            video=str(d.get("video") or ""),
            reason=str(d.get("reason") or "unknown"),
            note=str(d.get("note") or ""),
            by=str(d.get("by") or ""),
            at=int(at) / 1000.0 if isinstance(at, int | float) else None,
            previous=str(d.get("from") or ""),
        )


@dataclass(frozen=True)
class JobRecord:
    """One job as the ledger holds it (times in seconds since the epoch)."""

    id: str
    run: str
    state: JobState
    split: str
    sequence: str
    subject: int
    start_frame: int
    spec_json: str
    segment_end: int
    sequence_frames: int
    video: str
    output: str
    attempts: int = 0
    content_failures: int = 0
    infra_failures: int = 0
    owner: str | None = None
    token: str | None = None
    lease_deadline: float | None = None
    heartbeat_at: float | None = None
    frames_done: int = 0
    frames_expected: int | None = None
    created_at: float | None = None
    queued_at: float | None = None
    first_started_at: float | None = None
    attempt_started_at: float | None = None
    finished_at: float | None = None
    stop_reason: str | None = None
    stop_frame: int | None = None
    failure_class: str | None = None
    message: str = ""
    flag: str | None = None
    plan_error: str | None = None
    previous: str | None = None
    follow_up: str | None = None
    timings: dict[str, float] = field(default_factory=dict)
    result_json: str | None = None
    excluded: bool = False
    exclude_reason: str | None = None
    exclude_note: str | None = None
    excluded_by: str | None = None
    excluded_at: float | None = None
    #: The last completion's 2D check flagged the ground truth (the hash's gt_suspect).
    gt_suspect: bool = False
    raw: dict[str, str] = field(default_factory=dict, repr=False)

    @property
    def spec(self) -> JobSpec:
        return JobSpec.model_validate_json(self.spec_json)

    @property
    def ground_truth(self) -> GroundTruthCheck | None:
        """The 2D check of the last recorded result (None: no result, or one without a
        check, e.g. a failed attempt or a result written before the check existed)."""
        if not self.result_json:
            return None
        try:
            raw = json.loads(self.result_json).get("ground_truth")
            return GroundTruthCheck.model_validate(raw) if raw is not None else None
        except (ValueError, AttributeError):  # not a result object: nothing to show
            return None

    @property
    def terminal(self) -> bool:
        return self.state in TERMINAL_STATES

    @classmethod
    def from_hash(
        cls, job_id: str, h: dict[str, str], exclusion: Exclusion | None = None
    ) -> JobRecord:
        """The job's hash, with its exclusion from the run's exclusions (``exclusion``:
        none, the job is not excluded, whatever its hash says)."""
        def _int(name: str, default: int | None = None) -> int | None:
            v = h.get(name)
            return int(v) if v not in (None, "") else default

        def _ts(name: str) -> float | None:
            v = h.get(name)
            return int(v) / 1000.0 if v not in (None, "") else None

        def _str(name: str) -> str | None:
            v = h.get(name)
            return v if v not in (None, "") else None

        return cls(
            id=job_id,
            run=h["run"],
            state=JobState(h["state"]),
            split=h["split"],
            sequence=h["sequence"],
            subject=int(h["subject"]),
            start_frame=int(h["start_frame"]),
            spec_json=h["spec"],
            segment_end=int(h["segment_end"]),
            sequence_frames=int(h["sequence_frames"]),
            video=h["video"],
            output=h["output"],
            attempts=_int("attempts", 0) or 0,
            content_failures=_int("content_failures", 0) or 0,
            infra_failures=_int("infra_failures", 0) or 0,
            owner=_str("owner"),
            token=_str("token"),
            lease_deadline=_ts("lease_deadline"),
            heartbeat_at=_ts("heartbeat_at"),
            frames_done=_int("frames_done", 0) or 0,
            frames_expected=_int("frames_expected"),
            created_at=_ts("created_at"),
            queued_at=_ts("queued_at"),
            first_started_at=_ts("first_started_at"),
            attempt_started_at=_ts("attempt_started_at"),
            finished_at=_ts("finished_at"),
            stop_reason=_str("stop_reason"),
            stop_frame=_int("stop_frame"),
            failure_class=_str("failure_class"),
            message=h.get("message", ""),
            flag=_str("flag"),
            plan_error=_str("plan_error"),
            previous=_str("previous"),
            follow_up=_str("follow_up"),
            timings=json.loads(h["timings"]) if h.get("timings") else {},
            result_json=_str("result"),
            excluded=exclusion is not None,
            exclude_reason=exclusion.reason if exclusion else None,
            exclude_note=(exclusion.note or None) if exclusion else None,
            excluded_by=(exclusion.by or None) if exclusion else None,
            excluded_at=exclusion.at if exclusion else None,
            gt_suspect=h.get("gt_suspect") == "1",
            raw=dict(h),
        )


class _RunTotals:
    """``terminal`` and ``done`` from a run's ``total`` and ``by_state`` (a summary's or
    a counters snapshot's)."""

    total: int
    by_state: dict[str, int]

    @property
    def terminal(self) -> int:
        return sum(self.by_state.get(s, 0) for s in TERMINAL_STATES)

    @property
    def done(self) -> bool:
        """Every job has reached a terminal state."""
        return self.total > 0 and self.terminal == self.total


@dataclass(frozen=True)
class RunSummary(_RunTotals):
    """Counts of one run by state, overall and per split and per ``split/sequence``."""

    run: str
    total: int
    by_state: dict[str, int]
    by_split: dict[str, dict[str, int]]
    by_sequence: dict[str, dict[str, int]]
    #: Succeeded jobs whose ground truth the 2D check flagged (for an operator to review:
    #: nothing is excluded automatically).
    gt_suspect: int = 0


@dataclass(frozen=True)
class GroupStats:
    """One ``split/sequence`` of a run, from the ledger's counters."""

    jobs: dict[str, int]  # state -> jobs (states with none left out)
    frames_done: int = 0
    frames_expected: int = 0
    gt_suspect: int = 0


@dataclass(frozen=True)
class RunStats(_RunTotals):
    """A run's numbers from its counters (:meth:`Ledger.run_stats`), one snapshot.

    Frames count as ``farm status`` shows them: a succeeded video its frames done, a
    job still to run the frames it is expected to make (a running one at least what it
    made so far), failed and excluded jobs nothing."""

    run: str
    at: float  # the server's time (seconds since the epoch)
    since: float  # start of the throughput window (seconds)
    total: int
    by_state: dict[str, int]
    groups: dict[str, GroupStats]  # "<split>/<sequence>" -> its numbers
    frames_done: int
    frames_expected: int
    gt_suspect: int
    failed_by_class: dict[str, int]  # most first
    excluded_by_reason: dict[str, int]  # most first
    succeeded_since: int  # jobs that entered succeeded since ``since`` (and still are)
    frames_since: int  # their frames


def _pairs(flat: list[str] | dict) -> dict[str, str]:
    """A flat HGETALL (as a script's JSON gives it: an empty one is ``{}``) as a dict."""
    if not flat:
        return {}
    return dict(zip(flat[::2], flat[1::2], strict=True))  # type: ignore[index]


def _most_first(flat: list[str]) -> dict[str, int]:
    counts = [(k, int(v)) for k, v in _pairs(flat).items() if int(v) > 0]
    return dict(sorted(counts, key=lambda kv: (-kv[1], kv[0])))


@dataclass(frozen=True)
class WorkerInfo:
    name: str
    heartbeat_at: float
    fields: dict[str, str]

    @property
    def current_job(self) -> str | None:
        return self.fields.get("current_job") or None


def job_fields(job: PlannedJob) -> dict[str, str]:
    """The hash fields a planned job starts with (all strings, as Redis stores them)."""
    spec = job.spec
    fields = {
        "run": spec.run,
        "group": f"{spec.split}/{spec.sequence}",
        "split": spec.split,
        "sequence": spec.sequence,
        "subject": str(spec.subject),
        "start_frame": str(spec.start_frame),
        "video": job.video,
        "spec": spec.model_dump_json(),
        "segment_end": str(job.segment_end),
        "sequence_frames": str(job.sequence_frames),
        "frames_expected": str(job.frames_expected),
        "output": str(job.output),
        "content_failures": "0",
        "infra_failures": "0",
        "excluded": "0",
    }
    if job.plan_error:
        fields["plan_error"] = job.plan_error
    if job.previous:
        fields["previous"] = job.previous
    return fields


def _lua(name: str) -> str:
    return resources.files("farm.scheduler").joinpath("lua", name).read_text()


class Ledger:
    """All reads and atomic writes of the job ledger, over one redis-py client.

    A client must not cross a fork: build the ledger in the process that uses it.
    """

    def __init__(self, client: redis.Redis, settings: FarmSettings | None = None):
        self.r = client
        self.settings = settings or FarmSettings()
        self.p = self.settings.key_prefix
        self.reap_held_until: float | None = None
        common = _lua("common.lua")
        self._scripts = {
            name: client.register_script(common + "\n" + _lua(f"{name}.lua"))
            for name in (
                "add_jobs",
                "enqueue",
                "claim",
                "heartbeat",
                "complete",
                "fail",
                "release",
                "reap",
                "exclude",
                "include",
                "due_retries",
                "cancel",
                "run_stats",
                "count_jobs",
                "changes",
                "fields",
                "members",
            )
        }

    # -- helpers -------------------------------------------------------------------

    def _call(self, name: str, *args: Any) -> Any:
        argv = [self.p, self.settings.event_stream_maxlen, *args]
        return self._scripts[name](keys=[], args=argv)

    def _lease_ms(self) -> int:
        return int(self.settings.lease_s * 1000)

    def _job_key(self, job_id: str) -> str:
        return f"{self.p}:job:{job_id}"

    def _run_key(self, run: str, suffix: str | None = None) -> str:
        return f"{self.p}:run:{run}" + (f":{suffix}" if suffix else "")

    def server_time(self) -> float:
        s, us = self.r.time()
        return s + us / 1e6

    # -- runs ----------------------------------------------------------------------

    def create_run(self, run: RunSettings) -> bool:
        """Record a run's settings once. Returns True if it is new.

        Re-submitting with the same settings is a no-op; with different settings it is
        refused, since the jobs already planned would not match the new ones.
        """
        key = self._run_key(run.name)
        payload = run.model_dump_json()
        created = self.r.hsetnx(key, "settings", payload)
        if created:
            self.r.hset(
                key,
                mapping={
                    "name": run.name,
                    "created_at": int(time.time() * 1000),
                    "stages": "split" if run.split else "combined",
                },
            )
            self.r.sadd(f"{self.p}:runs", run.name)
            return True
        existing = RunSettings.model_validate_json(self.r.hget(key, "settings"))
        if existing.comparable() != run.comparable():
            raise LedgerError(
                f"run {run.name!r} already exists with other settings; use another --run name"
                " (and another --out if it renders the same videos: runs never share them)"
                f" (existing: {existing.comparable()}, new: {run.comparable()})"
            )
        return False

    def cancel(self, job_id: str, *, who: str) -> str:
        """Cancel a planned, queued or running job; returns the state it was in. It ends
        failed with class ``cancelled``; a running attempt is fenced off (its worker
        kills Blender at its next heartbeat and hands nothing back)."""
        status, detail = self._call("cancel", job_id, who)
        if status == "missing":
            raise LookupError(f"no job {job_id!r}")
        if status == "state":
            raise LedgerError(f"{job_id} is {detail}: only planned, queued or running jobs")
        return detail

    def _ctl_key(self, run: str) -> str:
        """The run's operator-only control hash (pause flags). Apart from the run's own
        hash, which workers write as jobs finish, so that Redis ACLs can give workers
        read-only access to it (issue 21: a worker's password cannot pause a run)."""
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
        now_ms = int(time.time() * 1000)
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
        now_ms = int(time.time() * 1000)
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
        level = {run: _broker_priority(raw) for run, raw in zip(runs, pipe.execute(), strict=True)}
        return [level[job_id.split("/", 1)[0]] for job_id in job_ids]

    def get_run(self, name: str) -> RunSettings | None:
        raw = self.r.hget(self._run_key(name), "settings")
        return RunSettings.model_validate_json(raw) if raw else None

    def runs(self) -> list[str]:
        return sorted(self.r.smembers(f"{self.p}:runs"))

    # -- planning ------------------------------------------------------------------

    def add_jobs(
        self, jobs: Iterable[PlannedJob], *, enqueue: bool = False, batch: int = 500
    ) -> list[str]:
        """Create jobs that do not exist yet; returns the ids created (in order).

        With ``enqueue`` they go straight to ``queued`` (the caller then publishes
        their messages); otherwise they wait in ``planned``. Per batch: the ids the
        ledger has already are looked up first (:meth:`new_jobs`), so re-submitting a
        run does not even build their fields, then one script adds the others
        (:meth:`add_job_args`; it checks again, so a concurrent submit adds nothing
        twice).
        """
        added: list[str] = []
        chunk: list[PlannedJob] = []
        for job in jobs:
            chunk.append(job)
            if len(chunk) >= batch:
                added += self.add_job_args(self.job_args(self.new_jobs(chunk)), enqueue=enqueue)
                chunk = []
        if chunk:
            added += self.add_job_args(self.job_args(self.new_jobs(chunk)), enqueue=enqueue)
        return added

    def new_jobs(self, jobs: Sequence[PlannedJob], *, batch: int = 2000) -> list[PlannedJob]:
        """Those of ``jobs`` the ledger does not have (one ZMSCORE per run and batch)."""
        known: set[str] = set()
        for i in range(0, len(jobs), batch):
            by_run: dict[str, list[str]] = {}
            for job in jobs[i : i + batch]:
                by_run.setdefault(job.spec.run, []).append(job.job_id)
            pipe = self.r.pipeline(transaction=False)
            for run, ids in by_run.items():
                pipe.zmscore(self._run_key(run, "jobs"), ids)
            for ids, scores in zip(by_run.values(), pipe.execute(), strict=True):
                known.update(i for i, sc in zip(ids, scores, strict=True) if sc is not None)
        return [job for job in jobs if job.job_id not in known] if known else list(jobs)

    @staticmethod
    def job_args(jobs: Iterable[PlannedJob]) -> list[str]:
        """The add_jobs script's arguments for these jobs (pure Python: a submitter can
        build the next batch's while the ledger adds this one)."""
        argv: list[str] = []
        for job in jobs:
            fields = job_fields(job)
            spec = fields.pop("spec")
            argv += (job.job_id, json.dumps(fields), spec)
        return argv

    def add_job_args(self, argv: Sequence[str], *, enqueue: bool = False) -> list[str]:
        """Run the add_jobs script on :meth:`job_args`; returns the ids it created."""
        state = JobState.QUEUED if enqueue else JobState.PLANNED
        return self._call("add_jobs", state.value, *argv) if argv else []

    def enqueue(
        self,
        ids: Sequence[str],
        *,
        from_states: Iterable[JobState] = (JobState.PLANNED,),
        reset: bool = False,
        batch: int = 1000,
        who: str = "",
    ) -> list[str]:
        """Move jobs to ``queued`` from the given states; returns the ids that moved.
        ``who`` (a person's re-queue) is recorded in each event and job (``requeued_by``)."""
        allowed = ",".join(JobState(s).value for s in from_states)
        moved: list[str] = []
        flag = "1" if reset else "0"
        for i in range(0, len(ids), batch):
            moved += self._call("enqueue", allowed, flag, who, *ids[i : i + batch])
        return moved

    def requeue(self, ids: Sequence[str], *, reset: bool = True, who: str = "") -> list[str]:
        """A person's requeue of failed or excluded jobs, clearing their failure history."""
        return self.enqueue(
            ids, from_states=(JobState.FAILED, JobState.EXCLUDED), reset=reset, who=who
        )

    def exclude(self, job_id: str, reason: str, *, note: str = "", who: str = "") -> str:
        """Take a job out of the run (any state); returns its previous state."""
        status, prev = self._call("exclude", job_id, reason, note, who)
        if status == "missing":
            raise LedgerError(f"no job {job_id!r}")
        return prev

    # -- the owning attempt ----------------------------------------------------------

    def claim(self, job_id: str, worker: str, token: str) -> ClaimResult:
        status, detail = self._call(
            "claim", job_id, worker, token, self._lease_ms(), self.settings.lost_cap
        )
        if status == "ok":
            return ClaimResult(True, "", detail, int(detail))
        return ClaimResult(False, status, detail)

    def heartbeat(
        self,
        job_id: str,
        token: str,
        *,
        frames_done: int | None = None,
        frames_expected: int | None = None,
    ) -> bool:
        """Renew the lease (and report progress). False: this attempt no longer owns the job."""
        status, _ = self._call(
            "heartbeat",
            job_id,
            token,
            self._lease_ms(),
            "" if frames_done is None else int(frames_done),
            "" if frames_expected is None else int(frames_expected),
        )
        return status == "ok"

    def owns(self, job_id: str, token: str) -> bool:
        """Whether ``token`` still owns the job (renews the lease as a side effect)."""
        return self.heartbeat(job_id, token)

    def complete(
        self,
        job_id: str,
        token: str,
        fields: dict[str, Any],
        *,
        outcome: str = "succeeded",
        follow_up: PlannedJob | None = None,
    ) -> tuple[bool, str | None]:
        """Mark the job succeeded; atomically create its follow-up job (queued).

        Returns (accepted, follow-up id if it was newly created). Refused (False) when
        the token no longer owns the job.
        """
        ok, follow, _ = self.complete_with_renders(
            job_id, token, fields, outcome=outcome, follow_up=follow_up
        )
        return ok, follow

    def complete_with_renders(
        self,
        job_id: str,
        token: str,
        fields: dict[str, Any],
        *,
        outcome: str = "succeeded",
        follow_up: PlannedJob | None = None,
        renders: Sequence[PlannedJob] = (),
    ) -> tuple[bool, str | None, list[str]]:
        """:meth:`complete`, and for a finished simulation its render jobs (queued), all
        in one step. Returns (accepted, follow-up id if new, render ids newly created)."""
        args: list[Any] = [job_id, token, json.dumps(_flat(fields)), outcome]
        args += [follow_up.job_id, json.dumps(job_fields(follow_up))] if follow_up else ["", ""]
        if renders:
            args.append(json.dumps([[r.job_id, json.dumps(job_fields(r))] for r in renders]))
        status, follow, *rest = self._call("complete", *args)
        if status != "ok":
            return False, None, []
        created = json.loads(rest[0]) if rest and rest[0] else []
        return True, (follow or None), created

    def fail(
        self,
        job_id: str,
        token: str,
        failure_class: FailureClass,
        message: str,
        *,
        fields: dict[str, Any] | None = None,
        final: bool = False,
        backoff_s: float = 0.0,
    ) -> JobState | None:
        """Record a failed attempt; returns the job's new state, or None if refused.

        ``bad_input`` (and ``final=True``) fails the job at once; other content
        failures are retried until the attempt cap; infrastructure failures are
        retried until the lost cap. A returned ``queued`` must be published again,
        unless ``backoff_s`` > 0: then the job waits that long in the ledger's back-off
        index (a claim before then is refused) and :meth:`due_retries` hands it to the
        maintenance for publishing when it is due.
        """
        failure_class = FailureClass(failure_class)
        if final or failure_class is FailureClass.BAD_INPUT:
            kind = "final"
        elif failure_class in INFRASTRUCTURE_FAILURES:
            kind = "infra"
        else:
            kind = "content"
        res = self._call(
            "fail",
            job_id,
            token,
            failure_class.value,
            message,
            kind,
            self.settings.attempt_cap,
            self.settings.lost_cap,
            json.dumps(_flat(fields or {})),
            int(max(backoff_s, 0.0) * 1000),
        )
        if res[0] == "stale":
            return None
        return JobState(res[0])

    def release(self, job_id: str, token: str, reason: str) -> bool:
        """Hand an unfinished job back to the queue (shutdown); True if accepted."""
        return self._call("release", job_id, token, reason)[0] == "queued"

    def reap(self, *, limit: int = 1000) -> tuple[list[str], list[str]]:
        """Requeue every job whose lease expired; returns (requeued, failed) ids.

        After a gap in reaping longer than :meth:`outage_gap_s` (the ledger was
        unreachable, or no worker ran) nothing is reaped for one lease, so owners whose
        heartbeats could not reach the ledger either renew before their jobs are taken
        (reap.lua); :attr:`reap_held_until` then says until when (seconds, or None)."""
        requeued: list[str] = []
        failed: list[str] = []
        gap_ms = int(self.outage_gap_s() * 1000)
        while True:
            rq, fl, held = self._call(
                "reap", self.settings.lost_cap, limit, gap_ms, self._lease_ms()
            )
            self.reap_held_until = int(held) / 1000.0 if held else None
            requeued += rq
            failed += fl
            if len(rq) + len(fl) < limit:
                return requeued, failed

    def outage_gap_s(self) -> float:
        """A pause in reaping this long counts as an outage of the ledger: owners'
        heartbeats are due every heartbeat interval, and reapers pass every reaper
        interval, so a longer silence means neither reached it."""
        s = self.settings
        return max(3 * s.reaper_interval_s, s.heartbeat_interval_s)

    def due_retries(self, *, limit: int = 1000) -> list[str]:
        """Queued jobs whose retry back-off is over (taken off the back-off index; the
        caller publishes them)."""
        due: list[str] = []
        while True:
            ids = self._call("due_retries", limit)
            due += ids
            if len(ids) < limit:
                return due

    def waiting_retries(self, ids: Sequence[str]) -> set[str]:
        """Those of ``ids`` that wait out a back-off (published when due, not before)."""
        if not ids:
            return set()
        scores = self.r.zmscore(f"{self.p}:retries", list(ids))
        return {i for i, sc in zip(ids, scores, strict=True) if sc is not None}

    def note(self, run: str, job_id: str, kind: str, **fields: Any) -> None:
        """Append a non-state event to the run's history (e.g. a dropped duplicate)."""
        entry = {"job": job_id, "type": kind, "ts": int(time.time() * 1000)}
        entry.update({k: str(v) for k, v in fields.items()})
        self.r.xadd(
            self._run_key(run, "events"),
            entry,
            maxlen=self.settings.event_stream_maxlen,
            approximate=True,
        )

    # -- reads ---------------------------------------------------------------------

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

    def exclusions(self, run: str) -> dict[str, Exclusion]:
        """Every exclusion of the run by job id (the operator's records)."""
        return {
            job_id: Exclusion.from_json(job_id, raw)
            for job_id, raw in self.r.hscan_iter(self._exclusions_key(run), count=1000)
        }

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
        one script, whatever the run's size. A run planned before the ledger kept these
        counters is counted once first (:meth:`count_jobs`, a pass over its jobs)."""
        window_ms = int(min(max(window_s, 0.0), self.STATS_WINDOW_MAX_S) * 1000)
        for _ in range(2):
            reply = json.loads(self._call("run_stats", run, window_ms))
            now, since, counts, tally, failed, _excluded, suspects, jobs, frames = reply
            t = _pairs(tally)
            if t.get("counted") == "1" or not self.r.exists(self._run_key(run, "jobs")):
                break
            self.count_jobs(run)
        raw = {k: int(v) for k, v in _pairs(counts).items()}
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
            total=raw.get("total", 0),
            by_state=by_state,
            groups=groups,
            frames_done=int(t.get("fd", 0)),
            frames_expected=int(t.get("fe", 0)),
            gt_suspect=int(suspects),
            failed_by_class=_most_first(failed),
            excluded_by_reason=dict(
                Counter(x.reason for x in self.exclusions(run).values()).most_common()
            ),
            succeeded_since=int(jobs),
            frames_since=int(frames),
        )

    def count_jobs(self, run: str, *, batch: int = 1000) -> int:
        """Count a run's jobs that predate the ledger's counters into them (every job of
        a run planned by this version is counted as it is added); then the run's
        counters are complete, and its failure stream is rebuilt from the history.
        Safe beside live transitions and beside another pass. Returns the jobs counted."""
        n = 0
        chunk: list[str] = []
        for job_id in self.iter_jobs(run, page=batch):
            chunk.append(job_id)
            if len(chunk) >= batch:
                n += self._call("count_jobs", run, "0", *chunk)
                chunk = []
        return n + self._call("count_jobs", run, "1", *chunk)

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
        return [_event(eid, f) for eid, f in rows[: max(count, 0)]]

    def gt_suspects(self, run: str, *, offset: int = 0, limit: int | None = None) -> list[str]:
        """Succeeded job ids of a run whose ground truth the 2D check flagged, in the
        order they succeeded (one page with ``limit``): what a review starts from."""
        stop = -1 if limit is None else offset + limit - 1
        return self.r.zrange(self._run_key(run, "gt_suspect"), offset, stop)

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
                yield _event(eid, f)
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

    # -- workers -------------------------------------------------------------------

    def register_worker(self, name: str, info: dict[str, Any]) -> None:
        now_ms = int(time.time() * 1000)
        key = f"{self.p}:worker:{name}"
        pipe = self.r.pipeline()
        pipe.delete(key)
        pipe.hset(
            key,
            mapping={
                **{k: str(v) for k, v in info.items()},
                "started_at": now_ms,
                "heartbeat_at": now_ms,
            },
        )
        pipe.zadd(f"{self.p}:workers", {name: now_ms})
        pipe.execute()

    def worker_heartbeat(self, name: str, **fields: Any) -> None:
        now_ms = int(time.time() * 1000)
        pipe = self.r.pipeline()
        pipe.hset(
            f"{self.p}:worker:{name}",
            mapping={"heartbeat_at": now_ms, **{k: str(v) for k, v in fields.items()}},
        )
        pipe.zadd(f"{self.p}:workers", {name: now_ms})
        pipe.execute()

    def set_worker_job(self, name: str, job_id: str | None) -> None:
        self.r.hset(f"{self.p}:worker:{name}", "current_job", job_id or "")

    def expire_workers(self, older_than_s: float) -> list[str]:
        """Take workers not seen for ``older_than_s`` off the registry (a SIGKILLed or
        lost machine never unregisters); their entries are kept an hour for operators
        who look for them, marked expired. Returns their names."""
        cutoff = int((time.time() - older_than_s) * 1000)
        names = self.r.zrangebyscore(f"{self.p}:workers", "-inf", cutoff)
        if names:
            pipe = self.r.pipeline()
            for name in names:
                pipe.zrem(f"{self.p}:workers", name)
                pipe.hset(
                    f"{self.p}:worker:{name}",
                    mapping={"expired_at": int(time.time() * 1000), "current_job": ""},
                )
                pipe.expire(f"{self.p}:worker:{name}", 3600)
            pipe.execute()
        return list(names)

    def worker_fields(self, name: str) -> dict[str, str]:
        return self.r.hgetall(f"{self.p}:worker:{name}")

    def count_worker_job(self, name: str, *, succeeded: bool, frames: int = 0) -> None:
        """A job this worker finished: counted in its registry entry (worker health)."""
        pipe = self.r.pipeline(transaction=False)
        pipe.hincrby(f"{self.p}:worker:{name}", "jobs_done" if succeeded else "jobs_failed", 1)
        if frames:
            pipe.hincrby(f"{self.p}:worker:{name}", "frames_written", int(frames))
        pipe.execute()

    def worker_took_task(self, name: str) -> None:
        """Count a message this worker's pool took (the consumer watch reads it)."""
        self.r.hincrby(f"{self.p}:worker:{name}", "tasks_seen", 1)

    def set_worker_fields(self, name: str, **fields: Any) -> None:
        """Fields of a worker's registry entry (its state: paused, quarantined, ...)."""
        self.r.hset(f"{self.p}:worker:{name}", mapping={k: str(v) for k, v in fields.items()})

    def unregister_worker(self, name: str) -> None:
        pipe = self.r.pipeline()
        pipe.zrem(f"{self.p}:workers", name)
        pipe.hset(
            f"{self.p}:worker:{name}",
            mapping={"stopped_at": int(time.time() * 1000), "current_job": ""},
        )
        pipe.execute()

    def workers(self, *, alive_within_s: float | None = None) -> list[WorkerInfo]:
        """Registered workers, most recently seen first."""
        lo = "-inf" if alive_within_s is None else int((time.time() - alive_within_s) * 1000)
        names = self.r.zrevrangebyscore(f"{self.p}:workers", "+inf", lo, withscores=True)
        pipe = self.r.pipeline(transaction=False)
        for name, _ in names:
            pipe.hgetall(f"{self.p}:worker:{name}")
        return [
            WorkerInfo(name=n, heartbeat_at=s / 1000.0, fields=h)
            for (n, s), h in zip(names, pipe.execute(), strict=True)
        ]

    # -- operator surfaces (issue 4: farm status / requeue / include, dashboard) -----

    def include(self, job_id: str, *, who: str = "") -> str:
        """Take an excluded job back into the run; returns its new state.

        ``succeeded`` / ``failed`` when it was excluded after it finished, ``queued``
        otherwise (the caller must then publish its message). Refused for a job that
        is not excluded, so a stray click cannot move a running job.
        """
        status, state = self._call("include", job_id, who)
        if status == "missing":
            raise LedgerError(f"no job {job_id!r}")
        if status == "not_excluded":
            raise LedgerError(f"job {job_id!r} is not excluded (it is {state})")
        return state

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

    def run_created_at(self, run: str) -> float | None:
        v = self.r.hget(self._run_key(run), "created_at")
        return int(v) / 1000.0 if v else None


def _broker_priority(raw: str | None) -> int:
    """A ledger priority field's broker priority; a value this farm does not know (a
    newer farm's level) is normal rather than a failed publish."""
    try:
        return RunPriority.parse(raw).broker_priority
    except ValueError:
        return RunPriority.NORMAL.broker_priority


def _event(eid: str, f: dict[str, str]) -> Event:
    return Event(
        id=eid,
        job=f.get("job", ""),
        type=f.get("type", ""),
        ts=int(f.get("ts", 0)) / 1000.0,
        fields=f,
    )


def _flat(fields: dict[str, Any]) -> dict[str, str]:
    """Hash fields as strings; None drops the field, dicts and lists become JSON."""
    out: dict[str, str] = {}
    for k, v in fields.items():
        if v is None:
            continue
        if isinstance(v, dict | list | tuple):
            out[k] = json.dumps(v)
        elif isinstance(v, bool):
            out[k] = "1" if v else "0"
        else:
            out[k] = str(v)
    return out
