"""What a worker checks before it claims a job, and what it does instead: send a job of
another stage to its own queue, wait (paused) while a disk it would write to is full or
read-only, take nothing once its render device has failed too often in a row
(quarantined). The worker's state in the registry says which.
"""

from __future__ import annotations

import contextlib
import logging
import threading

import redis

from farm.contract import JobResult
from farm.scheduler.ledger import JobRecord, JobState, Ledger, WorkerCommand, WorkerControl
from farm.settings import FarmSettings
from farm.storage.roots import StorageError
from farm.worker.disk_guard import DiskFault, DiskGuard
from farm.worker.finish import Publish
from farm.worker.identity import WorkerIdentity
from farm.worker.job_outcome import JobOutcome, Outcome
from farm.worker.lease import OwnedJob, Shutdown
from farm.worker.workspace import RunPlaces

log = logging.getLogger("farm.worker")

#: How often a pool process that holds off (drained, quarantined) reads its control key.
CONTROL_POLL_S = 1.0


class ClaimGate:
    """The checks before a claim, with what they remember: the disks' state, the device
    failures in a row and, once quarantined, why."""

    def __init__(
        self,
        ledger: Ledger,
        publish: Publish,
        identity: WorkerIdentity,
        settings: FarmSettings,
        places: RunPlaces,
    ):
        self.ledger, self.publish, self.identity = ledger, publish, identity
        self.settings, self.places = settings, places
        self.disks = DiskGuard(settings.min_free_mb)
        self.device_failures = 0  # in a row; reset by any job that got past its device
        self.quarantined: str | None = None  # why, once quarantined
        self.quarantined_at_ms = 0
        self._started_at_ms: int | None = None  # the worker's, from its registry entry

    def set_worker_state(self, state: str, reason: str = "") -> None:
        """The worker's state in the registry (``paused``, ``quarantined``, or "")."""
        with contextlib.suppress(Exception):  # the registry is informational
            self.ledger.set_worker_fields(
                self.identity.name,
                state=state,
                state_reason=reason,
                state_since=self.ledger.now_ms() if state else "",
            )

    def pause_while_disks_are_full(
        self, rec: JobRecord, cancel: threading.Event, shutdown: Shutdown
    ) -> JobOutcome | None:
        """Claim nothing while a disk this job would write to is full or read-only: the
        message goes back to the queue (another worker may have room), and this pool
        process waits, holding no message, until the disk can take a job again or the
        worker is stopped. None: the disks are fine, go on."""
        try:
            folders = self.places.work_folders(self.places.run(rec.run))
        except (LookupError, StorageError):
            return None  # the claim path reports these
        found = self.disks.fault(folders)
        if found is None:
            return None
        fault, problem = found
        log.error("%s: pausing, %s", self.identity.name, problem)
        self._send_back(rec, "dropped", f"worker paused: {problem}")
        self.set_worker_state("paused", problem)
        while found is not None and not shutdown.requested:
            cancel.wait(self.settings.disk_check_interval_s)
            found = self.disks.fault(folders)
            if found is not None and found[0] is not fault:  # say what it waits for now
                fault, problem = found
                self.set_worker_state("paused", problem)
        self.set_worker_state("")
        if found is None:
            again = "have room" if fault is DiskFault.FULL else "are writable"
            log.warning("%s: disks %s again, resuming", self.identity.name, again)
        if fault is DiskFault.FULL:
            return JobOutcome(rec.id, Outcome.DROPPED, "paused: disks full")
        return JobOutcome(rec.id, Outcome.DROPPED, "paused: disks not writable")

    def ran_out_of_room(self, run: str, fault: DiskFault = DiskFault.FULL) -> None:
        """A job of ``run`` met a full (or unwritable) disk: after a full one the next
        claim waits for more room than it had; an unwritable one only has to take writes
        again."""
        with contextlib.suppress(LookupError, StorageError, OSError):
            self.disks.ran_out(self.places.work_folders(self.places.run(run)), fault)

    def _send_back(self, rec: JobRecord, event: str, reason: str) -> None:
        """Publish the job's message again, unrun (the ledger routes it to its stage's
        queue), and note why in the run's events."""
        self.publish([rec.id])
        self.ledger.note(rec.run, rec.id, event, reason=reason, worker=self.identity.name)

    def reroute(self, rec: JobRecord) -> JobOutcome:
        """A job of a stage this worker does not run (a message published to the wrong
        queue: by hand, by an older farm, by a publisher without the ledger's routes)
        goes to its own stage's queue instead of being run here: a render worker must
        not simulate on a GPU node, nor a CPU simulation worker render."""
        stage = rec.spec.stage.value
        self._send_back(rec, "rerouted", f"a {stage} job; this worker runs {self.identity.stages}")
        log.info("job %s: a %s job, sent to its own queue", rec.id, rec.spec.stage.value)
        return JobOutcome(rec.id, Outcome.DROPPED, "rerouted")

    def operator_hold(self) -> WorkerControl | None:
        """The operator's drain or stop of this worker, if one is in force. A drain holds
        until a resume, across restarts of a worker of the same name; a stop only for
        the process it was given to (a worker restarted under its name runs)."""
        ctl = self.ledger.worker_control(self.identity.name)
        if ctl is None or ctl.command is WorkerCommand.RESUME:
            return None
        if ctl.command is WorkerCommand.STOP and ctl.at_ms < self._worker_started_at_ms():
            return None
        return ctl

    def _worker_started_at_ms(self) -> int:
        if self._started_at_ms is None:
            raw = self.ledger.worker_fields(self.identity.name).get("started_at", "")
            self._started_at_ms = int(raw) if raw.isdigit() else 0
        return self._started_at_ms

    def hold_while_drained(
        self, rec: JobRecord, cancel: threading.Event, shutdown: Shutdown
    ) -> JobOutcome | None:
        """Claim nothing while an operator has drained this worker (or is stopping it).
        The job's message is published again first, so it waits in the queue for
        another worker and nothing is lost (the message this process took is acked
        only after that); then this pool process waits, taking no other message, until
        the worker is resumed or stopped. None: no hold, go on."""
        try:
            ctl = self.operator_hold()
        except redis.RedisError:
            return None  # the claim that follows meets the same Redis, and says so
        if ctl is None:
            return None
        if rec.state is JobState.QUEUED:  # a running job's duplicate message is dropped
            self._send_back(rec, "dropped", f"worker {ctl.command.value} (by {ctl.by})")
        log.info("%s: %s by %s: job %s left to others", self.identity.name, ctl.command.value,
                 ctl.by, rec.id)  # fmt: skip
        while not shutdown.requested and not cancel.wait(CONTROL_POLL_S):
            with contextlib.suppress(Exception):  # a Redis away: keep holding
                if self.operator_hold() is None:
                    log.warning("%s: resumed, claiming again", self.identity.name)
                    break
        return JobOutcome(rec.id, Outcome.DROPPED, f"worker {ctl.command.value}")

    def stay_quarantined(self, job_id: str, cancel: threading.Event) -> JobOutcome:
        """A quarantined worker takes no job: the message goes back to the queue, and
        this pool process waits, so it does not take the next message either, until
        the worker is stopped or an operator resumes it (``farm workers resume``) and
        its device probe passes again (the worker's main process runs it and notes
        ``probe_passed_at`` in its registry entry)."""
        self.publish([job_id])
        while not cancel.wait(CONTROL_POLL_S):  # set by SIGTERM
            with contextlib.suppress(Exception):
                raw = self.ledger.worker_fields(self.identity.name).get("probe_passed_at", "")
                if raw.isdigit() and int(raw) > self.quarantined_at_ms:
                    log.warning("%s: device probe passed again, claiming", self.identity.name)
                    why = self.quarantined
                    self.quarantined, self.device_failures = None, 0
                    return JobOutcome(job_id, Outcome.DROPPED, f"was quarantined: {why}")
        return JobOutcome(job_id, Outcome.DROPPED, f"quarantined: {self.quarantined}")

    def device_failed(self, job: OwnedJob, result: JobResult) -> JobOutcome:
        """The render device failed (not the job): hand the job back without using up
        its caps, and quarantine this worker after enough such failures in a row."""
        self.device_failures += 1
        reason = result.message or "render device failure"
        n, cap = self.device_failures, self.settings.device_failures_to_quarantine
        log.error("%s: device failure %d of %d in a row: %s", self.identity.name, n, cap, reason)
        if n >= cap:
            self.quarantined = f"{n} device failures in a row; last: {reason}"
            self.quarantined_at_ms = self.ledger.now_ms()
            self.set_worker_state("quarantined", self.quarantined)
        handed_back = self.ledger.release(
            job.job_id, job.token, f"device failure on {self.identity.name}: {reason}"
        )
        if handed_back:
            self.publish([job.job_id])
        return JobOutcome(job.job_id, Outcome.RELEASED, f"device: {reason}")
