"""Telling a disk's failure from the job's: a full, read-only or failing work dir is
a ``storage`` failure (retried elsewhere, not counted), so the job process checks for
it wherever a write or a render went wrong, and names the file.
"""

from __future__ import annotations

import errno
import os
import shutil
import time
from pathlib import Path

from farm.contract import RENDER_PATTERN, FailureClass, JobResult, JobSpec, JobStage

#: errnos that mean the disk, not the job: full, read-only, over quota, failing.
STORAGE_ERRNOS = frozenset({errno.ENOSPC, errno.EROFS, errno.EDQUOT, errno.EIO})
#: Below this many free bytes on the work dir's file system a render that was not
#: written is put down to the disk (a frame's PNG needs more than this).
LOW_SPACE_BYTES = 1 << 20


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


def name_file(exc: OSError, path: Path) -> None:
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


def check_renders(spec: JobSpec, result: JobResult, started: float) -> JobResult:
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
    return JobResult.failure(spec, failure, message, time.perf_counter() - started)
