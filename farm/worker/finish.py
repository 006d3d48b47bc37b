"""The end of an attempt in the ledger: a finished video promoted into the output root
and completed (with the subject's follow-up job, or a simulation's render jobs, in the
same ledger step), or the attempt's failure recorded, or the job handed back.

Promotion happens only while this attempt still owns the job, and never over a
complete video: one found in its place completes this job only if its manifest says it
is this job's video (:mod:`farm.worker.same_video`).
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from farm.contract import FailureClass, JobResult, JobStage
from farm.scheduler.backoff import retry_backoff_s
from farm.scheduler.ledger import JobState, Ledger
from farm.scheduler.plan import PlannedJob, follow_up_job, render_jobs
from farm.settings import FarmSettings
from farm.storage.roots import OutputRoot, Promotion, StorageError
from farm.storage.run_roots import record_run_roots
from farm.worker.identity import WorkerIdentity
from farm.worker.job_outcome import JobOutcome, Outcome
from farm.worker.lease import OwnedJob, patient
from farm.worker.same_video import already_promoted
from farm.worker.workspace import Workspace, rmtree, track_location

log = logging.getLogger("farm.worker")

#: Sends job ids to their queues (the broker's publisher, or a test's list).
Publish = Callable[[list[str]], None]


def result_fields(result: JobResult, *, output: str, log_path: str | None) -> dict[str, Any]:
    """The job hash's fields from a result. ``gt_suspect`` ("1"/"0") is the 2D check's
    verdict (:attr:`JobResult.ground_truth`), a field of its own so that the ledger's
    scripts can index the run's suspects without parsing the result's JSON; a result
    without a check (a failure, or a video that could not be labelled) is not suspect."""
    gt = result.ground_truth
    return {
        "gt_suspect": gt is not None and gt.suspect,
        "stop_reason": result.stop_reason.value,
        "stop_frame": result.stop_frame,
        "frames_done": len(result.frames_written),
        "frames_written": len(result.frames_written),
        "output": output,
        "timings": result.timings.model_dump(),
        "result": result.model_dump_json(),
        "log": log_path,
        "result_message": result.message,
    }


def publish_log(root: OutputRoot, local: Path, rel: str) -> str | None:
    """The attempt's log where operators find it (uploaded for an object store);
    a log that cannot be published is not worth failing the job over."""
    if not local.is_file():
        return None
    try:
        return root.publish_log(local, rel)
    except StorageError as exc:
        log.warning("could not publish the log %s: %s", local, exc)
        return str(local)


class JobFinisher:
    """Records how an attempt ended: completed, failed (retried after a back-off, or for
    good), or handed back; and this worker's tally of jobs in the registry."""

    def __init__(
        self, ledger: Ledger, publish: Publish, identity: WorkerIdentity, settings: FarmSettings
    ):
        self.ledger, self.publish = ledger, publish
        self.identity, self.settings = identity, settings

    def release(self, job_id: str, token: str, stage: Path | None) -> JobOutcome:
        """Hand the job back (SIGTERM): staging removed, lease released, job re-published."""
        if stage is not None:
            rmtree(stage)
        if self.ledger.release(job_id, token, "worker stopped (SIGTERM); handed back"):
            self.publish([job_id])
        return JobOutcome(job_id, Outcome.RELEASED)

    def fail(
        self,
        job_id: str,
        token: str,
        attempt: int,
        cls: FailureClass,
        message: str,
        *,
        fields: dict[str, Any] | None = None,
        final: bool = False,
    ) -> JobOutcome:
        """Record a failed attempt. A job the ledger queues again waits out its back-off
        there (published by the maintenance when due; at once when the back-off is 0):
        ``retry``. A refusal (no state) means this attempt had already lost the job."""
        retryable = not final and cls is not FailureClass.BAD_INPUT
        backoff = retry_backoff_s(self.settings, attempt) if retryable else 0.0
        state = patient(
            self.settings,
            lambda: self.ledger.fail(
                job_id, token, cls, message, fields=fields, final=final, backoff_s=backoff
            ),
        )
        detail = f"{cls.value}: {message}"
        if state is not None:
            self.count(succeeded=False)
        if state is JobState.QUEUED:
            if backoff <= 0:
                self.publish([job_id])
            else:
                detail += f" (retry in {backoff:.0f} s)"
            return JobOutcome(job_id, Outcome.RETRY, detail)
        return JobOutcome(job_id, Outcome.FAILED if state else Outcome.LOST, detail)

    def fail_owned(self, job: OwnedJob, cls: FailureClass, message: str, **kw: Any) -> JobOutcome:
        """:meth:`fail` for a claimed job."""
        return self.fail(job.job_id, job.token, job.attempt, cls, message, **kw)

    def record_render_failure(
        self, job: OwnedJob, result: JobResult, published_log: str | None
    ) -> JobOutcome:
        """A render that failed: its failure class decides whether the ledger retries it."""
        cls = result.failure_class or FailureClass.INTERNAL
        fields = result_fields(result, output=job.final, log_path=published_log)
        fields.pop("output")  # no video came of it
        return self.fail_owned(job, cls, result.message or "failed", fields=fields)

    def record_worker_error(self, job: OwnedJob, exc: Exception) -> JobOutcome:
        """An error of this process's own (not Blender's, not the storage's), failed as
        ``internal``; call it from the ``except`` block, so the log has the traceback.
        The outcome says ``failed`` even when the ledger has queued the job again."""
        log.exception("job %s failed inside the worker", job.job_id)
        message = f"worker error: {type(exc).__name__}: {exc}"
        out = self.fail_owned(job, FailureClass.INTERNAL, message)
        return (
            JobOutcome(job.job_id, Outcome.FAILED, str(exc))
            if out.outcome is not Outcome.LOST
            else out
        )

    def complete_simulation(
        self, job: OwnedJob, ws: Workspace, result: JobResult, published_log: str | None
    ) -> JobOutcome:
        """A finished simulation: publish its track to the output root (an upload for an
        object store; under a path Blender wrote it in place), while this attempt still
        owns the job; then complete it with its render jobs (one per variant, none when
        it kept no frame) and the subject's follow-up simulation, in one ledger step,
        and publish them to their queues. A failed upload raises StorageError: nothing
        is completed, and the simulation is retried as any storage failure is."""
        rec, spec = job.rec, job.planned
        local = ws.spec.cloth_track
        if local is None or not local.is_file() or not result.cloth_track_sha256:
            message = (
                f"the simulation reported success but wrote no cloth track at {local}"
                f" (for {track_location(job, ws)})"
            )
            return self.fail_owned(job, FailureClass.STORAGE, message)
        if ws.track_rel is None:
            track = str(local)  # planned as a path: Blender wrote it there
        else:
            # Not over the track of the attempt that took the job from this one.
            if not self._still_owner(job):
                return JobOutcome(rec.id, Outcome.LOST, "lease lost before the track was stored")
            track = job.root.publish_track(local, ws.track_rel)
        n = len(result.frames_written)
        renders = (
            render_jobs(
                job.run,
                spec,
                frames=n,
                segment_end=rec.segment_end,
                sequence_frames=rec.sequence_frames,
                previous=rec.id,
            )
            if n
            else []
        )
        follow = follow_up_job(
            job.run,
            spec,
            stop_frame=result.stop_frame,
            segment_end=rec.segment_end,
            sequence_frames=rec.sequence_frames,
            previous=rec.id,
        )
        fields = result_fields(result, output=track, log_path=published_log)
        fields["frames_done"] = 0  # frames are counted by the videos rendered from it
        return self._record_success(
            job, result, fields, Outcome.SUCCEEDED, follow, renders=renders, frames=0
        )

    def promote_and_complete(
        self, job: OwnedJob, stage: Path, result: JobResult, published_log: str | None
    ) -> JobOutcome:
        """Make the finished video visible, then complete the job. Promotion never replaces
        a complete video: one found in its place completes this job only if its manifest
        says it is this job's video (see :func:`already_promoted`)."""
        # Promote only while still the owner (asked again right before the video
        # becomes visible).
        started = time.monotonic()
        try:
            record_run_roots(job.root, job.planned)  # what its manifest is relative to
            promoted = job.root.promote(
                stage,
                job.key,
                still_owner=lambda: self._still_owner(job),
                frames=result.frames_written,  # a folder short of a frame is not promoted
            )
        finally:
            rmtree(stage)  # what is left of it (an object store's upload source)
            with contextlib.suppress(OSError):
                stage.parent.rmdir()  # the run's staging folder, once empty
        if promoted is Promotion.LOST:
            return JobOutcome(job.job_id, Outcome.LOST, "lease lost before promotion")
        if promoted is Promotion.EXISTS:
            done = already_promoted(job.root, job.key, job.planned)
            if done is None:
                msg = f"could not promote into {job.final}: another, different video is there"
                self.ledger.fail(job.job_id, job.token, FailureClass.STORAGE, msg, final=True)
                return JobOutcome(job.job_id, Outcome.FAILED, msg)
            outcome = Outcome.ALREADY_PROMOTED
            return self.complete(job, done, outcome=outcome, log_path=published_log)
        timings = result.timings.model_copy(update={"upload_s": time.monotonic() - started})
        result = result.model_copy(update={"timings": timings})
        return self.complete(job, result, outcome=Outcome.SUCCEEDED, log_path=published_log)

    def complete(
        self, job: OwnedJob, result: JobResult, *, outcome: Outcome, log_path: str | None
    ) -> JobOutcome:
        """Record the video as this job's and create the subject's follow-up job in the
        same ledger step, then publish the follow-up."""
        rec = job.rec
        # A split run's next video follows its simulation, not each render of it.
        follow = (
            None
            if job.planned.stage is JobStage.RENDER
            else follow_up_job(
                job.run,
                job.planned,
                stop_frame=result.stop_frame,
                segment_end=rec.segment_end,
                sequence_frames=rec.sequence_frames,
                previous=rec.id,
            )
        )
        fields = result_fields(result, output=job.final, log_path=log_path)
        frames = len(result.frames_written)
        return self._record_success(job, result, fields, outcome, follow, frames=frames)

    def _record_success(
        self,
        job: OwnedJob,
        result: JobResult,
        fields: dict[str, Any],
        outcome: Outcome,
        follow: PlannedJob | None,
        *,
        renders: Sequence[PlannedJob] = (),
        frames: int,
    ) -> JobOutcome:
        """Complete the job with its follow-up (and a simulation's renders) in one
        ledger step, then publish the jobs it created and count it."""
        rec = job.rec
        done = patient(
            self.settings,
            lambda: self.ledger.complete(
                rec.id, job.token, fields, outcome=outcome, follow_up=follow, renders=renders
            ),
        )
        if not done.accepted:
            return JobOutcome(rec.id, Outcome.LOST, "lease lost before completion")
        created = ([done.follow_up] if done.follow_up else []) + done.renders
        if created:
            self.publish(created)
        self.count(succeeded=True, frames=frames)
        return JobOutcome(rec.id, outcome, result.stop_reason.value, done.follow_up)

    def count(self, *, succeeded: bool, frames: int = 0) -> None:
        """This worker's own tally in the registry (informational: never fails a job)."""
        with contextlib.suppress(Exception):
            self.ledger.count_worker_job(self.identity.name, succeeded=succeeded, frames=frames)

    def _still_owner(self, job: OwnedJob) -> bool:
        return patient(self.settings, lambda: self.ledger.owns(job.job_id, job.token))
