"""Where a job's Blender logs and live frames are, and the end of a log.

The worker writes one log per attempt, ``<out>/.farm/logs/<run>/<split>/<video>
.attempt<N>.log`` (the Blender process's whole stdout and stderr), and records the
path of the last finished attempt in the job's ``log`` field. The path of a running
attempt follows from the same rule and the job's attempt count, so ``farm logs`` and
the dashboard can follow a job while it renders. While Blender runs, its renders (the
blanket alone, RGBA) appear one per frame in the attempt's work folder,
``<out>/.farm/work/<run>/<split>/<video>/attempt<N>.<token>/render_XXXXX.png``
(:func:`farm.storage.paths.attempt_work_dir`); the newest one is the "latest frame"
thumbnail.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from farm.contract import RENDER_PATTERN
from farm.scheduler.ledger import Attempt, JobRecord, JobState
from farm.storage.paths import attempt_log_path, attempt_work_dir, local_workers_log_dir

if TYPE_CHECKING:
    from farm.storage.roots import OutputRoot

#: Read at most this much from the end of a log (Blender logs can be long).
TAIL_BYTES = 256 * 1024


@dataclass(frozen=True)
class AttemptLog:
    attempt: int
    path: Path
    exists: bool


def job_logs(output_root: Path, job: JobRecord, attempts: list[Attempt]) -> list[AttemptLog]:
    """Every attempt's log path (oldest first), whether or not the file is there.

    The worker's naming rule gives each attempt's path; the path the ledger recorded
    (the job's ``log`` field) is used for an attempt whose file is not where the rule
    says, e.g. an output root mounted elsewhere on this machine.
    """
    recorded = Path(job.raw["log"]) if job.raw.get("log") else None
    out = []
    for a in attempts:
        path = attempt_log_path(output_root, job.run, job.split, job.video, a.n)
        if not path.is_file() and recorded is not None and recorded.name == path.name:
            path = recorded
        out.append(AttemptLog(a.n, path, path.is_file()))
    return out


def store_logs(
    store: OutputRoot, job: JobRecord, attempts: list[Attempt], lines: int = 60
) -> tuple[list[AttemptLog], dict[int, list[str]]]:
    """Each attempt's log in an object-store output root, and the last ``lines`` lines
    of those that are there. A worker uploads its attempt's log when the attempt ends
    (while it runs, the log is on the worker's own disk); ``path`` is the log's place
    relative to the root."""
    from farm.storage.paths import log_rel
    from farm.storage.roots import StorageError

    logs: list[AttemptLog] = []
    tails: dict[int, list[str]] = {}
    for a in attempts:
        rel = log_rel(job.run, job.split, job.video, a.n)
        try:
            data = store.read_published(rel)
        except (FileNotFoundError, StorageError):
            logs.append(AttemptLog(a.n, Path(rel), False))
            continue
        logs.append(AttemptLog(a.n, Path(rel), True))
        text = data[-TAIL_BYTES:].decode("utf-8", errors="replace").splitlines()
        if len(data) > TAIL_BYTES and text:
            text = text[1:]  # the first line is cut
        tails[a.n] = text[-lines:] if lines > 0 else []
    return logs, tails


def tail(path: Path, lines: int = 60) -> list[str]:
    """The last ``lines`` lines of a text file (reads only its end)."""
    with Path(path).open("rb") as fh:
        fh.seek(0, 2)
        size = fh.tell()
        fh.seek(max(0, size - TAIL_BYTES))
        data = fh.read()
    text = data.decode("utf-8", errors="replace")
    out = text.splitlines()
    if size > TAIL_BYTES and out:
        out = out[1:]  # the first line is cut
    return out[-lines:] if lines > 0 else []


def follow(
    path: Path,
    going_on: Callable[[], bool],
    *,
    lines: int = 40,
    poll_s: float = 0.5,
    sleep: Callable[[float], None] = time.sleep,
) -> Iterator[str]:
    """The last ``lines`` lines of a log, then each line written to it, as ``tail -f``
    (polled every ``poll_s``); ends once ``going_on()`` is false and what was written
    until then is read. A log not there yet is waited for; a line still being written
    comes whole, and the last one, unended, when the log ends."""
    pos: int | None = None  # where the next read starts; None: not read yet
    pending = b""
    while True:
        ended = not going_on()  # asked before the read: nothing written before is lost
        if path.is_file():
            with path.open("rb") as fh:
                size = fh.seek(0, 2)
                first = pos is None
                if pos is None:  # the first read: the log's end only
                    pos = max(0, size - TAIL_BYTES)
                elif size < pos:  # the log was cut or replaced: from its start
                    pos, pending = 0, b""
                fh.seek(pos)
                data = fh.read(size - pos)
            cut = first and pos > 0
            pos += len(data)
            *whole, pending = (pending + data).split(b"\n")
            if first:
                whole = whole[1:] if cut else whole  # the first line of the end is cut
                whole = whole[-lines:] if lines > 0 else []
            for line in whole:
                yield line.decode("utf-8", errors="replace").rstrip("\r")
        elif pos is None:
            pos = 0  # a log that appears later is read from its start
        if ended:
            if pending:
                yield pending.decode("utf-8", errors="replace")
            return
        sleep(poll_s)


def worker_log_path(name: str, recorded: str | None, local_out: Path | None = None) -> Path | None:
    """Where a worker's own log is: a local run's worker log (``--farm-out``:
    ``<out>/.farm/logs/workers/<name>.log``), else the file the worker recorded in the
    registry (``log``: its stdout, where that is a file); None: not known here."""
    if local_out is not None:
        path = local_workers_log_dir(local_out) / f"{name}.log"
        if path.is_file():
            return path
    if recorded and Path(recorded).is_file():
        return Path(recorded)
    return None


def latest_render(output_root: Path, job: JobRecord) -> Path | None:
    """The newest frame Blender rendered for a running job (None: none yet, or the
    worker renders outside the output root, on its own scratch disk)."""
    token = job.token
    if job.state is not JobState.RUNNING or not token:
        return None
    work = attempt_work_dir(Path(output_root), job.run, job.split, job.video, job.attempts, token)
    if not work.is_dir():
        return None
    pattern = RENDER_PATTERN.replace("{frame:05d}", "*")
    renders = sorted(work.glob(pattern))
    return renders[-1] if renders else None
