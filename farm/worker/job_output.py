"""Where one job's Blender output goes, line by line: its log file (which may fail
without stopping the reading), the tail kept for messages, the progress callback and
the result lines.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import threading
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

from farm.contract import PROGRESS_PREFIX, RESULT_LINE_PREFIX
from farm.worker.blender_call import ProgressCallback

#: Lines of output kept for a failure's message.
TAIL_LINES = 40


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
    the first error is kept in :attr:`error` for
    :func:`~farm.worker.supervise.supervise_blender` to fail the job as ``storage`` at
    the end. A write after :meth:`close` (the reader may outlive the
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
    tail: deque[str] = field(default_factory=lambda: deque(maxlen=TAIL_LINES))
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

    def drain(self, stream: TextIO) -> None:
        """Read ``stream`` (Blender's output) to its end, each line through :meth:`take`."""
        for line in stream:
            self.take(line)
