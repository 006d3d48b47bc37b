"""How the worker asks for one Blender run: the options of the call, in one frozen
object passed down unchanged from the job's procedure to the process that runs it
(a fresh one or a session's), and the shape of whatever runs it.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from farm.contract import JobResult, JobSpec

#: Called with each progress line's event (``{"stage": "frame", "done": 3, ...}``).
ProgressCallback = Callable[[dict[str, Any]], None]


@dataclass(frozen=True)
class BlenderCall:
    """The options of one Blender run.

    ``on_progress`` gets each progress event; ``cancel`` kills the job when set (the
    lease is lost, the worker is stopping); ``timeout_s`` kills it when it runs longer;
    ``log_path`` takes the process's whole output; ``cgroup_root`` is where the cgroup
    files that tell an OOM kill apart are read (:func:`farm.worker.cgroup_oom.
    cgroup_oom_counter`; None: :data:`~farm.worker.cgroup_oom.CGROUP_ROOT`, a test
    points it at a fake tree)."""

    on_progress: ProgressCallback | None = None
    cancel: threading.Event | None = None
    timeout_s: float | None = None
    log_path: Path | None = None
    cgroup_root: Path | None = None


#: A call with every option at its default (no progress, no cancel, no timeout, no log).
NO_OPTIONS = BlenderCall()


#: Runs one job end to end on this machine (:func:`farm.worker.execute.execute_job`, or
#: a worker's with a session of its own): the spec, its staging folder, the call.
ExecuteJob = Callable[[JobSpec, Path, BlenderCall], JobResult]


class BlenderRunner(Protocol):
    """Runs a job's Blender in a process it keeps (:class:`farm.worker.blender_session.
    BlenderSession`): the result a fresh process gives, never raising for what
    happened inside Blender."""

    def run(self, spec: JobSpec, call: BlenderCall = ...) -> JobResult: ...
