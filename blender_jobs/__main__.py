"""``python -m blender_jobs JOB.json``: one job in one process, always with a result.

Whatever happens (a spec that does not parse, a malformed sequence, a missing image,
a Cycles failure, a bug, SIGTERM) the process ends by writing ``result.json`` with a
stop reason and a message: into the spec's ``output_dir``, or next to the job file
when the spec itself cannot be read. Exit status: 0 for any completed stop reason,
2 for bad input, 1 for every other failure.
"""

from __future__ import annotations

import signal
import sys
import time
import traceback
from pathlib import Path
from types import FrameType

from pydantic import ValidationError

from farm.contract import RESULT_FILE, FailureClass, JobResult, JobSpec
from farm.errors import DataError, SettingsError

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2


#: Set by SIGTERM; the frame loop stops at its next safe point. The handler must not
#: raise: an exception raised while Cycles' Python render callback runs is swallowed
#: by Blender (logged as a render error) and the job would carry on.
_STOP: dict[str, str] = {}


def _on_sigterm(signum: int, frame: FrameType | None) -> None:
    _STOP["signal"] = signal.Signals(signum).name


def _fail(failure: FailureClass, message: str, spec: JobSpec | None, started: float) -> JobResult:
    """:meth:`JobResult.failure` timed from the process's start."""
    return JobResult.failure(spec, failure, message, time.perf_counter() - started)


def _write_result(result: JobResult, out_dir: Path) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = out_dir / (RESULT_FILE + ".tmp")
    tmp.write_text(result.model_dump_json(indent=2))
    tmp.replace(out_dir / RESULT_FILE)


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


def _load_inputs(spec: JobSpec):  # -> (JobInputs, Path)
    """The job's inputs: the prepared ``inputs.npz`` if present, else computed now."""
    from farm.render.job_inputs import INPUTS_FILE, JobInputs

    path = spec.output_dir / INPUTS_FILE
    if path.exists():
        try:
            return JobInputs.load(path), path
        except (OSError, KeyError, ValueError) as exc:
            raise DataError(path, None, "job inputs written by JobInputs.save", str(exc)) from exc
    from farm.render.job_inputs import prepare_job_inputs

    inputs = prepare_job_inputs(spec)
    inputs.save(path)  # compositing on the worker reads the image paths from it
    return inputs, spec.dataset_root / "sequenceFiles" / spec.split / f"{spec.sequence}.pkl"


def main(argv: list[str]) -> int:
    started = time.perf_counter()
    if len(argv) != 2:
        print("usage: python -m blender_jobs JOB.json", file=sys.stderr)
        return EXIT_BAD_INPUT
    job_path = Path(argv[1]).resolve()
    out_dir = job_path.parent
    signal.signal(signal.SIGTERM, _on_sigterm)
    spec: JobSpec | None = None
    try:
        spec = _load_spec(job_path)
        out_dir = spec.output_dir
        out_dir.mkdir(parents=True, exist_ok=True)
        from blender_jobs.job import Terminated, emit_progress, run_job
        from blender_jobs.render import DeviceUnavailable, RenderError

        try:
            t0 = time.perf_counter()
            inputs, source = _load_inputs(spec)
            prepare_s = time.perf_counter() - t0
            emit_progress({"stage": "prepared", "frames": int(inputs.n_frames)})
            result = run_job(spec, inputs, inputs_source=source, emit=emit_progress, stop=_STOP.get)
            result = result.model_copy(
                update={"timings": result.timings.model_copy(update={"prepare_s": prepare_s})}
            )
        except DeviceUnavailable as exc:
            result = _fail(FailureClass.DEVICE, str(exc), spec, started)
        except RenderError as exc:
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
    except Exception as exc:  # a bug: keep the traceback for whoever reads the result
        tb = traceback.format_exc()
        print(tb, file=sys.stderr)
        result = _fail(
            FailureClass.INTERNAL,
            f"{type(exc).__name__}: {exc}\n{tb[-4000:]}",
            spec,
            started,
        )
    try:
        _write_result(result, out_dir)
    except OSError as exc:
        print(f"blender_jobs: could not write {out_dir / RESULT_FILE}: {exc}", file=sys.stderr)
        print(result.model_dump_json(indent=2), file=sys.stderr)
        return EXIT_FAILED
    if result.ok:
        print(f"blender_jobs: {result.video}: {result.stop_reason.value}: {result.message}")
        return EXIT_OK
    print(f"blender_jobs: job failed ({result.failure_class}): {result.message}", file=sys.stderr)
    return EXIT_BAD_INPUT if result.failure_class is FailureClass.BAD_INPUT else EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main(sys.argv))
