"""``python -m blender_jobs JOB.json``: one job in one process, always with a result.

Whatever happens (a spec that does not parse, a malformed sequence, a missing image,
a Cycles failure, a full disk, a bug, SIGTERM) the process ends by writing
``result.json`` with a stop reason and a message: into the spec's ``output_dir``, or
next to the job file when the spec itself cannot be read. When that file cannot be
written either (the disk that failed the job is the one it goes on), the result is
printed as one line on stdout, :data:`RESULT_LINE_PREFIX` and the JSON, which the
worker reads from the pipe. Exit status: 0 for any completed stop reason, 2 for bad
input, 1 for every other failure, 3 when the result could not be written to its file.

The job's inputs are read and checked (the sequence, the bodies, every source image the
video will use) before ``bpy`` is imported: a bad input fails in seconds, without
Blender's start-up.

``python -m blender_jobs --serve`` is a session (:func:`serve`): one process that runs
jobs one after another, their spec paths one per line on stdin, each as the one-job
mode runs it (:func:`run_job_file`) from a factory-empty Blender, followed by an end
line with the job's exit status. A render worker can keep one to save Python's and
Blender's start-up per job (``farm worker --blender-session``).
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import json
import os
import shutil
import signal
import sys
import time
import traceback
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any, TextIO

from pydantic import ValidationError

from farm.contract import (
    RENDER_PATTERN,
    RESULT_FILE,
    FailureClass,
    JobResult,
    JobSpec,
    JobStage,
)
from farm.errors import DataError, SettingsError

if TYPE_CHECKING:
    from farm.render.job_inputs import JobInputs

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_RESULT_UNWRITTEN = 0, 1, 2, 3

#: The line on stdout that carries the result when ``result.json`` could not be written:
#: this prefix, then the result's JSON on the same line (a sibling of the progress lines'
#: :data:`farm.contract.PROGRESS_PREFIX`; the worker, a higher layer, imports it from here).
RESULT_LINE_PREFIX = "BLANKETGEN_RESULT "

#: ``python -m blender_jobs --serve``: a Blender session, many jobs in one process
#: (:func:`serve`).
SERVE_FLAG = "--serve"
#: A session's line when it takes a job, after its reset: this prefix, then JSON
#: ``{"job": n, "pid": ..., "path": ..., "reset_s": ..., "data": {kind: count}}``.
JOB_START_PREFIX = "BLANKETGEN_JOB_START "
#: A session's line when a job is over: this prefix, then JSON ``{"job": n, "path": ...,
#: "rc": status}`` (the exit status a fresh process would have ended with).
JOB_END_PREFIX = "BLANKETGEN_JOB_END "
#: A session's status for a job it refused, without running it: its reset left data of
#: an earlier job (the session exits; the worker runs the job in a fresh one).
EXIT_SESSION_UNCLEAN = 4
#: The data-block kinds a job creates, whose counts each session job's start line
#: reports (all zero after the reset, as in a fresh process).
JOB_DATA_KINDS = (
    "objects", "meshes", "materials", "images", "textures", "node_groups",
    "collections", "cameras", "lights", "worlds", "actions", "cache_files",
)  # fmt: skip

#: errnos that mean the disk, not the job: full, read-only, over quota, failing.
STORAGE_ERRNOS = frozenset({errno.ENOSPC, errno.EROFS, errno.EDQUOT, errno.EIO})
#: Below this many free bytes on the work dir's file system a render that was not
#: written is put down to the disk (a frame's PNG needs more than this).
LOW_SPACE_BYTES = 1 << 20


#: Set by SIGTERM; the frame loop stops at its next safe point. The handler must not
#: raise: an exception raised while Cycles' Python render callback runs is swallowed
#: by Blender (logged as a render error) and the job would carry on.
_STOP: dict[str, str] = {}


def _on_sigterm(signum: int, frame: FrameType | None) -> None:
    _STOP["signal"] = signal.Signals(signum).name


def _fail(failure: FailureClass, message: str, spec: JobSpec | None, started: float) -> JobResult:
    """:meth:`JobResult.failure` timed from the process's start."""
    return JobResult.failure(spec, failure, message, time.perf_counter() - started)


def is_storage_error(exc: OSError) -> bool:
    """Whether an OSError is the disk's doing (a storage failure, retried elsewhere and
    not counted) rather than a bug: a full, read-only, over-quota or failing disk, or
    any error on a named file (the job only opens its own work dir and its inputs)."""
    return exc.errno in STORAGE_ERRNOS or exc.filename is not None


def storage_message(exc: OSError, where: Path) -> str:
    """``PATH: [ENOSPC] No space left on device``; a write through an open file names no
    path, and then the job's work dir (where the job writes) stands in for it."""
    path = exc.filename if exc.filename is not None else f"{where} (the job's work dir)"
    if exc.errno is not None:
        reason = f"[{errno.errorcode.get(exc.errno, exc.errno)}] {exc.strerror}"
    else:
        reason = str(exc)
    return f"disk error: {path}: {reason}"


def disk_trouble(out_dir: Path) -> str | None:
    """What is wrong with the work dir's file system, or None: evidence that a render
    Cycles did not write failed for the disk (no space, read-only), not the scene."""
    try:
        usage = shutil.disk_usage(out_dir)
        st = os.statvfs(out_dir)
    except OSError as exc:
        return storage_message(exc, out_dir)
    if st.f_flag & os.ST_RDONLY:
        return f"{out_dir} is on a read-only file system"
    if usage.free < LOW_SPACE_BYTES:
        return f"{out_dir} has {usage.free} bytes free (no space left on device)"
    return None


def _name_file(exc: OSError, path: Path) -> None:
    """Give an OSError raised by a write through an open file (which names none) the
    file it was writing, so the storage failure's message can say where."""
    if exc.filename is None:
        exc.filename = str(path)


def bad_renders(spec: JobSpec, result: JobResult) -> list[tuple[Path, str]]:
    """The renders ``result`` counts as written that are not usable images, with why.

    Cycles reports a render FINISHED, and leaves a file of 0 bytes, when the disk is
    full as it writes the PNG (measured on a full tmpfs, Blender 5.0): the job would end
    well and compositing would then fail on the frame as a bad input, the one class
    that is never retried. So each render is decoded here, while the job can still say
    what went wrong."""
    import cv2

    bad = []
    for frame in result.frames_written:
        path = spec.output_dir / RENDER_PATTERN.format(frame=frame)
        try:
            size = path.stat().st_size
        except OSError as exc:
            bad.append((path, storage_message(exc, path)))
            continue
        if size == 0:
            bad.append((path, "empty"))
        elif cv2.imread(str(path), cv2.IMREAD_UNCHANGED) is None:
            bad.append((path, "does not decode"))
    return bad


def _check_renders(spec: JobSpec, result: JobResult, started: float) -> JobResult:
    """``result``, or a failure when a render it counts is unusable: ``storage`` when the
    file is empty (a write that failed) or the work dir's disk is in trouble, else
    ``render``. A simulate job renders nothing: its cloth track is its output."""
    if spec.stage is JobStage.SIMULATE:
        return result
    bad = bad_renders(spec, result)
    if not bad:
        return result
    trouble = disk_trouble(spec.output_dir)
    path, why = bad[0]
    failure = FailureClass.STORAGE if trouble is not None or why == "empty" else FailureClass.RENDER
    state = trouble or f"{shutil.disk_usage(spec.output_dir).free} bytes free now"
    message = (
        f"{len(bad)} of {len(result.frames_written)} renders Cycles reported written are not"
        f" usable, first {path}: {why} (a failed write; {state})"
    )
    return _fail(failure, message, spec, started)


def _write_result(result: JobResult, out_dir: Path) -> None:
    """``result.json``, written beside and renamed into place (a reader never sees half
    of it); on a failure the partial file is removed, and the error names the file."""
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = out_dir / (RESULT_FILE + ".tmp")
    try:
        tmp.write_text(result.model_dump_json(indent=2))
        tmp.replace(out_dir / RESULT_FILE)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        _name_file(exc, out_dir / RESULT_FILE)
        raise


def _describe_validation(exc: ValidationError, source: Path) -> str:
    parts = []
    for err in exc.errors():
        loc = ".".join(str(x) for x in err["loc"]) or "(root)"
        parts.append(f"{loc}: {err['msg']}")
    return f"{source}: invalid job spec: " + "; ".join(parts)


def _load_spec(path: Path) -> JobSpec:
    try:
        text = path.read_text()
    except OSError as exc:
        raise DataError(path, None, "a readable job spec (JSON)", str(exc)) from exc
    return JobSpec.model_validate_json(text)


def _body_cache(spec: JobSpec) -> JobInputs | None:
    """A render's inputs from its cloth track (the simulation's body cache), so the
    render needs no torch, SMPL model or sequence file; None for other stages and for a
    track without one (version 1). A bad track is a DataError here, as in the render.
    The cached image paths must lie under this spec's dataset root (they are read, and
    came from a file: no '..' out of it); a track of the same video made from a dataset
    elsewhere is not used (the inputs are computed from this one)."""
    from farm.contract import JobStage
    from farm.render.cloth_track import read_track

    if spec.stage is not JobStage.RENDER or spec.cloth_track is None:
        return None
    track, _ = read_track(spec.cloth_track)
    inputs = track.inputs
    if inputs is None:
        return None
    # Lexically ('..' folded, symlinks not followed): a dataset whose image folders are
    # links to other storage is still the dataset.
    root = Path(os.path.normpath(spec.dataset_root.absolute()))
    if not all(Path(os.path.normpath(p)).is_relative_to(root) for p in inputs.image_paths):
        return None
    return inputs


def _load_inputs(spec: JobSpec) -> tuple[JobInputs, Path]:
    """The job's inputs: the prepared ``inputs.npz`` if present, else computed now; and
    the file they came from (for messages). Either way the source images of the frames
    the video will render are decoded first (:func:`check_source_images`): a missing or
    corrupt one is a bad input now, not a failed composite after the whole render.

    Runs before ``bpy`` is imported. An OSError reading or writing ``inputs.npz`` is
    left to :func:`main`, which calls it a storage failure."""
    from farm.render.job_inputs import (
        INPUTS_FILE,
        JobInputs,
        check_source_images,
        output_frame_count,
    )

    path = spec.output_dir / INPUTS_FILE
    if path.exists():
        try:
            inputs = JobInputs.load(path)
        except (KeyError, ValueError) as exc:
            raise DataError(path, None, "job inputs written by JobInputs.save", str(exc)) from exc
        check_source_images(inputs, output_frame_count(spec, inputs))
        return inputs, path
    cached = _body_cache(spec)
    if cached is not None:
        check_source_images(cached, output_frame_count(spec, cached))
        try:
            cached.save(path)  # compositing on the worker reads the image paths from it
        except OSError as exc:
            _name_file(exc, path)
            raise
        assert spec.cloth_track is not None  # only a render has a body cache
        return cached, spec.cloth_track
    from farm.render.job_inputs import prepare_job_inputs

    inputs = prepare_job_inputs(spec)  # checks the images of the frames to render
    try:
        inputs.save(path)  # compositing on the worker reads the image paths from it
    except OSError as exc:
        _name_file(exc, path)
        raise
    return inputs, spec.dataset_root / "sequenceFiles" / spec.split / f"{spec.sequence}.pkl"


def main(argv: list[str]) -> int:
    """``python -m blender_jobs JOB.json``: one job, then exit with its status;
    ``python -m blender_jobs --serve``: a session (:func:`serve`)."""
    started = time.perf_counter()
    if argv[1:] == [SERVE_FLAG]:
        return serve(sys.stdin)
    if len(argv) != 2:
        print(f"usage: python -m blender_jobs JOB.json | {SERVE_FLAG}", file=sys.stderr)
        return EXIT_BAD_INPUT
    signal.signal(signal.SIGTERM, _on_sigterm)
    return run_job_file(Path(argv[1]), started)


def run_job_file(job_file: Path, started: float) -> int:
    """One job, from its spec file to ``result.json`` (or the result line) and the exit
    status: the whole job of a fresh process and of each job of a session, so the two
    modes cannot drift apart. ``started``: when the job was handed over (failures are
    timed from there). SIGTERM must already be routed to :func:`_on_sigterm`."""
    job_path = job_file.resolve()
    out_dir = job_path.parent
    spec: JobSpec | None = None
    try:
        spec = _load_spec(job_path)
        out_dir = spec.output_dir
        out_dir.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        inputs, source = _load_inputs(spec)  # before bpy: a bad input fails fast
        prepare_s = time.perf_counter() - t0
        from blender_jobs.threads import import_bpy

        import_bpy()  # first, under the worker's thread cap
        from blender_jobs.job import Terminated, emit_progress, run_job
        from blender_jobs.render import DeviceUnavailable, RenderError

        try:
            emit_progress({"stage": "prepared", "frames": int(inputs.n_frames)})
            result = run_job(spec, inputs, inputs_source=source, emit=emit_progress, stop=_STOP.get)
            result = result.model_copy(
                update={"timings": result.timings.model_copy(update={"prepare_s": prepare_s})}
            )
            result = _check_renders(spec, result, started)
        except DeviceUnavailable as exc:
            result = _fail(FailureClass.DEVICE, str(exc), spec, started)
        except RenderError as exc:
            # Cycles reports a frame it could not write as a render error; on a full or
            # read-only disk that is the disk's fault, not the scene's.
            trouble = disk_trouble(out_dir)
            if trouble is not None:
                result = _fail(FailureClass.STORAGE, f"{exc} ({trouble})", spec, started)
            else:
                result = _fail(FailureClass.RENDER, str(exc), spec, started)
        except Terminated as exc:
            result = _fail(FailureClass.KILLED, str(exc), spec, started)
    except ValidationError as exc:
        source = job_path if spec is None else spec.output_dir
        result = _fail(FailureClass.BAD_INPUT, _describe_validation(exc, source), spec, started)
    except (DataError, SettingsError) as exc:
        result = _fail(FailureClass.BAD_INPUT, str(exc), spec, started)
    except MemoryError:
        result = _fail(FailureClass.OUT_OF_MEMORY, "out of memory", spec, started)
    except OSError as exc:
        if is_storage_error(exc):
            result = _fail(FailureClass.STORAGE, storage_message(exc, out_dir), spec, started)
        else:
            result = _internal(exc, spec, started)
    except Exception as exc:  # a bug: keep the traceback for whoever reads the result
        result = _internal(exc, spec, started)
    try:
        _write_result(result, out_dir)
    except OSError as exc:
        # The disk that failed the job may be the one result.json goes on: hand the
        # result to the worker on stdout (one line, one write) and say why on stderr.
        print(
            f"blender_jobs: could not write the result: {storage_message(exc, out_dir)}",
            file=sys.stderr,
            flush=True,
        )
        sys.stdout.write(RESULT_LINE_PREFIX + result.model_dump_json() + "\n")
        sys.stdout.flush()
        return EXIT_RESULT_UNWRITTEN
    if result.ok:
        print(f"blender_jobs: {result.video}: {result.stop_reason.value}: {result.message}")
        return EXIT_OK
    print(f"blender_jobs: job failed ({result.failure_class}): {result.message}", file=sys.stderr)
    return EXIT_BAD_INPUT if result.failure_class is FailureClass.BAD_INPUT else EXIT_FAILED


def _internal(exc: BaseException, spec: JobSpec | None, started: float) -> JobResult:
    """A bug: the result keeps the traceback for whoever reads it."""
    tb = traceback.format_exc()
    print(tb, file=sys.stderr)
    return _fail(FailureClass.INTERNAL, f"{type(exc).__name__}: {exc}\n{tb[-4000:]}", spec, started)


# -- the session: many jobs in one process ---------------------------------------------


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
        started = time.perf_counter()
        n += 1
        _STOP.clear()
        signal.signal(signal.SIGTERM, _on_sigterm)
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
        rc = run_job_file(Path(path), started)
        _flush_output()
        _session_line(JOB_END_PREFIX, job=n, path=path, rc=rc)
        if _STOP:
            return rc


def _warm_up() -> None:
    """Import what every job imports, in a fresh job's order (the job's inputs before
    ``bpy``), so that no job pays for it after the session's first."""
    import farm.render.cloth_track
    import farm.render.job_inputs
    import farm.render.scene_plan  # noqa: F401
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


if __name__ == "__main__":
    sys.exit(main(sys.argv))
