"""What a worker does with one "run job X" message.

1. Read the ledger. A job that is done, excluded, not queued or owned by a live
   attempt is dropped: the message is a duplicate (Celery delivers at least once).
2. Claim it: the ledger hands this attempt a fencing token and a lease.
3. If its video was already promoted (a redelivery after the worker died between
   promotion and completion, or a ledger that lost its last second), complete it
   from the manifest without rendering.
4. Render it with :func:`farm.worker.execute.execute_job` (Blender in its own process
   group) into a per-attempt work dir and a per-attempt staging folder, while a
   heartbeat thread renews the lease and reports frames done; if the lease is lost,
   the heartbeat cancels the job, which kills Blender.
5. Promote the staging folder into the output root (one rename, never over an
   existing video) only if this attempt still owns the job; complete it, creating
   the subject's follow-up job in the same ledger step, and publish the follow-up.

The output root is a path or an object store (:mod:`farm.storage.roots`): promotion is a
rename there, or an upload whose manifest goes last; a failed upload is an
infrastructure failure (``storage``) and the job is retried.

A split run's stage jobs name their cloth track relative to the output root (see
:mod:`farm.scheduler.plan`); the attempt's spec points Blender at a real file
(:meth:`~farm.storage.roots.OutputRoot.local_track_path`): the track in place under a
path root, a copy in the attempt's work folder for an object store. A finished
simulation's track is published (uploaded) while the attempt still owns the job, and
only then is the simulation completed, so its renders never start without their
track; a failed upload is a ``storage`` failure, retried, and completes nothing. A
render first fetches its track (downloads it) and checks it against the digest its
simulation recorded; a track that is gone or not the simulation's fails the render
for good (``bad_input``): rendering again cannot bring it back.

Failures are retried after a back-off (:mod:`farm.scheduler.backoff`): the ledger holds
the job and the maintenance publishes it when due. Every OSError of the worker's own
disks is a ``storage`` failure (infrastructure: it never counts toward the content
cap). Before each claim the worker checks its disks (:mod:`farm.worker.disk_guard`): a
full or read-only scratch disk or output root pauses it (the message goes back to the
queue for others, the registry says ``paused`` and why) until there is room again.
A worker whose render device fails ``device_failures_to_quarantine`` jobs in a row
quarantines itself: each of those jobs is handed back without using up its caps, and
from then on it claims nothing (the registry says ``quarantined``) until it is
restarted.

SIGTERM (the worker is being stopped) is caught from before the claim until the
attempt's outcome is in the ledger. While Blender runs, or before it starts, it kills
Blender's process group, removes the staging folder and hands the job back
(``release`` with the attempt's token), so another worker starts it at once instead
of after the lease expires. Once the render is done, the attempt finishes its
promotion and completion first (a SIGTERM there would otherwise lose a finished video).
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import signal
import socket
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from types import FrameType
from typing import Any, TypeVar

import redis

from farm.broker.queues import serves
from farm.contract import (
    DeviceSettings,
    FailureClass,
    JobResult,
    JobSpec,
    JobStage,
    RenderDevice,
)
from farm.errors import DataError
from farm.render.cloth_track import read_track
from farm.scheduler.backoff import retry_backoff_s
from farm.scheduler.ledger import JobRecord, JobState, Ledger
from farm.scheduler.plan import RunSettings, follow_up_job, is_simulation, render_jobs
from farm.settings import FarmSettings
from farm.storage.layout import VideoKey
from farm.storage.paths import cloth_track_rel, log_rel
from farm.storage.roots import LocalRoot, OutputRoot, Promotion, StorageError, check_rel
from farm.worker.disk_guard import DiskGuard, is_disk_error, says_disk_full

log = logging.getLogger("farm.worker")

Publish = Callable[[list[str]], None]
T = TypeVar("T")


def canonical_digest(spec: JobSpec) -> str:
    """The spec's digest without what differs between attempts of one job (the work
    directory, the device, and where the attempt's Blender found the cloth track: a
    manifest records the local copy an object-store render read, the ledger the track's
    name in the root): two renders with equal canonical digests are the same video.
    The track itself is the video's simulation, named by the spec's other fields, and
    a combined job (no track) keeps the digest it always had."""
    update: dict[str, Any] = {"output_dir": Path("/"), "device": DeviceSettings()}
    if spec.cloth_track is not None:
        update["cloth_track"] = Path(cloth_track_rel(spec.run, spec.split, spec.track_name))
    return spec.model_copy(update=update).digest()


@dataclass
class WorkerIdentity:
    """Who this worker is and what it renders on (from ``farm worker``'s options)."""

    name: str = field(default_factory=lambda: f"{socket.gethostname()}-{os.getpid()}")
    device: RenderDevice = RenderDevice.CPU
    gpu: int | None = None
    threads: int = 0
    work_root: Path | None = None  # None: the run's own work root under the output
    stages: str = "all"  # which jobs it runs (``farm worker --stages``; farm.broker.queues)
    blender_session: bool = False  # render jobs in one Blender (``--blender-session``)

    def owner(self) -> str:
        """The ledger's owner label for an attempt run by this process."""
        return f"{self.name}:{os.getpid()}"

    def device_settings(self) -> DeviceSettings:
        return DeviceSettings(device=self.device, gpu_index=self.gpu, threads=self.threads)


class Outcome(StrEnum):
    """How one message ended for this worker. A ``StrEnum`` so that each member equals,
    formats and serialises as the plain string that logs and the ledger's attempt
    records have always carried (``Outcome.SUCCEEDED == "succeeded"``)."""

    DROPPED = "dropped"  # a duplicate or stale message: nothing was run
    SUCCEEDED = "succeeded"
    ALREADY_PROMOTED = "already_promoted"  # completed from the manifest, not rendered
    FAILED = "failed"
    RETRY = "retry"  # failed, queued again and re-published
    RELEASED = "released"  # handed back on SIGTERM
    LOST = "lost"  # this attempt no longer held the lease


@dataclass
class JobOutcome:
    job_id: str
    outcome: Outcome
    detail: str = ""
    follow_up: str | None = None


@dataclass(frozen=True)
class _OwnedJob:
    """A job this attempt has claimed and where its video goes: what every step after
    the claim needs, gathered once (the planned spec is parsed from the record once)."""

    rec: JobRecord
    token: str
    attempt: int
    run: RunSettings
    root: OutputRoot
    key: VideoKey
    final: str  # the video's place in the output root, a path or a URL
    planned: JobSpec

    @property
    def job_id(self) -> str:
        return self.rec.id


@dataclass(frozen=True)
class _Workspace:
    """Where one attempt renders. Everything in it is named by the attempt's token, so
    an attempt never shares a work dir or staging folder with one that died mid-way."""

    work: Path  # Blender's work dir
    stage: Path  # the video is assembled here, then promoted
    rel_log: str  # the log's place in the output root
    log_path: Path  # the log while the attempt runs
    spec: JobSpec  # the planned spec, pointed at ``work``, its track and this device
    #: A stage job's cloth track relative to the output root; None for a combined job,
    #: and for a track planned as an absolute path (read and written where it says).
    track_rel: str | None = None


class _Shutdown:
    """SIGTERM while a job runs: remember it and cancel the job (Blender is killed)."""

    def __init__(self, cancel: threading.Event):
        self.cancel = cancel
        self.requested = False
        self._previous: Any = None

    def _handler(self, signum: int, frame: FrameType | None) -> None:
        self.requested = True
        self.cancel.set()

    def __enter__(self) -> _Shutdown:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGTERM, self._handler)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGTERM, self._previous)


class _Heartbeat(threading.Thread):
    """Renews the lease every interval; on loss, sets ``lost`` and cancels the job."""

    def __init__(
        self, ledger: Ledger, job_id: str, token: str, interval_s: float, cancel: threading.Event
    ):
        super().__init__(name=f"heartbeat {job_id}", daemon=True)
        self.ledger, self.job_id, self.token = ledger, job_id, token
        self.interval_s = interval_s
        self.cancel = cancel
        self.lost = threading.Event()
        self.stopped = threading.Event()
        self.frames_done: int | None = None
        self.frames_expected: int | None = None
        self._lock = threading.Lock()

    def progress(self, done: int, total: int | None) -> None:
        """Report progress now (also renews the lease)."""
        with self._lock:
            self.frames_done, self.frames_expected = done, total
        self.beat()

    def beat(self) -> bool:
        try:
            ok = self.ledger.heartbeat(
                self.job_id,
                self.token,
                frames_done=self.frames_done,
                frames_expected=self.frames_expected,
            )
        except Exception as exc:  # Redis away: keep rendering, try again next beat
            log.warning("heartbeat of %s failed: %s", self.job_id, exc)
            return True
        if not ok:
            log.warning("lease of %s lost: cancelling the job", self.job_id)
            self.lost.set()
            self.cancel.set()
        return ok

    def run(self) -> None:
        while not self.stopped.wait(self.interval_s):
            if not self.beat():
                return

    def stop(self) -> None:
        self.stopped.set()
        if self.is_alive() and threading.current_thread() is not self:
            self.join(timeout=10)


def _describe_os_error(exc: OSError) -> str:
    """An OSError of a local disk as a storage failure's message: what, where, why."""
    where = f" {exc.filename}" if exc.filename else ""
    why = exc.strerror or str(exc)
    return f"local disk error{where}: {why} (errno {exc.errno})"


def _rmtree(path: Path) -> None:
    shutil.rmtree(path, ignore_errors=True)


def _result_fields(result: JobResult, *, output: str, log_path: str | None) -> dict[str, Any]:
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


class JobProcessor:
    """Runs jobs for one worker process (one Celery pool child)."""

    def __init__(
        self,
        ledger: Ledger,
        publish: Publish,
        identity: WorkerIdentity,
        settings: FarmSettings | None = None,
        *,
        execute: Callable[..., JobResult] | None = None,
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
        self._runs: dict[str, RunSettings] = {}
        self._roots: dict[str, OutputRoot] = {}
        self.disks = DiskGuard(self.settings.min_free_mb)
        self.device_failures = 0  # in a row; reset by any job that got past its device
        self.quarantined: str | None = None  # why, once quarantined

    def _run(self, name: str) -> RunSettings:
        if name not in self._runs:
            run = self.ledger.get_run(name)
            if run is None:
                raise LookupError(f"run {name!r} is not in the ledger")
            self._runs[name] = run
        return self._runs[name]

    def _root(self, run: RunSettings) -> OutputRoot:
        if run.name not in self._roots:
            self._roots[run.name] = OutputRoot.open(run.output_root, self.settings)
        return self._roots[run.name]

    # -- the procedure -------------------------------------------------------------

    def process(self, job_id: str) -> JobOutcome:
        cancel = threading.Event()
        with _Shutdown(cancel) as shutdown:
            return self._process(job_id, cancel, shutdown)

    def _process(self, job_id: str, cancel: threading.Event, shutdown: _Shutdown) -> JobOutcome:
        led = self.ledger
        with contextlib.suppress(Exception):  # the consumer watch's evidence of life
            led.worker_took_task(self.identity.name)
        rec = led.job(job_id)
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
            return self._reroute(rec)
        if self.quarantined is not None:
            return self._stay_quarantined(job_id, cancel)
        paused = self._pause_while_disks_are_full(rec, cancel, shutdown)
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
            if is_disk_error(exc) or says_disk_full(message):
                self._ran_out_of_room(rec.run)
            return self._fail(job_id, token, claim.attempt, FailureClass.STORAGE, message)
        finally:
            with contextlib.suppress(Exception):
                led.set_worker_job(self.identity.name, None)

    def _release(self, job_id: str, token: str, stage: Path | None) -> JobOutcome:
        """Hand the job back (SIGTERM): staging removed, lease released, job re-published."""
        if stage is not None:
            _rmtree(stage)
        if self.ledger.release(job_id, token, "worker stopped (SIGTERM); handed back"):
            self.publish([job_id])
        return JobOutcome(job_id, Outcome.RELEASED)

    def _fail(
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
        state = self._patient(
            lambda: self.ledger.fail(
                job_id, token, cls, message, fields=fields, final=final, backoff_s=backoff
            )
        )
        detail = f"{cls.value}: {message}"
        if state is not None:
            self._count(succeeded=False)
        if state is JobState.QUEUED:
            if backoff <= 0:
                self.publish([job_id])
            else:
                detail += f" (retry in {backoff:.0f} s)"
            return JobOutcome(job_id, Outcome.RETRY, detail)
        return JobOutcome(job_id, Outcome.FAILED if state else Outcome.LOST, detail)

    def _patient(self, call: Callable[[], T]) -> T:
        """A ledger write that records finished work (ownership before promotion, the
        completion, the failure), retried while the ledger is unreachable or refuses
        this worker's credentials for up to a lease: a render that finished during a
        short outage is recorded instead of thrown away. After that the error goes up;
        the lease expires and the job is rendered again, or completed from its
        manifest if it was promoted."""
        deadline = time.monotonic() + self.settings.lease_s
        delay = 0.5
        while True:
            try:
                return call()
            except (redis.ConnectionError, redis.TimeoutError, redis.AuthenticationError):
                if time.monotonic() + delay > deadline:
                    raise
                log.warning("the ledger is unreachable; retrying in %.1f s", delay)
                time.sleep(delay)
                delay = min(delay * 2, 5.0)

    # -- pausing and quarantine --------------------------------------------------------

    def _set_worker_state(self, state: str, reason: str = "") -> None:
        """The worker's state in the registry (``paused``, ``quarantined``, or "")."""
        with contextlib.suppress(Exception):  # the registry is informational
            self.ledger.set_worker_fields(
                self.identity.name,
                state=state,
                state_reason=reason,
                state_since=int(time.time() * 1000) if state else "",
            )

    def _work_folders(self, run: RunSettings) -> list[Path]:
        """The local folders a job of ``run`` writes into on this worker."""
        root = self._root(run)
        folders = [self.identity.work_root or run.work_root()]
        if isinstance(root, LocalRoot):
            folders.append(root.path)
        return folders

    def _pause_while_disks_are_full(
        self, rec: JobRecord, cancel: threading.Event, shutdown: _Shutdown
    ) -> JobOutcome | None:
        """Claim nothing while a disk this job would write to is full or read-only: the
        message goes back to the queue (another worker may have room), and this pool
        process waits, holding no message, until the disk can take a job again or the
        worker is stopped. None: the disks are fine, go on."""
        try:
            folders = self._work_folders(self._run(rec.run))
        except (LookupError, StorageError):
            return None  # the claim path reports these
        problem = self.disks.problem(folders)
        if problem is None:
            return None
        log.error("%s: pausing, %s", self.identity.name, problem)
        self._send_back(rec, "dropped", f"worker paused: {problem}")
        self._set_worker_state("paused", problem)
        while problem is not None and not shutdown.requested:
            cancel.wait(self.settings.disk_check_interval_s)
            problem = self.disks.problem(folders)
        self._set_worker_state("")
        if problem is None:
            log.warning("%s: disks have room again, resuming", self.identity.name)
        return JobOutcome(rec.id, Outcome.DROPPED, "paused: disks full")

    def _ran_out_of_room(self, run: str) -> None:
        """A job of ``run`` ran out of room: the next claim waits for more than it had."""
        with contextlib.suppress(LookupError, StorageError, OSError):
            self.disks.ran_out(self._work_folders(self._run(run)))

    def _send_back(self, rec: JobRecord, event: str, reason: str) -> None:
        """Publish the job's message again, unrun (the ledger routes it to its stage's
        queue), and note why in the run's events."""
        self.publish([rec.id])
        self.ledger.note(rec.run, rec.id, event, reason=reason, worker=self.identity.name)

    def _reroute(self, rec: JobRecord) -> JobOutcome:
        """A job of a stage this worker does not run (a message published to the wrong
        queue: by hand, by an older farm, by a publisher without the ledger's routes)
        goes to its own stage's queue instead of being run here: a render worker must
        not simulate on a GPU node, nor a CPU simulation worker render."""
        stage = rec.spec.stage.value
        self._send_back(rec, "rerouted", f"a {stage} job; this worker runs {self.identity.stages}")
        log.info("job %s: a %s job, sent to its own queue", rec.id, rec.spec.stage.value)
        return JobOutcome(rec.id, Outcome.DROPPED, "rerouted")

    def _stay_quarantined(self, job_id: str, cancel: threading.Event) -> JobOutcome:
        """A quarantined worker takes no job: the message goes back to the queue, and
        this pool process waits for the worker to be stopped (an operator looks at the
        device, then restarts it), so it does not take the next message either."""
        self.publish([job_id])
        cancel.wait()  # set by SIGTERM
        return JobOutcome(job_id, Outcome.DROPPED, f"quarantined: {self.quarantined}")

    def _device_failed(self, job: _OwnedJob, result: JobResult) -> JobOutcome:
        """The render device failed (not the job): hand the job back without using up
        its caps, and quarantine this worker after enough such failures in a row."""
        self.device_failures += 1
        self._count(succeeded=False)
        reason = result.message or "render device failure"
        n, cap = self.device_failures, self.settings.device_failures_to_quarantine
        log.error("%s: device failure %d of %d in a row: %s", self.identity.name, n, cap, reason)
        if n >= cap:
            self.quarantined = f"{n} device failures in a row; last: {reason}"
            self._set_worker_state("quarantined", self.quarantined)
        handed_back = self.ledger.release(
            job.job_id, job.token, f"device failure on {self.identity.name}: {reason}"
        )
        if handed_back:
            self.publish([job.job_id])
        return JobOutcome(job.job_id, Outcome.RELEASED, f"device: {reason}")

    def _run_while_owned(
        self,
        rec: JobRecord,
        token: str,
        attempt: int,
        cancel: threading.Event,
        shutdown: _Shutdown,
    ) -> JobOutcome:
        """Steps 3 to 5 for a job this attempt has claimed: settle it without Blender when
        its plan or its place in the output root decides it, else prepare its inputs,
        render, promote and record it. The work dir goes afterwards whatever happened
        (unless ``keep_work_dirs``); a :class:`StorageError` is left to :meth:`_process`,
        which records it as an infrastructure failure."""
        if rec.plan_error:
            state = self.ledger.fail(rec.id, token, FailureClass.BAD_INPUT, rec.plan_error)
            return JobOutcome(rec.id, Outcome.FAILED, rec.plan_error if state else "stale")
        job = self._owned_job(rec, token, attempt)
        settled = self._settle_unrendered(job)
        if settled is not None:
            return settled
        if shutdown.requested:  # stopped before Blender started
            return self._release(job.job_id, token, None)
        ws = self._prepare_inputs(job, attempt)
        hb = _Heartbeat(self.ledger, job.job_id, token, self.settings.heartbeat_interval_s, cancel)
        try:
            unusable = self._fetch_track(job, ws)
            if unusable is not None:
                return unusable
            return self._render_and_record(job, ws, hb, cancel, shutdown)
        except (StorageError, OSError):
            _rmtree(ws.stage)
            raise
        except Exception as exc:
            _rmtree(ws.stage)
            return self._record_worker_error(job, exc)
        finally:
            if not self.settings.keep_work_dirs:
                self._remove_work_dir(ws.work)

    def _owned_job(self, rec: JobRecord, token: str, attempt: int) -> _OwnedJob:
        run = self._run(rec.run)
        root = self._root(run)
        key = VideoKey(rec.split, rec.sequence, rec.video)
        return _OwnedJob(rec, token, attempt, run, root, key, root.video_location(key), rec.spec)

    def _settle_unrendered(self, job: _OwnedJob) -> JobOutcome | None:
        """Complete or fail a job whose place in the output root is already taken, so that
        nothing is rendered twice or over another video; None: it is to be rendered."""
        # A redelivered job whose video is already in place is not rendered again.
        done = self._already_promoted(job.root, job.key, job.planned)
        if done is not None:
            return self._complete(job, done, outcome=Outcome.ALREADY_PROMOTED, log_path=None)
        if job.root.occupied(job.key):
            msg = (
                f"{job.final} exists but is not this job's video (no readable meta.json with"
                " the same spec): remove it or use another output root"
            )
            state = self.ledger.fail(job.job_id, job.token, FailureClass.STORAGE, msg, final=True)
            return JobOutcome(job.job_id, Outcome.FAILED, msg if state else "stale")
        return None

    def _prepare_inputs(self, job: _OwnedJob, attempt: int) -> _Workspace:
        """This attempt's work dir, staging folder, log and spec, after removing what
        earlier attempts of the job left behind (a killed worker cannot clean up)."""
        rec = job.rec
        # Scoped by run, then by attempt: the stale-folder clean-ups below remove only
        # what dead attempts of this same job left, never another run's folders.
        if self.identity.work_root is not None:
            work_root = self.identity.work_root / check_rel(rec.run)
        else:
            work_root = job.run.work_root()
        attempt_dir = f"attempt{attempt}.{job.token}"
        work = work_root / rec.split / rec.video / attempt_dir
        stage = job.root.staging_dir(work_root, rec.run, rec.video, attempt_dir)
        self._remove_stale_staging(stage, rec.video)
        self._remove_stale_work(work)
        rel_log = log_rel(rec.run, rec.split, rec.video, attempt)
        log_path = job.root.local_log_path(work_root, rel_log)
        log_path.parent.mkdir(parents=True, exist_ok=True)
        update: dict[str, Any] = {"output_dir": work, "device": self.identity.device_settings()}
        track_rel = None
        planned_track = job.planned.cloth_track
        if planned_track is not None:
            if planned_track.is_absolute():  # planned before tracks were named by key
                update["cloth_track"] = planned_track
            else:
                track_rel = check_rel(planned_track.as_posix())
                update["cloth_track"] = job.root.local_track_path(work, track_rel)
        spec = job.planned.model_copy(update=update)
        return _Workspace(work, stage, rel_log, log_path, spec, track_rel)

    def _fetch_track(self, job: _OwnedJob, ws: _Workspace) -> JobOutcome | None:
        """Before a render: its cloth track where its Blender reads it (downloaded from
        an object store), and the one its simulation recorded. A track that is gone, or
        is not the simulation's, fails the render for good, naming the track: rendering
        again cannot bring it back (its simulation succeeded, and is not run again).
        None: render. A store that cannot be read raises StorageError (retried)."""
        if job.planned.stage is not JobStage.RENDER:
            return None
        local = ws.spec.cloth_track
        assert local is not None  # a render's spec has one
        sim = job.rec.previous or "its simulation"
        where = self._track_location(job, ws)
        try:
            if ws.track_rel is not None:
                job.root.fetch_track(ws.track_rel, local)
            elif not local.is_file():
                raise FileNotFoundError(where)
        except FileNotFoundError:
            message = (
                f"the cloth track {where} is not in the output root: {sim} wrote it and"
                " succeeded, so rendering again cannot help; restore the track and"
                " `farm requeue` this job, or simulate the video again"
            )
            return self._fail(
                job.job_id, job.token, job.attempt, FailureClass.BAD_INPUT, message, final=True
            )
        expected = self._recorded_track_digest(job.rec)
        if expected is None:
            return None  # Blender's own read still checks the track's checksum
        try:
            _, digest = read_track(local)
        except DataError as exc:
            problem = str(exc)
        else:
            if digest == expected:
                return None
            problem = f"its digest {digest[:12]} is not the {expected[:12]} {sim} recorded"
        message = (
            f"the cloth track {where} is not the one {sim} wrote: {problem};"
            " simulate the video again"
        )
        return self._fail(
            job.job_id, job.token, job.attempt, FailureClass.BAD_INPUT, message, final=True
        )

    @staticmethod
    def _track_location(job: _OwnedJob, ws: _Workspace) -> str:
        """The stage job's track as messages and the ledger name it: its place in the
        output root (a path, or a URL that holds its key), or the path it was planned at."""
        if ws.track_rel is not None:
            return job.root.location_of(ws.track_rel)
        return str(ws.spec.cloth_track)

    def _recorded_track_digest(self, rec: JobRecord) -> str | None:
        """The cloth track digest the render's simulation recorded when it completed;
        None when there is no such record (a render planned by hand, a ledger that
        cannot be read now): the render then relies on the track's own checksum."""
        if not rec.previous or not is_simulation(rec.previous):
            return None
        try:
            sim = self.ledger.job(rec.previous)
            if sim is None or not sim.result_json:
                return None
            return JobResult.model_validate_json(sim.result_json).cloth_track_sha256
        except (redis.RedisError, ValueError) as exc:
            log.warning("job %s: could not read its simulation's record: %s", rec.id, exc)
            return None

    def _render_and_record(
        self,
        job: _OwnedJob,
        ws: _Workspace,
        hb: _Heartbeat,
        cancel: threading.Event,
        shutdown: _Shutdown,
    ) -> JobOutcome:
        """Render, then act on what the render, the lease and SIGTERM say: hand the job
        back, give it up as lost, record the failure, or promote and complete it."""
        result = self._execute(ws, hb, cancel)
        published_log = self._publish_log(job.root, ws.log_path, ws.rel_log)
        if shutdown.requested and not hb.lost.is_set() and not result.ok:
            return self._release(job.job_id, job.token, ws.stage)  # a finished render is kept
        if hb.lost.is_set():
            _rmtree(ws.stage)
            return JobOutcome(job.job_id, Outcome.LOST, "lease lost during the job")
        if not result.ok:
            _rmtree(ws.stage)
            if result.failure_class is FailureClass.DEVICE:
                return self._device_failed(job, result)
            self.device_failures = 0
            return self._record_render_failure(job, result, published_log)
        self.device_failures = 0
        self.disks.job_fit()
        if job.planned.stage is JobStage.SIMULATE:
            _rmtree(ws.stage)  # a simulation has no video: its output is its track
            return self._complete_simulation(job, ws, result, published_log)
        return self._promote_and_complete(job, ws.stage, result, published_log)

    def _complete_simulation(
        self, job: _OwnedJob, ws: _Workspace, result: JobResult, published_log: str | None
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
                f" (for {self._track_location(job, ws)})"
            )
            return self._fail(job.job_id, job.token, job.attempt, FailureClass.STORAGE, message)
        if ws.track_rel is None:
            track = str(local)  # planned as a path: Blender wrote it there
        else:
            # Not over the track of the attempt that took the job from this one.
            if not self._patient(lambda: self.ledger.owns(job.job_id, job.token)):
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
        fields = _result_fields(result, output=track, log_path=published_log)
        fields["frames_done"] = 0  # frames are counted by the videos rendered from it
        ok, created, new_renders = self._patient(
            lambda: self.ledger.complete_with_renders(
                rec.id, job.token, fields, follow_up=follow, renders=renders
            )
        )
        if not ok:
            return JobOutcome(rec.id, Outcome.LOST, "lease lost before completion")
        self.publish(([created] if created else []) + new_renders)
        self._count(succeeded=True)
        return JobOutcome(rec.id, Outcome.SUCCEEDED, result.stop_reason.value, created)

    def _execute(self, ws: _Workspace, hb: _Heartbeat, cancel: threading.Event) -> JobResult:
        """Blender under the heartbeat: frame events renew the lease with the progress,
        and the heartbeat stops with Blender (a lost lease has set ``cancel``)."""

        def on_progress(event: dict[str, Any]) -> None:
            if event.get("stage") == "frame":
                hb.progress(int(event.get("done", 0)), event.get("total"))

        hb.start()
        try:
            return self.execute(
                ws.spec,
                ws.stage,
                on_progress=on_progress,
                cancel=cancel,
                timeout_s=self.settings.job_timeout_s,
                log_path=ws.log_path,
            )
        finally:
            hb.stop()

    def _record_render_failure(
        self, job: _OwnedJob, result: JobResult, published_log: str | None
    ) -> JobOutcome:
        """A render that failed: its failure class decides whether the ledger retries it."""
        cls = result.failure_class or FailureClass.INTERNAL
        if cls is FailureClass.STORAGE and says_disk_full(result.message):
            self._ran_out_of_room(job.rec.run)
        fields = _result_fields(result, output=job.final, log_path=published_log)
        fields.pop("output")  # no video came of it
        message = result.message or "failed"
        return self._fail(job.job_id, job.token, job.attempt, cls, message, fields=fields)

    def _promote_and_complete(
        self, job: _OwnedJob, stage: Path, result: JobResult, published_log: str | None
    ) -> JobOutcome:
        """Make the finished video visible, then complete the job. Promotion never replaces
        a complete video: one found in its place completes this job only if its manifest
        says it is this job's video (see :meth:`_already_promoted`)."""
        # Promote only while still the owner (asked again right before the video
        # becomes visible).
        started = time.monotonic()
        try:
            promoted = job.root.promote(
                stage,
                job.key,
                still_owner=lambda: self._patient(lambda: self.ledger.owns(job.job_id, job.token)),
                frames=result.frames_written,  # a folder short of a frame is not promoted
            )
        finally:
            _rmtree(stage)  # what is left of it (an object store's upload source)
            with contextlib.suppress(OSError):
                stage.parent.rmdir()  # the run's staging folder, once empty
        if promoted is Promotion.LOST:
            return JobOutcome(job.job_id, Outcome.LOST, "lease lost before promotion")
        if promoted is Promotion.EXISTS:
            done = self._already_promoted(job.root, job.key, job.planned)
            if done is None:
                msg = f"could not promote into {job.final}: another, different video is there"
                self.ledger.fail(job.job_id, job.token, FailureClass.STORAGE, msg, final=True)
                return JobOutcome(job.job_id, Outcome.FAILED, msg)
            outcome = Outcome.ALREADY_PROMOTED
            return self._complete(job, done, outcome=outcome, log_path=published_log)
        timings = result.timings.model_copy(update={"upload_s": time.monotonic() - started})
        result = result.model_copy(update={"timings": timings})
        return self._complete(job, result, outcome=Outcome.SUCCEEDED, log_path=published_log)

    def _record_worker_error(self, job: _OwnedJob, exc: Exception) -> JobOutcome:
        """An error of this process's own (not Blender's, not the storage's), failed as
        ``internal``; call it from the ``except`` block, so the log has the traceback.
        The outcome says ``failed`` even when the ledger has queued the job again."""
        log.exception("job %s failed inside the worker", job.job_id)
        message = f"worker error: {type(exc).__name__}: {exc}"
        out = self._fail(job.job_id, job.token, job.attempt, FailureClass.INTERNAL, message)
        return (
            JobOutcome(job.job_id, Outcome.FAILED, str(exc))
            if out.outcome is not Outcome.LOST
            else out
        )

    def _complete(
        self,
        job: _OwnedJob,
        result: JobResult,
        *,
        outcome: Outcome,
        log_path: str | None,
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
        fields = _result_fields(result, output=job.final, log_path=log_path)
        ok, created = self._patient(
            lambda: self.ledger.complete(
                rec.id, job.token, fields, outcome=outcome, follow_up=follow
            )
        )
        if not ok:
            return JobOutcome(rec.id, Outcome.LOST, "lease lost before completion")
        if created:
            self.publish([created])
        self._count(succeeded=True, frames=len(result.frames_written))
        return JobOutcome(rec.id, outcome, result.stop_reason.value, created)

    def _count(self, *, succeeded: bool, frames: int = 0) -> None:
        """This worker's own tally in the registry (informational: never fails a job)."""
        with contextlib.suppress(Exception):
            self.ledger.count_worker_job(self.identity.name, succeeded=succeeded, frames=frames)

    @staticmethod
    def _already_promoted(root: OutputRoot, key: VideoKey, planned: JobSpec) -> JobResult | None:
        """The result recorded in the video's manifest, if it is this job's video (the
        manifest decides, never the presence of files: on an object store, files
        without a manifest are an interrupted upload)."""
        try:
            manifest = root.read_manifest(key)
        except DataError:
            return None
        if manifest is None or canonical_digest(manifest.spec) != canonical_digest(planned):
            return None
        return manifest.result

    @staticmethod
    def _publish_log(root: OutputRoot, local: Path, rel: str) -> str | None:
        """The attempt's log where operators find it (uploaded for an object store);
        a log that cannot be published is not worth failing the job over."""
        if not local.is_file():
            return None
        try:
            return root.publish_log(local, rel)
        except StorageError as exc:
            log.warning("could not publish the log %s: %s", local, exc)
            return str(local)

    @staticmethod
    def _remove_work_dir(work: Path) -> None:
        """The attempt's work dir, then the video's and the split's folders above it if
        that left them empty."""
        _rmtree(work)
        for parent in (work.parent, work.parent.parent):
            try:
                parent.rmdir()  # only if empty
            except OSError:
                break

    @staticmethod
    def _remove_stale_work(work: Path) -> None:
        """Work dirs of earlier attempts of this job (a killed worker cannot clean up)."""
        if work.parent.is_dir():
            for p in work.parent.iterdir():
                if p != work and p.is_dir():
                    _rmtree(p)

    @staticmethod
    def _remove_stale_staging(keep: Path, video: str) -> None:
        """Earlier attempts of this job that died mid-way left their staging folders
        (``<video>.attempt<N>.<token>`` beside this attempt's, in the run's own folder:
        nothing of another run is ever in reach)."""
        parent = keep.parent
        if not parent.is_dir():
            return
        for p in parent.glob(f"{video}.attempt*"):
            if p != keep and p.is_dir():
                _rmtree(p)
