"""A Blender session: one long-lived Blender process that runs render jobs in turn,
supervised as a fresh process is and replaced when it dies or has run its share
(ARCHITECTURE.md, "The Blender session").
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, cast

from farm.contract import (
    EXIT_SESSION_UNCLEAN,
    JOB_END_PREFIX,
    JOB_START_PREFIX,
    SERVE_FLAG,
    FailureClass,
    JobResult,
    JobSpec,
)
from farm.util.child_process import OUTPUT_PIPE, popen_owned, secret_free_env, stop_group
from farm.worker.blender_call import NO_OPTIONS, BlenderCall, ExecuteJob
from farm.worker.execute import execute_job
from farm.worker.job_output import JobOutput
from farm.worker.supervise import KILL_GRACE_S, POLL_S, Watch, supervise_blender

log = logging.getLogger("farm.worker")

#: Jobs one session runs before it is retired (and the next job starts a fresh one).
DEFAULT_MAX_JOBS = 50
#: Seconds a retired session has to exit on its own after its stdin is closed.
_RETIRE_WAIT_S = 10.0
#: Seconds to read what a killed session still had in its pipe.
_DRAIN_S = 30.0


class _Gone(Exception):
    """The session was not there to take the job (dead before it said it took it, or it
    refused it): the job can be sent again to a new session, never having started."""

    def __init__(self, message: str, rc: int) -> None:
        super().__init__(message)
        self.rc = rc  # the session's exit status


class _Process:
    """One ``python -m blender_jobs --serve`` process and the thread that reads it."""

    def __init__(self) -> None:
        self.proc = cast(
            "subprocess.Popen[str]",
            popen_owned(
                [sys.executable, "-m", "blender_jobs", SERVE_FLAG],
                death_signal=signal.SIGKILL,
                stdin=subprocess.PIPE,
                env=secret_free_env(),
                **OUTPUT_PIPE,
            ),
        )
        self.pid = self.proc.pid
        self.jobs = 0  # jobs it has taken
        self.lines: queue.SimpleQueue[str | None] = queue.SimpleQueue()  # None: end of output
        self._reader = threading.Thread(
            target=self._read, name=f"blender-session-{self.pid}", daemon=True
        )
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        try:
            for line in self.proc.stdout:
                self.lines.put(line)
        except (OSError, ValueError):  # the pipe closed under us
            pass
        finally:
            self.lines.put(None)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def send(self, job_file: Path) -> bool:
        """Hand it a job; False if it is gone (its stdin is a broken pipe)."""
        assert self.proc.stdin is not None
        try:
            self.proc.stdin.write(f"{job_file}\n")
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError, ValueError):
            return False
        return True

    def stale_lines(self) -> list[str]:
        """Lines it printed between jobs (none, normally)."""
        out = []
        while True:
            try:
                line = self.lines.get_nowait()
            except queue.Empty:
                return out
            if line is None:
                self.lines.put(None)  # keep the end of output for whoever reads next
                return out
            out.append(line)

    def kill(self) -> int:
        """SIGTERM its process group, SIGKILL after the grace; its exit status."""
        stop_group(self.proc, KILL_GRACE_S)
        return self.proc.wait()

    def retire(self) -> None:
        """End of input: it exits when it has read it; killed if it does not in time."""
        with contextlib.suppress(OSError, ValueError):
            assert self.proc.stdin is not None
            self.proc.stdin.close()
        try:
            self.proc.wait(timeout=_RETIRE_WAIT_S)
        except subprocess.TimeoutExpired:
            stop_group(self.proc, KILL_GRACE_S)
        self._reader.join(timeout=5)


class BlenderSession:
    """One worker slot's Blender session; :meth:`run` is
    :func:`~farm.worker.supervise.run_blender`'s twin.

    Not for two jobs at once (a worker slot runs one job at a time; a lock makes a
    second caller wait)."""

    def __init__(self, *, max_jobs: int = DEFAULT_MAX_JOBS) -> None:
        if max_jobs < 1:
            raise ValueError(f"max_jobs must be at least 1, got {max_jobs}")
        self.max_jobs = max_jobs
        self._proc: _Process | None = None
        self._lock = threading.Lock()
        #: Sessions started so far (a new one after a death, a kill, a refusal or a retirement).
        self.started = 0

    @property
    def pid(self) -> int | None:
        """The live session's process id, if one is running."""
        p = self._proc
        return p.pid if p is not None and p.alive() else None

    def run(self, spec: JobSpec, call: BlenderCall = NO_OPTIONS) -> JobResult:
        """Run ``spec`` in the session; the same result
        :func:`~farm.worker.supervise.run_blender` gives (never raises for what happened
        inside Blender)."""
        with self._lock:
            result = supervise_blender(spec, self._drive, call)
            p = self._proc
            if p is not None and p.jobs >= self.max_jobs:
                self._proc = None
                p.retire()
            return result

    def close(self) -> None:
        """End the session (it exits at the end of its input, or is killed)."""
        with self._lock:
            p, self._proc = self._proc, None
            if p is not None:
                p.retire()

    # -- one job -------------------------------------------------------------------

    def _session(self, output: JobOutput) -> _Process:
        """The live session, started if there is none; what a dead one left is noted in
        the job's log (and the worker's), not passed off as the job's output."""
        p = self._proc
        if p is not None and p.alive():
            stale = p.stale_lines()
            if stale:
                log.warning("blender session %d printed between jobs: %s", p.pid, "".join(stale))
            return p
        if p is not None:
            rc = p.proc.wait()
            stale = "".join(p.stale_lines())
            log.warning("blender session %d died between jobs (status %d): %s", p.pid, rc, stale)
            output.log.write(
                f"farm.worker.blender_session: session {p.pid} died between jobs"
                f" (status {rc}); starting a new one\n"
            )
        self._proc = p = _Process()
        self.started += 1
        return p

    def _drive(
        self, job_file: Path, output: JobOutput, watch: Watch
    ) -> tuple[int, FailureClass | None]:
        """:data:`~farm.worker.supervise.Drive` through the session: a job the session was
        not there to take goes to a new session, once."""
        for attempt in (1, 2):
            p = self._session(output)
            try:
                return self._follow(p, job_file, output, watch)
            except _Gone as exc:
                self._proc = None
                output.log.write(f"farm.worker.blender_session: {exc}\n")
                if attempt == 2:
                    output.log.write("farm.worker.blender_session: giving up\n")
                    return exc.rc, None
        raise AssertionError("unreachable")

    def _follow(
        self, p: _Process, job_file: Path, output: JobOutput, watch: Watch
    ) -> tuple[int, FailureClass | None]:
        """Send the job and take its output until its end line: (its exit status, why we
        killed it). Raises :class:`_Gone` when it never took the job."""
        if not p.send(job_file):
            rc = p.kill()
            raise _Gone(f"session {p.pid} was gone before it took the job (status {rc})", rc)
        taken = False
        while True:
            why_killed = watch.verdict()
            if why_killed is not None:
                self._proc = None
                rc = p.kill()
                self._drain(p, output)
                return rc, why_killed
            try:
                line = p.lines.get(timeout=POLL_S)
            except queue.Empty:
                continue
            if line is None:  # the session's output ended: it died
                self._proc = None
                rc = p.proc.wait()
                if not taken:
                    raise _Gone(f"session {p.pid} died before it took the job (status {rc})", rc)
                return rc, None
            if line.startswith(JOB_START_PREFIX):
                taken = True
                p.jobs += 1
                output.log.write(line)
                continue
            if line.startswith(JOB_END_PREFIX):
                output.log.write(line)
                rc = _end_status(line)
                if rc == EXIT_SESSION_UNCLEAN and not taken:
                    self._proc = None
                    p.retire()  # it exits after refusing; reap it
                    raise _Gone(f"session {p.pid} refused the job (unclean after its reset)", rc)
                return rc, None
            output.take(line)

    @staticmethod
    def _drain(p: _Process, output: JobOutput) -> None:
        """What a killed session still had in its pipe, into the job's log."""
        deadline = time.monotonic() + _DRAIN_S
        while time.monotonic() < deadline:
            try:
                line = p.lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                return
            if line is None:
                return
            output.take(line)


def _end_status(line: str) -> int:
    """The exit status a job's end line carries (1, a failure, if it is unreadable)."""
    try:
        fields: dict[str, Any] = json.loads(line[len(JOB_END_PREFIX) :])
        return int(fields["rc"])
    except (ValueError, KeyError, TypeError):
        return 1


def session_execute(max_jobs: int = DEFAULT_MAX_JOBS) -> ExecuteJob:
    """:func:`~farm.worker.execute.execute_job` with a session of its own for the render
    jobs: what a ``farm worker --blender-session`` pool process runs its jobs with."""
    return functools.partial(execute_job, session=BlenderSession(max_jobs=max_jobs))
