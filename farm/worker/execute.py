"""Run one job on this machine: the Blender process, then compositing and the manifest.

This is the worker's whole job minus the ledger: the farm's Celery task calls
:func:`execute_job` and promotes the staging folder when it still owns the job.
Blender runs as ``python -m blender_jobs job.json`` in its own process group, so a
timeout or a cancel can kill it together with anything it started, and its memory
and crashes stay out of the caller.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

import cv2

from farm.contract import (
    PROGRESS_PREFIX,
    RENDER_PATTERN,
    RESULT_FILE,
    SPEC_FILE,
    FailureClass,
    JobResult,
    JobSpec,
    StopReason,
)
from farm.errors import DataError, StorageError
from farm.labels.gt_check import check_labels
from farm.render import compositing
from farm.render.job_inputs import INPUTS_FILE, JobInputs
from farm.storage.layout import ManifestFrame, write_manifest
from farm.util.child_process import child_preexec

if TYPE_CHECKING:
    from farm.labels.labels_file import VideoLabels

#: Seconds between SIGTERM and SIGKILL of the Blender process group.
KILL_GRACE_S = 10.0
_POLL_S = 0.2
_TAIL_LINES = 40

ProgressCallback = Callable[[dict[str, Any]], None]


def _cgroup_oom_kills() -> int | None:
    """The cgroup's OOM-kill counter (cgroup v2), to tell an OOM kill from others."""
    try:
        for line in Path("/sys/fs/cgroup/memory.events").read_text().splitlines():
            key, _, value = line.partition(" ")
            if key == "oom_kill":
                return int(value)
    except (OSError, ValueError):
        return None
    return None


def _kill_group(proc: subprocess.Popen, grace_s: float) -> None:
    """SIGTERM the whole process group, then SIGKILL it if it is still there."""
    try:
        os.killpg(proc.pid, signal.SIGTERM)
    except ProcessLookupError:
        return
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=grace_s)
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)  # also reaps children left in the group
    proc.wait()


def _pump(
    stream: TextIO, log: TextIO | None, tail: deque[str], on_progress: ProgressCallback | None
) -> None:
    for line in stream:
        if log is not None:
            log.write(line)
            log.flush()
        tail.append(line.rstrip("\n"))
        if line.startswith(PROGRESS_PREFIX) and on_progress is not None:
            try:
                event = json.loads(line[len(PROGRESS_PREFIX) :])
            except json.JSONDecodeError:
                continue
            try:
                on_progress(event)
            except Exception as exc:  # a callback bug must not stall the job's output
                if log is not None:
                    log.write(f"farm.worker.execute: on_progress raised {exc!r}\n")


def run_blender(
    spec: JobSpec,
    *,
    on_progress: ProgressCallback | None = None,
    cancel: threading.Event | None = None,
    timeout_s: float | None = None,
    log_path: Path | None = None,
) -> JobResult:
    """Run the Blender process for ``spec`` and return its result (never raises for
    what happened inside Blender: a death without ``result.json`` becomes an error
    result classed killed / out_of_memory / timeout / internal)."""
    out = Path(spec.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    job_file = out / SPEC_FILE
    job_file.write_text(spec.model_dump_json(indent=2))
    result_file = out / RESULT_FILE
    result_file.unlink(missing_ok=True)  # never read a previous attempt's result

    started = time.monotonic()
    oom_before = _cgroup_oom_kills()
    tail: deque[str] = deque(maxlen=_TAIL_LINES)
    log = log_path.open("a", encoding="utf-8", errors="replace") if log_path else None
    why_killed: FailureClass | None = None
    try:
        proc = subprocess.Popen(
            [sys.executable, "-m", "blender_jobs", str(job_file)],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            text=True,
            errors="replace",
            bufsize=1,
            # Its own process group (killpg reaches everything), and SIGKILL if this
            # process dies: a worker killed mid-job must not leave Blender rendering.
            preexec_fn=child_preexec(new_session=True, death_signal=signal.SIGKILL),
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        reader = threading.Thread(
            target=_pump, args=(proc.stdout, log, tail, on_progress), daemon=True
        )
        reader.start()
        while proc.poll() is None:
            if cancel is not None and cancel.is_set():
                why_killed = FailureClass.KILLED
            elif timeout_s is not None and time.monotonic() - started > timeout_s:
                why_killed = FailureClass.TIMEOUT
            if why_killed is not None:
                _kill_group(proc, KILL_GRACE_S)
                break
            time.sleep(_POLL_S)
        rc = proc.wait()
        reader.join(timeout=30)
    finally:
        if log is not None:
            log.close()
    elapsed = time.monotonic() - started
    last = "\n".join(tail)

    if why_killed is FailureClass.TIMEOUT:
        return JobResult.failure(
            spec, why_killed, f"timed out after {timeout_s:.0f} s and was killed", elapsed
        )
    if why_killed is FailureClass.KILLED:
        return JobResult.failure(spec, why_killed, "cancelled and killed", elapsed)
    if result_file.exists():
        try:
            return JobResult.model_validate_json(result_file.read_text())
        except ValueError as exc:
            return JobResult.failure(
                spec, FailureClass.INTERNAL, f"unreadable {result_file}: {exc}", elapsed
            )
    if rc < 0:
        sig = signal.Signals(-rc).name
        oom_after = _cgroup_oom_kills()
        # SIGKILL that we did not send is the OOM killer's signature; the cgroup's
        # counter, where readable, tells it apart from a person's kill -9.
        counted = oom_before is not None and oom_after is not None
        oom = rc == -signal.SIGKILL and (not counted or oom_after > oom_before)
        if oom:
            return JobResult.failure(
                spec,
                FailureClass.OUT_OF_MEMORY,
                f"Blender was killed by {sig} without a result (most likely the kernel's"
                f" out-of-memory killer); last output:\n{last}",
                elapsed,
            )
        return JobResult.failure(
            spec, FailureClass.KILLED, f"Blender died of {sig}; last output:\n{last}", elapsed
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
) -> JobResult:
    """Render one job and composite it into ``video_staging_dir`` with its manifest.

    On success the staging folder holds the finished video (frames, masks,
    ``meta.json``, ``preview.jpg``), ready for :func:`farm.storage.layout.promote`.
    A failed job leaves it without a manifest and returns the error result.
    """
    t_start = time.monotonic()
    result = run_blender(
        spec, on_progress=on_progress, cancel=cancel, timeout_s=timeout_s, log_path=log_path
    )
    if not result.ok:
        return result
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
