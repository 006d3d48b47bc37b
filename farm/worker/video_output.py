"""A rendered job's video in its staging folder: the renders composited onto their
source frames with masks (:mod:`farm.compositing`), the labels the export reads
(:mod:`farm.labels`), and the manifest that makes it a video.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING

import cv2

from farm.compositing import alpha_over
from farm.contract import RENDER_PATTERN, FailureClass, JobResult, JobSpec, StopReason
from farm.errors import DataError, StorageError
from farm.labels.gt_check import check_labels
from farm.scene.job_inputs import INPUTS_FILE, JobInputs
from farm.storage.finished_videos import VideoFolder
from farm.storage.layout import ManifestFrame, write_manifest
from farm.storage.paths import spec_relative_to_roots

if TYPE_CHECKING:
    from farm.labels.labels_file import VideoLabels


def failed(result: JobResult, failure: FailureClass, message: str) -> JobResult:
    """The render's result as a failure of ``failure`` (a step after Blender failed)."""
    update = {"stop_reason": StopReason.ERROR, "failure_class": failure, "message": message}
    return result.model_copy(update=update)


def finish_video(spec: JobSpec, result: JobResult, staging: Path, t_start: float) -> JobResult:
    """Composite a successful render into ``staging``, label it, check its ground truth
    and write its manifest; the result with those timings and the check, or an error
    result (``bad_input`` for the inputs, ``storage`` for a disk) when a step failed.
    ``t_start``: when the job began (its ``total_s`` counts from there)."""
    t0, c0 = time.monotonic(), time.process_time()
    try:
        staging.mkdir(parents=True, exist_ok=True)
        frames = composite_result(spec, result, staging)
    except DataError as exc:
        return failed(result, FailureClass.BAD_INPUT, f"compositing failed: {exc}")
    except (OSError, StorageError) as exc:
        return failed(result, FailureClass.STORAGE, f"compositing failed: {exc}")
    composite_s, composite_cpu_s = time.monotonic() - t0, time.process_time() - c0
    t0, c0 = time.monotonic(), time.process_time()
    labels = write_frame_labels(spec, staging, frames)
    timings = result.timings.model_copy(
        update={
            "composite_s": composite_s,
            "composite_cpu_s": composite_cpu_s,
            "labels_s": time.monotonic() - t0,
            "labels_cpu_s": time.process_time() - c0,
            "total_s": time.monotonic() - t_start,
        }
    )
    result = result.model_copy(update={"timings": timings})
    # The 2D check of the subject's ground truth goes into the result before the
    # manifest is written, so meta.json and the ledger (complete's gt_suspect) carry it.
    result = result.model_copy(update={"ground_truth": check_labels(labels, spec.subject)})
    try:
        write_manifest(
            staging,
            spec_relative_to_roots(spec),
            result,
            frames,
            attempt=spec.output_dir.name,
            extra_versions={"opencv": cv2.__version__},
        )
    except OSError as exc:
        return failed(result, FailureClass.STORAGE, f"could not write the manifest: {exc}")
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

    video = VideoFolder(
        split=spec.split,
        sequence=spec.sequence,
        video=spec.video_name,
        folder=str(staging),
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
    done = alpha_over.composite_video(
        Path(spec.output_dir),
        RENDER_PATTERN,
        result.frames_written,
        [Path(by_frame[f]) for f in result.frames_written],
        staging,
    )
    return [
        ManifestFrame(frame=c.frame, image=c.image, mask=c.mask, coverage=c.coverage) for c in done
    ]
