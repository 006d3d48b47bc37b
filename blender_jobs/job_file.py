"""One job from its spec file to its result: what a fresh ``python -m blender_jobs
JOB.json`` does, and what a session does for each job, so the two cannot drift apart.

Whatever happens (a spec that does not parse, a malformed sequence, a missing image,
a Cycles failure, a full disk, a bug, SIGTERM) the job ends by writing ``result.json``
with a stop reason and a message: into the spec's ``output_dir``, or next to the job
file when the spec itself cannot be read. When that file cannot be written either, the
result is printed as one line on stdout (:data:`farm.contract.RESULT_LINE_PREFIX`).
The job's inputs are read and checked before ``bpy`` is imported: a bad input fails in
seconds, without Blender's start-up.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import time
import traceback
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING

from pydantic import ValidationError

from blender_jobs.disk import (
    check_renders,
    disk_trouble,
    is_storage_error,
    name_file,
    storage_message,
)
from farm.contract import (
    EXIT_BAD_INPUT,
    EXIT_FAILED,
    EXIT_OK,
    EXIT_RESULT_UNWRITTEN,
    RESULT_FILE,
    RESULT_LINE_PREFIX,
    FailureClass,
    JobResult,
    JobSpec,
)
from farm.errors import DataError, SettingsError

if TYPE_CHECKING:
    from farm.scene.job_inputs import JobInputs

#: Set by SIGTERM; the frame loop stops at its next safe point. The handler must not
#: raise: an exception raised while Cycles' Python render callback runs is swallowed
#: by Blender (logged as a render error) and the job would carry on.
STOP: dict[str, str] = {}


def on_sigterm(signum: int, frame: FrameType | None) -> None:
    STOP["signal"] = signal.Signals(signum).name


def _fail(failure: FailureClass, message: str, spec: JobSpec | None, started: float) -> JobResult:
    """:meth:`JobResult.failure` timed from the process's start."""
    return JobResult.failure(spec, failure, message, time.perf_counter() - started)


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
        name_file(exc, out_dir / RESULT_FILE)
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
    from farm.scene.cloth_track import read_track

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
    from farm.scene.job_inputs import (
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
            name_file(exc, path)
            raise
        assert spec.cloth_track is not None  # only a render has a body cache
        return cached, spec.cloth_track
    from farm.scene.job_inputs import prepare_job_inputs

    inputs = prepare_job_inputs(spec)  # checks the images of the frames to render
    try:
        inputs.save(path)  # compositing on the worker reads the image paths from it
    except OSError as exc:
        name_file(exc, path)
        raise
    return inputs, spec.dataset_root / "sequenceFiles" / spec.split / f"{spec.sequence}.pkl"


def run_job_file(job_file: Path, started: float, cpu_started: float = 0.0) -> int:
    """One job, from its spec file to ``result.json`` (or the result line) and the exit
    status: the whole job of a fresh process and of each job of a session, so the two
    modes cannot drift apart. ``started``: when the job was handed over (failures are
    timed from there); ``cpu_started``: the process's ``time.process_time()`` then (0
    for a fresh process, whose start and imports count as the job's). SIGTERM must
    already be routed to :func:`on_sigterm`."""
    job_path = job_file.resolve()
    out_dir = job_path.parent
    spec: JobSpec | None = None
    try:
        spec = _load_spec(job_path)
        out_dir = spec.output_dir
        out_dir.mkdir(parents=True, exist_ok=True)
        t0, c0 = time.perf_counter(), time.process_time()
        inputs, source = _load_inputs(spec)  # before bpy: a bad input fails fast
        prepare_s, prepare_cpu_s = time.perf_counter() - t0, time.process_time() - c0
        from blender_jobs.threads import import_bpy

        import_bpy()  # first, under the worker's thread cap
        from blender_jobs.job import run_job
        from blender_jobs.render import DeviceUnavailable, RenderError
        from blender_jobs.tally import Terminated, emit_progress

        try:
            emit_progress({"stage": "prepared", "frames": int(inputs.n_frames)})
            result = run_job(spec, inputs, inputs_source=source, emit=emit_progress, stop=STOP.get)
            # process_time() here: the whole process so far (its start and imports too).
            timings = {"prepare_s": prepare_s, "prepare_cpu_s": prepare_cpu_s}
            timings["process_cpu_s"] = time.process_time() - cpu_started
            result = result.model_copy(
                update={"timings": result.timings.model_copy(update=timings)}
            )
            result = check_renders(spec, result, started)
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
