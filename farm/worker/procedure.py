"""What a worker does with one "run job X" message.

1. Read the ledger. A job that is done, excluded, not queued or owned by a live
   attempt is dropped: the message is a duplicate (Celery delivers at least once).
   Before the claim, the gate (:mod:`farm.worker.gate`) may send the job elsewhere,
   refuse it once the worker is quarantined, or drained by an operator (the job goes
   back to the queue), or pause on a full disk.
2. Claim it: the ledger hands this attempt a fencing token and a lease
   (:mod:`farm.worker.lease`).
3. If its video was already promoted, complete it from the manifest without rendering.
4. Render it with :func:`farm.worker.execute.execute_job` in the attempt's workspace
   (:mod:`farm.worker.workspace`) while a heartbeat renews the lease; a lost lease or
   SIGTERM cancels the job, which kills Blender.
5. Promote and complete it, or record its failure (:mod:`farm.worker.finish`).

Every OSError of the worker's own disks and every failed upload is a ``storage``
failure (infrastructure: retried, never counted toward the content cap). SIGTERM
before or during the render hands the job back; once the render is done, the attempt
finishes its promotion and completion first.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import uuid
from typing import Any

from farm.broker.queues import serves
from farm.contract import FailureClass, JobResult, JobStage
from farm.scheduler.ledger import JobRecord, JobState, Ledger
from farm.settings import FarmSettings
from farm.storage.roots import StorageError
from farm.worker.blender_call import BlenderCall, ExecuteJob
from farm.worker.disk_guard import disk_fault, message_fault
from farm.worker.finish import JobFinisher, Publish, publish_log
from farm.worker.gate import ClaimGate
from farm.worker.identity import WorkerIdentity
from farm.worker.job_outcome import JobOutcome, Outcome
from farm.worker.job_record import UnreadableRecord, fail_unreadable, read_record
from farm.worker.lease import LEDGER_UNREACHABLE, Heartbeat, OwnedJob, Shutdown
from farm.worker.same_video import already_promoted, canonical_digest
from farm.worker.workspace import RunPlaces, Workspace, remove_work_dir, rmtree

__all__ = [
    "ExecuteJob",
    "JobOutcome",
    "JobProcessor",
    "Outcome",
    "Publish",
    "WorkerIdentity",
    "canonical_digest",
]

log = logging.getLogger("farm.worker")


def _describe_os_error(exc: OSError) -> str:
    """An OSError of a local disk as a storage failure's message: what, where, why."""
    where = f" {exc.filename}" if exc.filename else ""
    why = exc.strerror or str(exc)
    return f"local disk error{where}: {why} (errno {exc.errno})"


class JobProcessor:
    """Runs jobs for one worker process (one Celery pool child)."""

    def __init__(
        self,
        ledger: Ledger,
        publish: Publish,
        identity: WorkerIdentity,
        settings: FarmSettings | None = None,
        *,
        execute: ExecuteJob | None = None,
    ):
        self.ledger = ledger
        self.publish = publish
        self.identity = identity
        self.settings = settings or ledger.settings
        if execute is None:
            from farm.worker.execute import execute_job

            execute = execute_job
            if identity.blender_session:
                from farm.worker.blender_session import session_execute

                execute = session_execute()
        self.execute = execute
        self.places = RunPlaces(ledger, self.settings, identity)
        self.gate = ClaimGate(ledger, publish, identity, self.settings, self.places)
        self.finish = JobFinisher(ledger, publish, identity, self.settings)

    def process(self, job_id: str) -> JobOutcome:
        cancel = threading.Event()
        with Shutdown(cancel) as shutdown:
            return self._process(job_id, cancel, shutdown)

    def _process(self, job_id: str, cancel: threading.Event, shutdown: Shutdown) -> JobOutcome:
        led = self.ledger
        with contextlib.suppress(Exception):  # the consumer watch's evidence of life
            led.worker_took_task(self.identity.name)
        try:
            rec = read_record(led, job_id, self.places.run)
        except UnreadableRecord as bad:
            return fail_unreadable(led, bad, self.identity.owner())
        if rec is None:
            log.warning("dropping a message for unknown job %s", job_id)
            return JobOutcome(job_id, Outcome.DROPPED, "missing")
        if rec.state is not JobState.QUEUED and rec.state is not JobState.RUNNING:
            led.note(
                rec.run,
                job_id,
                "dropped",
                reason=f"state {rec.state.value}",
                worker=self.identity.name,
            )
            return JobOutcome(job_id, Outcome.DROPPED, rec.state.value)
        if not serves(self.identity.stages, rec.spec.stage):
            return self.gate.reroute(rec)
        if self.gate.quarantined is not None:
            return self.gate.stay_quarantined(job_id, cancel)
        held = self.gate.hold_while_drained(rec, cancel, shutdown)
        if held is not None:
            return held
        paused = self.gate.pause_while_disks_are_full(rec, cancel, shutdown)
        if paused is not None:
            return paused
        token = uuid.uuid4().hex
        owner = self.identity.owner()
        claim = led.claim(job_id, owner, token)
        if not claim.ok:
            led.note(
                rec.run,
                job_id,
                "dropped",
                reason=f"{claim.reason} {claim.detail}".strip(),
                worker=owner,
            )
            log.info(
                "dropping duplicate message for %s (%s %s)", job_id, claim.reason, claim.detail
            )
            return JobOutcome(job_id, Outcome.DROPPED, claim.reason)
        with contextlib.suppress(Exception):  # the registry is informational
            led.set_worker_job(self.identity.name, job_id)
        try:
            current = led.job(job_id) or rec
            return self._run_while_owned(current, token, claim.attempt, cancel, shutdown)
        except (StorageError, OSError) as exc:  # a disk or the store: retry later
            log.warning("job %s: storage failure: %s", job_id, exc)
            message = str(exc) if isinstance(exc, StorageError) else _describe_os_error(exc)
            fault = disk_fault(exc) or message_fault(message)
            if fault is not None:
                self.gate.ran_out_of_room(rec.run, fault)
            return self.finish.fail(job_id, token, claim.attempt, FailureClass.STORAGE, message)
        finally:
            with contextlib.suppress(Exception):
                led.set_worker_job(self.identity.name, None)

    def _run_while_owned(
        self,
        rec: JobRecord,
        token: str,
        attempt: int,
        cancel: threading.Event,
        shutdown: Shutdown,
    ) -> JobOutcome:
        """Steps 3 to 5 for a job this attempt has claimed: settle it without Blender when
        its plan or its place in the output root decides it, else prepare its inputs,
        render, promote and record it. The work dir goes afterwards whatever happened
        (unless ``keep_work_dirs``); a :class:`StorageError` is left to :meth:`_process`,
        which records it as an infrastructure failure."""
        if rec.plan_error:
            state = self.ledger.fail(rec.id, token, FailureClass.BAD_INPUT, rec.plan_error)
            return JobOutcome(rec.id, Outcome.FAILED, rec.plan_error if state else "stale")
        job = self.places.owned_job(rec, token, attempt)
        settled = self._settle_unrendered(job)
        if settled is not None:
            return settled
        if shutdown.requested:  # stopped before Blender started
            return self.finish.release(job.job_id, token, None)
        ws = self.places.prepare(job)
        hb = Heartbeat(self.ledger, job.job_id, token, self.settings.heartbeat_interval_s, cancel)
        try:
            unusable = self.places.unusable_track(job, ws)
            if unusable is not None:
                return self.finish.fail_owned(job, FailureClass.BAD_INPUT, unusable, final=True)
            return self._render_and_record(job, ws, hb, cancel, shutdown)
        except (StorageError, OSError):
            rmtree(ws.stage)
            raise
        except LEDGER_UNREACHABLE as exc:  # past lease.patient's patience: infrastructure
            rmtree(ws.stage)
            log.error(
                "job %s: the ledger stayed unreachable: %s; its lease will expire", job.job_id, exc
            )
            return JobOutcome(job.job_id, Outcome.LOST, f"ledger unreachable: {exc}")
        except Exception as exc:
            rmtree(ws.stage)
            return self.finish.record_worker_error(job, exc)
        finally:
            if not self.settings.keep_work_dirs:
                remove_work_dir(ws.work)

    def _settle_unrendered(self, job: OwnedJob) -> JobOutcome | None:
        """Complete or fail a job whose place in the output root is already taken, so that
        nothing is rendered twice or over another video; None: it is to be rendered."""
        # A redelivered job whose video is already in place is not rendered again.
        done = already_promoted(job.root, job.key, job.planned)
        if done is not None:
            return self.finish.complete(job, done, outcome=Outcome.ALREADY_PROMOTED, log_path=None)
        if job.root.occupied(job.key):
            msg = (
                f"{job.final} exists but is not this job's video (no readable meta.json with"
                " the same spec): remove it or use another output root"
            )
            state = self.ledger.fail(job.job_id, job.token, FailureClass.STORAGE, msg, final=True)
            return JobOutcome(job.job_id, Outcome.FAILED, msg if state else "stale")
        return None

    def _render_and_record(
        self,
        job: OwnedJob,
        ws: Workspace,
        hb: Heartbeat,
        cancel: threading.Event,
        shutdown: Shutdown,
    ) -> JobOutcome:
        """Render, then act on what the render, the lease and SIGTERM say: hand the job
        back, give it up as lost, record the failure, or promote and complete it."""
        result = self._execute(ws, hb, cancel)
        published_log = publish_log(job.root, ws.log_path, ws.rel_log)
        if shutdown.requested and not hb.lost.is_set() and not result.ok:
            return self.finish.release(job.job_id, job.token, ws.stage)  # a finished render is kept
        if hb.lost.is_set():
            rmtree(ws.stage)
            return JobOutcome(job.job_id, Outcome.LOST, "lease lost during the job")
        if not result.ok:
            rmtree(ws.stage)
            if result.failure_class is FailureClass.DEVICE:
                self.finish.count(succeeded=False)
                return self.gate.device_failed(job, result)
            self.gate.device_failures = 0
            fault = message_fault(result.message)
            if result.failure_class is FailureClass.STORAGE and fault is not None:
                self.gate.ran_out_of_room(job.rec.run, fault)
            return self.finish.record_render_failure(job, result, published_log)
        self.gate.device_failures = 0
        self.gate.disks.job_fit()
        if job.planned.stage is JobStage.SIMULATE:
            rmtree(ws.stage)  # a simulation has no video: its output is its track
            return self.finish.complete_simulation(job, ws, result, published_log)
        return self.finish.promote_and_complete(job, ws.stage, result, published_log)

    def _execute(self, ws: Workspace, hb: Heartbeat, cancel: threading.Event) -> JobResult:
        """Blender under the heartbeat: frame events renew the lease with the progress,
        and the heartbeat stops with Blender (a lost lease has set ``cancel``)."""

        def on_progress(event: dict[str, Any]) -> None:
            if event.get("stage") == "frame":
                hb.progress(int(event.get("done", 0)), event.get("total"))

        call = BlenderCall(
            on_progress=on_progress,
            cancel=cancel,
            timeout_s=self.settings.job_timeout_s,
            log_path=ws.log_path,
        )
        hb.start()
        try:
            return self.execute(ws.spec, ws.stage, call)
        finally:
            hb.stop()
