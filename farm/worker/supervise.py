"""Supervise one Blender run: its work dir and spec file, its log, the OOM evidence, a
kill on cancel or timeout, and its result, whichever process runs it.

:func:`run_blender` runs the job as ``python -m blender_jobs job.json`` in a process
group of its own (:func:`fresh_process`), so a timeout or a cancel kills it together
with anything it started, and its memory and crashes stay out of the worker. A render
worker's session (:mod:`farm.worker.blender_session`) hands :func:`supervise_blender`
another :data:`Drive`; everything else is the same.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from farm.contract import RESULT_FILE, SPEC_FILE, FailureClass, JobResult, JobSpec
from farm.util.child_process import popen_group, stop_group
from farm.worker.blender_call import NO_OPTIONS, BlenderCall
from farm.worker.blender_outcome import BlenderEnd, job_result_of
from farm.worker.cgroup_oom import cgroup_oom_counter
from farm.worker.job_output import JobLog, JobOutput, os_error_text

#: Seconds between SIGTERM and SIGKILL of the Blender process group.
KILL_GRACE_S = 10.0
#: Seconds between looks at a running job (its process, its cancel and its timeout).
POLL_S = 0.2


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


def run_blender(spec: JobSpec, call: BlenderCall = NO_OPTIONS) -> JobResult:
    """Run the Blender process for ``spec`` and return its result (never raises for
    what happened inside Blender: a death without ``result.json`` becomes an error
    result classed killed / out_of_memory / timeout / internal).

    A local disk that fails (the work dir cannot be made or the spec written, the log
    cannot be written, ``result.json`` cannot be read) is a ``storage`` failure, which
    does not count toward the job's cap: the same job on a healthy disk can succeed.
    """
    return supervise_blender(spec, fresh_process, call)


def fresh_process(
    job_file: Path, output: JobOutput, watch: Watch
) -> tuple[int, FailureClass | None]:
    """:data:`Drive` with a process of its own: ``python -m blender_jobs JOB.json``, its
    whole process group killed (SIGTERM, then SIGKILL) when the watch says so."""
    why_killed: FailureClass | None = None
    proc = popen_group([sys.executable, "-m", "blender_jobs", str(job_file)])
    reader = threading.Thread(target=output.drain, args=(proc.stdout,), daemon=True)
    reader.start()
    while proc.poll() is None:
        why_killed = watch.verdict()
        if why_killed is not None:
            stop_group(proc, KILL_GRACE_S)
            break
        time.sleep(POLL_S)
    rc = proc.wait()
    reader.join(timeout=30)
    return rc, why_killed


def supervise_blender(spec: JobSpec, drive: Drive, call: BlenderCall) -> JobResult:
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
        why = f"could not prepare the job's work dir: {os_error_text(exc, at)}"
        return JobResult.failure(spec, FailureClass.STORAGE, why, time.monotonic() - started)
    try:
        log = JobLog(call.log_path)
    except OSError as exc:
        why = f"could not open the job's log: {os_error_text(exc, call.log_path)}"
        return JobResult.failure(spec, FailureClass.STORAGE, why, time.monotonic() - started)

    oom_before = cgroup_oom_counter(call.cgroup_root)
    output = JobOutput(log, call.on_progress)
    try:
        rc, why_killed = drive(job_file, output, Watch(call.cancel, call.timeout_s, started))
    finally:
        log.close()
    elapsed = time.monotonic() - started
    end = BlenderEnd(
        rc, why_killed, tuple(output.results), "\n".join(output.tail), oom_before, elapsed
    )
    result = job_result_of(spec, call, end, result_file)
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
