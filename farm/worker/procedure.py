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
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

from farm.contract import DeviceSettings, FailureClass, JobResult, JobSpec, RenderDevice
from farm.errors import DataError
from farm.scheduler.ledger import JobRecord, JobState, Ledger
from farm.scheduler.plan import RunSettings, follow_up_job
from farm.settings import FarmSettings
from farm.storage.roots import OutputRoot, Promotion, StorageError, VideoKey, log_rel

log = logging.getLogger("farm.worker")

Publish = Callable[[list[str]], None]


def canonical_digest(spec: JobSpec) -> str:
    """The spec's digest without what differs between attempts of one job (the work
    directory and the device): two renders with equal canonical digests are the same
    video."""
    return spec.model_copy(update={"output_dir": Path("/"), "device": DeviceSettings()}).digest()


@dataclass
class WorkerIdentity:
    """Who this worker is and what it renders on (from ``farm worker``'s options)."""

    name: str = field(default_factory=lambda: f"{socket.gethostname()}-{os.getpid()}")
    device: RenderDevice = RenderDevice.CPU
    gpu: int | None = None
    threads: int = 0
    work_root: Path | None = None  # None: the run's own work root under the output

    def owner(self) -> str:
        """The ledger's owner label for an attempt run by this process."""
        return f"{self.name}:{os.getpid()}"

    def device_settings(self) -> DeviceSettings:
        return DeviceSettings(device=self.device, gpu_index=self.gpu, threads=self.threads)


@dataclass
class JobOutcome:
    job_id: str
    outcome: str  # dropped | succeeded | already_promoted | failed | retry | released | lost
    detail: str = ""
    follow_up: str | None = None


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


def _rmtree(path: Path) -> None:
    shutil.rmtree(path, ignore_errors=True)


def _result_fields(result: JobResult, *, output: str, log_path: str | None) -> dict[str, Any]:
    return {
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
        self.execute = execute
        self._runs: dict[str, RunSettings] = {}
        self._roots: dict[str, OutputRoot] = {}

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
        rec = led.job(job_id)
        if rec is None:
            log.warning("dropping a message for unknown job %s", job_id)
            return JobOutcome(job_id, "dropped", "missing")
        if rec.state is not JobState.QUEUED and rec.state is not JobState.RUNNING:
            led.note(
                rec.run,
                job_id,
                "dropped",
                reason=f"state {rec.state.value}",
                worker=self.identity.name,
            )
            return JobOutcome(job_id, "dropped", rec.state.value)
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
            return JobOutcome(job_id, "dropped", claim.reason)
        with contextlib.suppress(Exception):  # the registry is informational
            led.set_worker_job(self.identity.name, job_id)
        try:
            return self._owned(led.job(job_id) or rec, token, claim.attempt, cancel, shutdown)
        except StorageError as exc:  # the output root is unreachable: retry elsewhere
            log.warning("job %s: storage failure: %s", job_id, exc)
            state = led.fail(job_id, token, FailureClass.STORAGE, str(exc))
            if state is JobState.QUEUED:
                self.publish([job_id])
                return JobOutcome(job_id, "retry", f"storage: {exc}")
            return JobOutcome(job_id, "failed" if state else "lost", f"storage: {exc}")
        finally:
            with contextlib.suppress(Exception):
                led.set_worker_job(self.identity.name, None)

    def _release(self, job_id: str, token: str, stage: Path | None) -> JobOutcome:
        """Hand the job back (SIGTERM): staging removed, lease released, job re-published."""
        if stage is not None:
            _rmtree(stage)
        if self.ledger.release(job_id, token, "worker stopped (SIGTERM); handed back"):
            self.publish([job_id])
        return JobOutcome(job_id, "released")

    def _owned(
        self,
        rec: JobRecord,
        token: str,
        attempt: int,
        cancel: threading.Event,
        shutdown: _Shutdown,
    ) -> JobOutcome:
        led = self.ledger
        job_id = rec.id
        if rec.plan_error:
            state = led.fail(job_id, token, FailureClass.BAD_INPUT, rec.plan_error)
            return JobOutcome(job_id, "failed", rec.plan_error if state else "stale")
        run = self._run(rec.run)
        root = self._root(run)
        key = VideoKey(rec.split, rec.sequence, rec.video)
        final = root.video_location(key)
        planned = rec.spec

        # A redelivered job whose video is already in place is not rendered again.
        done = self._already_promoted(root, key, planned)
        if done is not None:
            return self._complete(
                rec, token, run, done, final, outcome="already_promoted", log_path=None
            )
        if root.occupied(key):
            msg = (
                f"{final} exists but is not this job's video (no readable meta.json with the"
                " same spec): remove it or use another output root"
            )
            state = led.fail(job_id, token, FailureClass.STORAGE, msg, final=True)
            return JobOutcome(job_id, "failed", msg if state else "stale")
        if shutdown.requested:  # stopped before Blender started
            return self._release(job_id, token, None)

        work_root = self.identity.work_root or run.work_root()
        work = work_root / rec.split / rec.video / token
        stage = root.staging_dir(work_root, rec.run, rec.video, token)
        self._remove_stale_staging(stage)
        self._remove_stale_work(work)
        rel_log = log_rel(rec.run, rec.split, rec.video, attempt)
        log_path = root.local_log_path(work_root, rel_log)
        log_path.parent.mkdir(parents=True, exist_ok=True)
        spec = planned.model_copy(
            update={"output_dir": work, "device": self.identity.device_settings()}
        )

        hb = _Heartbeat(led, job_id, token, self.settings.heartbeat_interval_s, cancel)

        def on_progress(event: dict[str, Any]) -> None:
            if event.get("stage") == "frame":
                hb.progress(int(event.get("done", 0)), event.get("total"))

        try:
            hb.start()
            try:
                result = self.execute(
                    spec,
                    stage,
                    on_progress=on_progress,
                    cancel=cancel,
                    timeout_s=self.settings.job_timeout_s,
                    log_path=log_path,
                )
            finally:
                hb.stop()
            published_log = self._publish_log(root, log_path, rel_log)
            if shutdown.requested and not hb.lost.is_set() and not result.ok:
                return self._release(job_id, token, stage)  # a finished render is kept
            if hb.lost.is_set():
                _rmtree(stage)
                return JobOutcome(job_id, "lost", "lease lost during the job")
            if not result.ok:
                _rmtree(stage)
                cls = result.failure_class or FailureClass.INTERNAL
                fields = _result_fields(result, output=final, log_path=published_log)
                fields.pop("output")
                state = led.fail(job_id, token, cls, result.message or "failed", fields=fields)
                if state is JobState.QUEUED:
                    self.publish([job_id])
                    return JobOutcome(job_id, "retry", f"{cls.value}: {result.message}")
                return JobOutcome(
                    job_id, "failed" if state else "lost", f"{cls.value}: {result.message}"
                )
            # Promote only while still the owner (asked again right before the video
            # becomes visible); promotion never replaces a complete video.
            promoted = root.promote(stage, key, still_owner=lambda: led.owns(job_id, token))
            _rmtree(stage)  # what is left of it (an object store's upload source)
            if promoted is Promotion.LOST:
                return JobOutcome(job_id, "lost", "lease lost before promotion")
            if promoted is Promotion.EXISTS:
                done = self._already_promoted(root, key, planned)
                if done is None:
                    msg = f"could not promote into {final}: another, different video is there"
                    state = led.fail(job_id, token, FailureClass.STORAGE, msg, final=True)
                    return JobOutcome(job_id, "failed", msg)
                return self._complete(
                    rec,
                    token,
                    run,
                    done,
                    final,
                    outcome="already_promoted",
                    log_path=published_log,
                )
            return self._complete(
                rec, token, run, result, final, outcome="succeeded", log_path=published_log
            )
        except StorageError:
            _rmtree(stage)
            raise
        except Exception as exc:
            _rmtree(stage)
            log.exception("job %s failed inside the worker", job_id)
            state = led.fail(
                job_id, token, FailureClass.INTERNAL, f"worker error: {type(exc).__name__}: {exc}"
            )
            if state is JobState.QUEUED:
                self.publish([job_id])
            return JobOutcome(job_id, "failed", str(exc))
        finally:
            if not self.settings.keep_work_dirs:
                _rmtree(work)
                for parent in (work.parent, work.parent.parent):
                    try:
                        parent.rmdir()  # only if empty
                    except OSError:
                        break

    def _complete(
        self,
        rec: JobRecord,
        token: str,
        run: RunSettings,
        result: JobResult,
        final: str,
        *,
        outcome: str,
        log_path: str | None,
    ) -> JobOutcome:
        follow = follow_up_job(
            run,
            rec.spec,
            stop_frame=result.stop_frame,
            segment_end=rec.segment_end,
            sequence_frames=rec.sequence_frames,
            previous=rec.id,
        )
        fields = _result_fields(result, output=final, log_path=log_path)
        ok, created = self.ledger.complete(rec.id, token, fields, outcome=outcome, follow_up=follow)
        if not ok:
            return JobOutcome(rec.id, "lost", "lease lost before completion")
        if created:
            self.publish([created])
        return JobOutcome(rec.id, outcome, result.stop_reason.value, created)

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
    def _remove_stale_work(work: Path) -> None:
        """Work dirs of earlier attempts of this job (a killed worker cannot clean up)."""
        if work.parent.is_dir():
            for p in work.parent.iterdir():
                if p != work and p.is_dir():
                    _rmtree(p)

    @staticmethod
    def _remove_stale_staging(keep: Path) -> None:
        """Earlier attempts of this job that died mid-way left their staging folders
        (``<video>.<token>`` beside this attempt's)."""
        parent = keep.parent
        if not parent.is_dir():
            return
        video = keep.name.rsplit(".", 1)[0]
        for p in parent.glob(f"{video}.*"):
            if p != keep and p.is_dir():
                _rmtree(p)
