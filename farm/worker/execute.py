"""Run one job on this machine: the Blender process, then compositing and the manifest.

This is the worker's whole job minus the ledger: the farm's Celery task calls
:func:`execute_job` and promotes the staging folder when it still owns the job.
Blender is supervised by :mod:`farm.worker.supervise` (a process group of its own, or
a render worker's session: :mod:`farm.worker.blender_session`); the finished renders
become a video in :mod:`farm.worker.video_output`.
"""

from __future__ import annotations

import time
from pathlib import Path

from farm.contract import JobResult, JobSpec, JobStage
from farm.worker.blender_call import NO_OPTIONS, BlenderCall, BlenderRunner
from farm.worker.supervise import run_blender
from farm.worker.video_output import finish_video


def execute_job(
    spec: JobSpec,
    video_staging_dir: Path,
    call: BlenderCall = NO_OPTIONS,
    *,
    session: BlenderRunner | None = None,
) -> JobResult:
    """Render one job and composite it into ``video_staging_dir`` with its manifest
    (a simulate job only runs Blender: it writes the spec's cloth track).

    On success the staging folder holds the finished video (frames, masks,
    ``meta.json``, ``preview.jpg``), ready for :func:`farm.storage.layout.promote`.
    A failed job leaves it without a manifest and returns the error result.

    ``call`` holds the run's options (progress, cancel, timeout, log).

    With a ``session`` (``farm worker --blender-session``) a render-stage job runs in
    that long-lived Blender process instead of a fresh one; simulations and combined
    jobs always get a fresh process (a cloth solver's state is heavy, and the
    combined path stays as it is).
    """
    t_start = time.monotonic()
    if session is not None and spec.stage is JobStage.RENDER:
        result = session.run(spec, call)
    else:
        result = run_blender(spec, call)
    if not result.ok or spec.stage is JobStage.SIMULATE:
        return result  # a simulation's output is its cloth track: nothing to composite
    return finish_video(spec, result, Path(video_staging_dir), t_start)
