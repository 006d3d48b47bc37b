"""What the ledger holds, as Python values: job states, records, summaries, statistics."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from enum import StrEnum
from typing import NamedTuple

from farm.contract import GroundTruthCheck, JobSpec
from farm.errors import FarmError
from farm.scheduler.plan import PlannedJob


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


class Completion(NamedTuple):
    """What :meth:`Ledger.complete` did: whether the owner's completion was accepted,
    the follow-up job it created (None: none, or it existed) and the render jobs."""

    accepted: bool
    follow_up: str | None
    renders: list[str]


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
        """The stored exclusion; one that does not parse still excludes the video (an
        operator excluded it), as ``unreadable`` with the stored text as its note, so
        that neither the job nor a page listing it fails on it."""
        try:
            d = json.loads(raw)
        except ValueError:
            d = None
        if not isinstance(d, dict):
            return cls(job=job_id, split="", video="", reason="unreadable", note=str(raw)[:200])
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
    until: float  # its end: now, or a finished run's last terminal job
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


def flat_pairs(flat: list[str] | dict) -> dict[str, str]:
    """A flat HGETALL (as a script's JSON gives it: an empty one is ``{}``) as a dict."""
    if not flat:
        return {}
    return dict(zip(flat[::2], flat[1::2], strict=True))  # type: ignore[index]


def most_first(flat: list[str]) -> dict[str, int]:
    counts = [(k, int(v)) for k, v in flat_pairs(flat).items() if int(v) > 0]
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
