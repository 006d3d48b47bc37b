"""``python -m blender_jobs --serve``: a Blender session that runs jobs one after another.

The jobs' spec paths arrive one per line on stdin; each runs as a fresh process runs
it (:func:`blender_jobs.job_file.run_job_file`) from a factory-empty Blender, framed
by a start and an end line (:mod:`farm.contract.pipe`). A render worker keeps one to
save Python's and Blender's start-up per job (``farm worker --blender-session``).
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any, TextIO

from blender_jobs.job_file import STOP, on_sigterm, run_job_file
from farm.contract import (
    EXIT_OK,
    EXIT_SESSION_UNCLEAN,
    JOB_END_PREFIX,
    JOB_START_PREFIX,
)

#: The data-block kinds a job creates, whose counts each session job's start line
#: reports (all zero after the reset, as in a fresh process).
JOB_DATA_KINDS = (
    "objects", "meshes", "materials", "images", "textures", "node_groups",
    "collections", "cameras", "lights", "worlds", "actions", "cache_files",
)  # fmt: skip


def serve(lines: TextIO) -> int:
    """A Blender session: runs the jobs whose spec paths arrive on ``lines`` (one per
    line) one after another in this process, each with :func:`run_job_file`, exactly as
    ``python -m blender_jobs JOB.json`` runs it (the same ``result.json``, progress
    lines and failure classes), between a start and an end line
    (:data:`JOB_START_PREFIX`, :data:`JOB_END_PREFIX`, the latter with the exit status a
    fresh process would have had). Why: a render job of a few seconds on a GPU
    otherwise pays Python's start, ``import bpy`` and the farm's imports every time.

    Isolation: before each job, Blender's factory settings with an empty file (what a
    fresh process has; it drops every data block and every non-persistent handler),
    an empty stop flag and this module's SIGTERM handler. The data blocks and handlers
    are then counted and compared with this process's own after its first reset; a
    session that would hand a job anything of an earlier one refuses the job
    (:data:`EXIT_SESSION_UNCLEAN`) and exits, and the worker runs it in a new session.

    A job stopped by SIGTERM ends the session too, as it ends a fresh process (its
    result is written first); a SIGTERM while idle ends it at once. End of input:
    exit 0.
    """
    _warm_up()
    at_import = blender_state()  # the handlers a fresh process has when its job starts
    baseline = _reset_blender(at_import)
    n = 0
    while True:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)  # idle: no job to stop safely
        line = lines.readline()
        if not line:
            return EXIT_OK
        path = line.strip()
        if not path:
            continue
        started, cpu_started = time.perf_counter(), time.process_time()
        n += 1
        STOP.clear()
        signal.signal(signal.SIGTERM, on_sigterm)
        state = _reset_blender(at_import)
        left = leftovers(state, baseline)
        if left:
            print(
                f"blender_jobs: session {os.getpid()} refuses job {n}: its reset left data of"
                f" an earlier job: {'; '.join(left)}",
                file=sys.stderr,
                flush=True,
            )
            _session_line(JOB_END_PREFIX, job=n, path=path, rc=EXIT_SESSION_UNCLEAN)
            return EXIT_SESSION_UNCLEAN
        data = {kind: state["data"].get(kind, 0) for kind in JOB_DATA_KINDS}
        print(
            f"blender_jobs: session {os.getpid()}, job {n}: bpy.data after the reset: "
            + ", ".join(f"{count} {kind}" for kind, count in data.items()),
            flush=True,
        )
        reset_s = round(time.perf_counter() - started, 4)
        _session_line(
            JOB_START_PREFIX, job=n, pid=os.getpid(), path=path, reset_s=reset_s, data=data
        )
        rc = run_job_file(Path(path), started, cpu_started)
        _flush_output()
        _session_line(JOB_END_PREFIX, job=n, path=path, rc=rc)
        if STOP:
            return rc


def _warm_up() -> None:
    """Import what every job imports, in a fresh job's order (the job's inputs before
    ``bpy``), so that no job pays for it after the session's first."""
    import farm.scene.cloth_track
    import farm.scene.job_inputs
    import farm.scene.scene_plan  # noqa: F401
    from blender_jobs.threads import import_bpy

    import_bpy()  # under the worker's thread cap, for every job of the session
    from blender_jobs import job, render  # noqa: F401  (bpy)


#: Blender's state at a job's start: ``{"data": {kind: count}, "handlers": {"event
#: module.function": count}}`` (``bpy.data``'s blocks, ``bpy.app.handlers``' functions).
BlenderState = dict[str, dict[str, int]]


def _reset_blender(at_import: BlenderState) -> BlenderState:
    """Factory settings with an empty file (as :func:`blender_jobs.scene.new_empty_scene`,
    which the job then calls again, as in a fresh process), the handlers Blender's own
    add-ons registered once more trimmed to the process's count at import
    (``at_import``), and the state it leaves."""
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    _trim_handlers(at_import["handlers"])
    return blender_state()


def _handler_lists() -> list[tuple[str, list[Any]]]:
    import bpy

    out = []
    for event in dir(bpy.app.handlers):
        fns = getattr(bpy.app.handlers, event)
        if not event.startswith("_") and isinstance(fns, list):
            out.append((event, fns))
    return out


def _handler_key(event: str, fn: Any) -> str:
    return f"{event} {getattr(fn, '__module__', '?')}.{getattr(fn, '__qualname__', repr(fn))}"


def _trim_handlers(allowed: dict[str, int]) -> None:
    """Each factory reset registers the pose library add-on's persistent load handlers
    once more (bpy 5.0.1: the same function object again, one more per reset), which a
    fresh process has once: repeats of a function already kept, beyond its count at
    import (``allowed``), are dropped. Any other handler is left for :func:`leftovers`."""
    for event, fns in _handler_lists():
        seen: dict[str, int] = {}
        keep: list[Any] = []
        for fn in fns:
            key = _handler_key(event, fn)
            seen[key] = seen.get(key, 0) + 1
            if seen[key] > allowed.get(key, 0) and any(k is fn for k in keep):
                continue
            keep.append(fn)
        fns[:] = keep


def blender_state() -> BlenderState:
    """How many data blocks of each kind ``bpy.data`` holds and how many times each
    function is registered in each of ``bpy.app.handlers``' events."""
    import bpy

    data = {}
    for kind in dir(bpy.data):
        coll = getattr(bpy.data, kind, None)
        if isinstance(coll, bpy.types.bpy_prop_collection):
            data[kind] = len(coll)
    handlers: dict[str, int] = {}
    for event, fns in _handler_lists():
        for fn in fns:
            key = _handler_key(event, fn)
            handlers[key] = handlers.get(key, 0) + 1
    return {"data": data, "handlers": handlers}


def leftovers(state: BlenderState, baseline: BlenderState) -> list[str]:
    """What ``state`` has that the session's own state after its first reset
    (``baseline``: a factory-empty file, the handlers of a fresh process) has not:
    ``"data meshes: 2 (fresh: 0)"``. A job's kinds (:data:`JOB_DATA_KINDS`) must be
    empty whatever the baseline holds."""
    out = []
    for group in ("data", "handlers"):
        now, fresh = state[group], baseline[group]
        for key in sorted(set(now) | set(fresh)):
            want = 0 if group == "data" and key in JOB_DATA_KINDS else fresh.get(key, 0)
            if now.get(key, 0) != want:
                out.append(f"{group} {key}: {now.get(key, 0)} (fresh: {want})")
    return out


def _session_line(prefix: str, **fields: object) -> None:
    """One of the session's own lines on stdout (a start or end of a job)."""
    sys.stdout.write(prefix + json.dumps(fields, separators=(",", ":")) + "\n")
    sys.stdout.flush()


def _flush_output() -> None:
    """Flush Python's and the C library's output: what Blender's C code printed during a
    job must reach the pipe before the job's end line, not in the next job's log (a
    fresh process flushes it at exit)."""
    sys.stdout.flush()
    sys.stderr.flush()
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None).fflush(None)
