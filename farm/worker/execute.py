"""Run one job on this machine: the Blender process, then compositing and the manifest.

This is the worker's whole job minus the ledger: the farm's Celery task calls
:func:`execute_job` and promotes the staging folder when it still owns the job.
Blender runs as ``python -m blender_jobs job.json`` in its own process group, so a
timeout or a cancel can kill it together with anything it started, and its memory
and crashes stay out of the caller.

A render worker may instead keep one Blender for its render-stage jobs
(:mod:`farm.worker.blender_session`, ``farm worker --blender-session``): the job is
supervised the same way (:func:`supervise_blender`: work dir, log, OOM evidence,
:func:`_outcome`), only the process that runs it (:data:`Drive`) differs.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

import cv2

from farm.contract import (
    PROGRESS_PREFIX,
    RENDER_PATTERN,
    RESULT_FILE,
    RESULT_LINE_PREFIX,
    SPEC_FILE,
    FailureClass,
    JobResult,
    JobSpec,
    JobStage,
    StopReason,
)
from farm.errors import DataError, StorageError
from farm.labels.gt_check import check_labels
from farm.render import compositing
from farm.render.job_inputs import INPUTS_FILE, JobInputs
from farm.storage.layout import ManifestFrame, write_manifest
from farm.util.child_process import popen_group, stop_group

if TYPE_CHECKING:
    from farm.labels.labels_file import VideoLabels
    from farm.worker.blender_session import BlenderSession

#: Seconds between SIGTERM and SIGKILL of the Blender process group.
KILL_GRACE_S = 10.0
_POLL_S = 0.2
_TAIL_LINES = 40

ProgressCallback = Callable[[dict[str, Any]], None]


#: Where the cgroup file systems are mounted. Read through :func:`cgroup_oom_counter`,
#: whose ``root`` parameter (and :func:`run_blender`'s ``cgroup_root``) lets a test point
#: it at a fake tree.
CGROUP_ROOT = Path("/sys/fs/cgroup")
#: This process's cgroups, one ``id:controllers:path`` line per hierarchy.
PROC_SELF_CGROUP = Path("/proc/self/cgroup")


@dataclass(frozen=True)
class OomCounter:
    """One reading of a cgroup's out-of-memory counter: the file and its value.

    Two readings are comparable only when they come from the same file (a v2
    ``memory.events`` and a v1 ``memory.failcnt`` count different things)."""

    source: Path
    count: int


def _own_cgroup_paths(proc_cgroup: Path) -> tuple[str | None, str | None]:
    """(cgroup v2 path, cgroup v1 memory controller path) of this process, relative to
    their mounts; None where ``proc_cgroup`` names none (or cannot be read)."""
    v2 = v1 = None
    try:
        lines = proc_cgroup.read_text().splitlines()
    except OSError:
        return None, None
    for line in lines:
        parts = line.split(":", 2)
        if len(parts) != 3:
            continue
        _, controllers, rel = parts
        if controllers == "":
            v2 = rel.lstrip("/")
        elif "memory" in controllers.split(","):
            v1 = rel.lstrip("/")
    return v2, v1


def _keyed_count(path: Path, key: str) -> int | None:
    """The value of ``key`` in a flat-keyed cgroup file (``key value`` per line)."""
    try:
        for line in path.read_text().splitlines():
            name, _, value = line.partition(" ")
            if name == key:
                return int(value)
    except (OSError, ValueError):
        return None
    return None


def _plain_count(path: Path) -> int | None:
    """The integer a one-value cgroup file holds (``memory.failcnt``)."""
    try:
        return int(path.read_text().strip())
    except (OSError, ValueError):
        return None


def cgroup_oom_counter(
    root: Path | None = None, *, proc_cgroup: Path = PROC_SELF_CGROUP
) -> OomCounter | None:
    """This process's cgroup out-of-memory counter, or None where none can be read.

    Blender runs in its worker's cgroup, so a kernel OOM kill of it is counted here:

    - cgroup v2: ``oom_kill`` in ``memory.events`` (hierarchical: kills in child groups
      count too);
    - cgroup v1: ``oom_kill`` in ``memory/.../memory.oom_control`` (kernel 4.13 and
      later), else ``memory/.../memory.failcnt`` (the times the limit was hit, the only
      evidence older kernels give).

    The process's own group (from ``/proc/self/cgroup``) is tried first, then the root
    of the mount, which is the container's own group under a cgroup namespace.
    """
    root = CGROUP_ROOT if root is None else root
    v2, v1 = _own_cgroup_paths(proc_cgroup)
    for rel in dict.fromkeys([v2, ""] if v2 else [""]):
        events = root / rel / "memory.events" if rel else root / "memory.events"
        count = _keyed_count(events, "oom_kill")
        if count is not None:
            return OomCounter(events, count)
    for rel in dict.fromkeys([v1, ""] if v1 else [""]):
        group = root / "memory" / rel if rel else root / "memory"
        control = group / "memory.oom_control"
        count = _keyed_count(control, "oom_kill")
        if count is not None:
            return OomCounter(control, count)
        failcnt = group / "memory.failcnt"
        count = _plain_count(failcnt)
        if count is not None:
            return OomCounter(failcnt, count)
    return None


def signal_death_class(
    signum: int, before: OomCounter | None, after: OomCounter | None
) -> FailureClass:
    """The failure class of a Blender process that died of ``signum`` without a result.

    Out of memory only with evidence: a SIGKILL while the cgroup's OOM counter (the same
    file, read before the start and after the death) went up. A SIGKILL without that
    evidence (no counter readable, e.g. no memory controller, or an unchanged one) is a
    kill like any other: a person's ``kill -9``, a container runtime, a host's own OOM
    killer outside this cgroup. Every other signal is a kill too.
    """
    if signum != signal.SIGKILL or before is None or after is None:
        return FailureClass.KILLED
    if before.source != after.source or after.count <= before.count:
        return FailureClass.KILLED
    return FailureClass.OUT_OF_MEMORY


def os_error_text(exc: OSError, where: Path | str | None = None) -> str:
    """``PATH: [ENOSPC] No space left on device``: the file (the error's own, else
    ``where``) and the errno's name and text, for a storage failure's message."""
    path = exc.filename if exc.filename is not None else where
    if exc.errno is not None:
        reason = f"[{errno.errorcode.get(exc.errno, exc.errno)}] {os.strerror(exc.errno)}"
    else:
        reason = str(exc) or type(exc).__name__
    return reason if path is None else f"{path}: {reason}"


class JobLog:
    """The job's log file, written by the thread that reads Blender's output.

    A log that cannot be written (a full, read-only or over-quota disk) must not stop
    that thread: Blender would block on a full pipe and the job would end as a timeout
    on a healthy machine. So a failed write stops the logging, never the reading, and
    the first error is kept in :attr:`error` for :func:`run_blender` to fail the job as
    ``storage`` at the end. A write after :meth:`close` (the reader may outlive the
    join's timeout when a grandchild holds the pipe open) is dropped, not raised.
    """

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self.error: OSError | None = None
        self._lock = threading.Lock()
        self._fh: TextIO | None = None
        if path is not None:
            self._fh = path.open("a", encoding="utf-8", errors="replace")

    def write(self, text: str) -> None:
        with self._lock:
            if self._fh is None:
                return
            try:
                self._fh.write(text)
                self._fh.flush()
            except OSError as exc:
                self.error = exc
                self._drop()
            except ValueError:  # closed under us (not through close()): stop writing
                self._fh = None

    def close(self) -> None:
        with self._lock:
            if self._fh is None:
                return
            try:
                self._fh.close()
            except OSError as exc:
                if self.error is None:
                    self.error = exc
            finally:
                self._fh = None

    def _drop(self) -> None:
        """Close after a failed write; what is still buffered cannot be written either."""
        fh, self._fh = self._fh, None
        if fh is not None:
            with contextlib.suppress(OSError, ValueError):
                fh.close()


@dataclass
class JobOutput:
    """Where one job's Blender output goes, line by line: its log, the tail kept for
    messages, the progress callback, and the result lines (the result Blender prints
    when it could not write ``result.json``). One per job, whichever process runs it
    (a fresh one, or a session: :mod:`farm.worker.blender_session`)."""

    log: JobLog
    on_progress: ProgressCallback | None = None
    tail: deque[str] = field(default_factory=lambda: deque(maxlen=_TAIL_LINES))
    results: list[str] = field(default_factory=list)

    def take(self, line: str) -> None:
        """One line of output. Nothing here may raise: the pipe must be drained."""
        self.log.write(line)
        if line.startswith(RESULT_LINE_PREFIX):
            self.results.append(line[len(RESULT_LINE_PREFIX) :])
            return
        self.tail.append(line.rstrip("\n"))
        if line.startswith(PROGRESS_PREFIX) and self.on_progress is not None:
            try:
                event = json.loads(line[len(PROGRESS_PREFIX) :])
            except json.JSONDecodeError:
                return
            try:
                self.on_progress(event)
            except Exception as exc:  # a callback bug must not stall the job's output
                self.log.write(f"farm.worker.execute: on_progress raised {exc!r}\n")


def _pump(
    stream: TextIO,
    log: JobLog,
    tail: deque[str],
    on_progress: ProgressCallback | None,
    results: list[str],
) -> None:
    """Read Blender's output to its end: into the log, the tail kept for messages, the
    progress callback, and ``results`` (the result line Blender prints when it could
    not write ``result.json``). Nothing here may raise: the pipe must be drained."""
    output = JobOutput(log, on_progress, tail, results)
    for line in stream:
        output.take(line)


class Watch:
    """Why a running job must be killed now, if it must: its cancel event (the lease is
    lost, the worker is stopping) or its timeout, counted from ``started``."""

    def __init__(
        self, cancel: threading.Event | None, timeout_s: float | None, started: float
    ) -> None:
        self.cancel, self.timeout_s, self.started = cancel, timeout_s, started

    def verdict(self) -> FailureClass | None:
        if self.cancel is not None and self.cancel.is_set():
            return FailureClass.KILLED
        if self.timeout_s is not None and time.monotonic() - self.started > self.timeout_s:
            return FailureClass.TIMEOUT
        return None


#: Runs Blender on a prepared job file until the job is over, its output into the
#: :class:`JobOutput`, killing it when the :class:`Watch` says so; returns the exit
#: status (negative: the signal it died of) and why it was killed (None: not by us).
Drive = Callable[[Path, JobOutput, Watch], tuple[int, FailureClass | None]]


def run_blender(
    spec: JobSpec,
    *,
    on_progress: ProgressCallback | None = None,
    cancel: threading.Event | None = None,
    timeout_s: float | None = None,
    log_path: Path | None = None,
    cgroup_root: Path | None = None,
) -> JobResult:
    """Run the Blender process for ``spec`` and return its result (never raises for
    what happened inside Blender: a death without ``result.json`` becomes an error
    result classed killed / out_of_memory / timeout / internal).

    A local disk that fails (the work dir cannot be made or the spec written, the log
    cannot be written, ``result.json`` cannot be read) is a ``storage`` failure, which
    does not count toward the job's cap: the same job on a healthy disk can succeed.
    ``cgroup_root`` is where the cgroup files that tell an OOM kill apart are read
    (:func:`cgroup_oom_counter`; default :data:`CGROUP_ROOT`).
    """
    return supervise_blender(
        spec,
        fresh_process,
        on_progress=on_progress,
        cancel=cancel,
        timeout_s=timeout_s,
        log_path=log_path,
        cgroup_root=cgroup_root,
    )


def fresh_process(
    job_file: Path, output: JobOutput, watch: Watch
) -> tuple[int, FailureClass | None]:
    """:data:`Drive` with a process of its own: ``python -m blender_jobs JOB.json``, its
    whole process group killed (SIGTERM, then SIGKILL) when the watch says so."""
    why_killed: FailureClass | None = None
    proc = popen_group([sys.executable, "-m", "blender_jobs", str(job_file)])
    reader = threading.Thread(
        target=_pump,
        args=(proc.stdout, output.log, output.tail, output.on_progress, output.results),
        daemon=True,
    )
    reader.start()
    while proc.poll() is None:
        why_killed = watch.verdict()
        if why_killed is not None:
            stop_group(proc, KILL_GRACE_S)
            break
        time.sleep(_POLL_S)
    rc = proc.wait()
    reader.join(timeout=30)
    return rc, why_killed


def supervise_blender(
    spec: JobSpec,
    drive: Drive,
    *,
    on_progress: ProgressCallback | None = None,
    cancel: threading.Event | None = None,
    timeout_s: float | None = None,
    log_path: Path | None = None,
    cgroup_root: Path | None = None,
) -> JobResult:
    """:func:`run_blender` with the process that runs the job left to ``drive`` (a fresh
    one: :func:`fresh_process`; a session's: :mod:`farm.worker.blender_session`): the
    work dir, the log, the OOM evidence and the result are the same either way."""
    started = time.monotonic()
    out = Path(spec.output_dir)
    job_file = out / SPEC_FILE
    result_file = out / RESULT_FILE
    at = out  # the path each step works on: a write through an open file names none
    try:
        out.mkdir(parents=True, exist_ok=True)
        at = job_file
        job_file.write_text(spec.model_dump_json(indent=2))
        at = result_file
        result_file.unlink(missing_ok=True)  # never read a previous attempt's result
    except OSError as exc:
        return JobResult.failure(
            spec,
            FailureClass.STORAGE,
            f"could not prepare the job's work dir: {os_error_text(exc, at)}",
            time.monotonic() - started,
        )
    try:
        log = JobLog(log_path)
    except OSError as exc:
        return JobResult.failure(
            spec,
            FailureClass.STORAGE,
            f"could not open the job's log: {os_error_text(exc, log_path)}",
            time.monotonic() - started,
        )

    oom_before = cgroup_oom_counter(cgroup_root)
    output = JobOutput(log, on_progress)
    try:
        rc, why_killed = drive(job_file, output, Watch(cancel, timeout_s, started))
    finally:
        log.close()
    elapsed = time.monotonic() - started
    result = _outcome(
        spec,
        rc,
        why_killed,
        timeout_s,
        result_file,
        output.results,
        "\n".join(output.tail),
        oom_before,
        cgroup_root,
        elapsed,
    )
    if log.error is not None:
        # The log is the operator's only record of the attempt: a job whose log was
        # lost fails as storage (retried, not counted) whatever Blender said.
        said = f"{result.stop_reason.value}" + (
            f" ({result.failure_class.value})" if result.failure_class else ""
        )
        first = result.message.splitlines()[0] if result.message else ""
        return JobResult.failure(
            spec,
            FailureClass.STORAGE,
            f"could not write the job's log: {os_error_text(log.error, log.path)};"
            f" Blender's own result: {said}: {first}",
            elapsed,
        )
    return result


def _outcome(
    spec: JobSpec,
    rc: int,
    why_killed: FailureClass | None,
    timeout_s: float | None,
    result_file: Path,
    result_lines: list[str],
    last: str,
    oom_before: OomCounter | None,
    cgroup_root: Path | None,
    elapsed: float,
) -> JobResult:
    """The job's result from how Blender ended: our own kill, ``result.json``, the
    result line it printed when it could not write the file, or its exit status."""
    if why_killed is FailureClass.TIMEOUT:
        return JobResult.failure(
            spec, why_killed, f"timed out after {timeout_s:.0f} s and was killed", elapsed
        )
    if why_killed is FailureClass.KILLED:
        return JobResult.failure(spec, why_killed, "cancelled and killed", elapsed)
    try:
        text: str | None = result_file.read_text()
    except FileNotFoundError:
        text = None
    except OSError as exc:
        return JobResult.failure(
            spec, FailureClass.STORAGE, f"could not read {os_error_text(exc, result_file)}", elapsed
        )
    if text is not None:
        try:
            return JobResult.model_validate_json(text)
        except ValueError as exc:
            return JobResult.failure(
                spec, FailureClass.INTERNAL, f"unreadable {result_file}: {exc}", elapsed
            )
    if result_lines:  # Blender could not write result.json and printed its result instead
        try:
            return JobResult.model_validate_json(result_lines[-1])
        except ValueError as exc:
            return JobResult.failure(
                spec,
                FailureClass.INTERNAL,
                f"Blender exited with status {rc} without {result_file} and with an"
                f" unreadable result line: {exc}",
                elapsed,
            )
    if rc < 0:
        sig = signal.Signals(-rc)
        oom_after = cgroup_oom_counter(cgroup_root)
        failure = signal_death_class(sig, oom_before, oom_after)
        if failure is FailureClass.OUT_OF_MEMORY:
            assert oom_before is not None and oom_after is not None
            return JobResult.failure(
                spec,
                failure,
                f"Blender was killed by {sig.name} without a result while the cgroup's"
                f" out-of-memory counter {oom_after.source} went from {oom_before.count}"
                f" to {oom_after.count}; last output:\n{last}",
                elapsed,
            )
        if sig == signal.SIGKILL:
            evidence = (
                "no cgroup out-of-memory counter readable"
                if oom_before is None or oom_after is None
                else f"{oom_after.source} counted no out-of-memory kill"
            )
            why = f" ({evidence}, so not classed out of memory)"
        else:
            why = ""
        return JobResult.failure(
            spec,
            failure,
            f"Blender died of {sig.name}{why}; last output:\n{last}",
            elapsed,
        )
    return JobResult.failure(
        spec,
        FailureClass.INTERNAL,
        f"Blender exited with status {rc} without writing {result_file}; last output:\n{last}",
        elapsed,
    )


def execute_job(
    spec: JobSpec,
    video_staging_dir: Path,
    *,
    on_progress: ProgressCallback | None = None,
    cancel: threading.Event | None = None,
    timeout_s: float | None = None,
    log_path: Path | None = None,
    session: BlenderSession | None = None,
) -> JobResult:
    """Render one job and composite it into ``video_staging_dir`` with its manifest
    (a simulate job only runs Blender: it writes the spec's cloth track).

    On success the staging folder holds the finished video (frames, masks,
    ``meta.json``, ``preview.jpg``), ready for :func:`farm.storage.layout.promote`.
    A failed job leaves it without a manifest and returns the error result.

    With a ``session`` (``farm worker --blender-session``) a render-stage job runs in
    that long-lived Blender process instead of a fresh one; simulations and combined
    jobs always get a fresh process (a cloth solver's state is heavy, and the
    combined path stays as it is).
    """
    t_start = time.monotonic()
    blender = session.run if session is not None and spec.stage is JobStage.RENDER else run_blender
    result = blender(
        spec, on_progress=on_progress, cancel=cancel, timeout_s=timeout_s, log_path=log_path
    )
    if not result.ok or spec.stage is JobStage.SIMULATE:
        return result  # a simulation's output is its cloth track: nothing to composite
    t0 = time.monotonic()
    staging = Path(video_staging_dir)
    try:
        staging.mkdir(parents=True, exist_ok=True)
        frames = composite_result(spec, result, staging)
    except DataError as exc:
        return result.model_copy(
            update={
                "stop_reason": StopReason.ERROR,
                "failure_class": FailureClass.BAD_INPUT,
                "message": f"compositing failed: {exc}",
            }
        )
    except (OSError, StorageError) as exc:
        return result.model_copy(
            update={
                "stop_reason": StopReason.ERROR,
                "failure_class": FailureClass.STORAGE,
                "message": f"compositing failed: {exc}",
            }
        )
    timings = result.timings.model_copy(
        update={
            "composite_s": time.monotonic() - t0,
            "total_s": time.monotonic() - t_start,
        }
    )
    result = result.model_copy(update={"timings": timings})
    labels = write_frame_labels(spec, staging, frames)
    # The 2D check of the subject's ground truth goes into the result before the
    # manifest is written, so meta.json and the ledger (complete's gt_suspect) carry it.
    result = result.model_copy(update={"ground_truth": check_labels(labels, spec.subject)})
    try:
        write_manifest(staging, spec, result, frames, extra_versions={"opencv": cv2.__version__})
    except OSError as exc:
        return result.model_copy(
            update={
                "stop_reason": StopReason.ERROR,
                "failure_class": FailureClass.STORAGE,
                "message": f"could not write the manifest: {exc}",
            }
        )
    return result


def write_frame_labels(
    spec: JobSpec, staging: Path, frames: list[ManifestFrame]
) -> VideoLabels | None:
    """Write the video's ``labels.npz`` (:mod:`farm.labels`) so the export need not decode
    its masks; written before the manifest, so it is checksummed and promoted
    with the video. Best effort: the labels are an export speed-up, not part of the
    render, so a video whose sequence files cannot be labelled here (e.g. no H36M
    regressor next to the models) is still a finished video and the export computes
    its labels from the masks. Returns the labels written, None when there are none."""
    # Imported here: the labels pull in torch and smplx, which every `farm` command
    # would otherwise load through the CLI's import of this module.
    from farm.labels.compute import compute_video_labels
    from farm.labels.ground_truth import GroundTruthInputs
    from farm.labels.labels_file import write_labels
    from farm.labels.video import StagedVideo

    video = StagedVideo(
        split=spec.split,
        sequence=spec.sequence,
        video=spec.video_name,
        folder=staging,
        frames=tuple(f.frame for f in frames),
        masks=tuple(f.mask for f in frames),
        dataset_root=str(spec.dataset_root),
        smpl_dir=str(spec.smpl_dir),
    )
    try:
        labels = compute_video_labels(GroundTruthInputs(), video)
        write_labels(staging, labels)
    except (DataError, OSError):
        return None
    return labels


def composite_result(spec: JobSpec, result: JobResult, staging: Path) -> list[ManifestFrame]:
    """Composite the frames the Blender job rendered onto their source images."""
    inputs_path = Path(spec.output_dir) / INPUTS_FILE
    try:
        inputs = JobInputs.load(inputs_path)
    except (OSError, KeyError, ValueError) as exc:
        raise DataError(inputs_path, None, "the job inputs the Blender job used", str(exc)) from exc
    by_frame = {int(f): p for f, p in zip(inputs.frames, inputs.image_paths, strict=True)}
    missing = [f for f in result.frames_written if f not in by_frame]
    if missing:
        raise DataError(inputs_path, "frames", f"source images for frames {missing}")
    done = compositing.composite_video(
        Path(spec.output_dir),
        RENDER_PATTERN,
        result.frames_written,
        [Path(by_frame[f]) for f in result.frames_written],
        staging,
    )
    return [
        ManifestFrame(frame=c.frame, image=c.image, mask=c.mask, coverage=c.coverage) for c in done
    ]
