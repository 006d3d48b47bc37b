"""The cloth track on the Blender side: a simulation writes it (:func:`save_track`), a
render checks that the track it read is this video's (:func:`check_track`).
"""

from __future__ import annotations

import numpy as np

from blender_jobs.tally import JobTally
from farm.contract import JobResult, JobSpec
from farm.errors import DataError
from farm.scene.cloth_track import ClothTrack, write_track
from farm.scene.job_inputs import JobInputs
from farm.scene.scene_plan import ScenePlan


def save_track(
    spec: JobSpec, inputs: JobInputs, plan: ScenePlan, tally: JobTally, result: JobResult
) -> JobResult:
    """Write the simulation's cloth track to ``spec.cloth_track``, with the plan's bed
    axes and the body cache (the inputs of the frames it kept); its result says so."""
    assert spec.cloth_track is not None  # the spec's validator makes sure
    n_vertices = (plan.cloth.grid + 1) ** 2
    vertices = (
        np.stack(tally.cloth).astype(np.float32)
        if tally.cloth
        else np.zeros((0, n_vertices, 3), dtype=np.float32)
    )
    track = ClothTrack(
        video=spec.track_name,
        spec_digest=spec.digest(),
        grid=plan.cloth.grid,
        width_m=plan.blanket.width_m,
        length_m=plan.blanket.length_m,
        frames=np.asarray(result.frames_written, dtype=np.int32),
        vertices=vertices,
        min_body_distance_m=np.asarray(result.min_body_distance_m, dtype=np.float32),
        coverage=np.asarray(result.coverage, dtype=np.float32),
        settle_frames=result.settle_frames,
        settle_residual_m_s=result.settle_residual_m_s,
        stop_reason=result.stop_reason.value,
        stop_frame=result.stop_frame,
        message=result.message,
        failure_class=result.failure_class.value if result.failure_class else None,
        timings={k: tally.timings[k] for k in ("scene_s", "settle_s", "simulate_s")},
        bed_axes=plan.axes,
        blanket_draw=plan.blanket_draw,
        inputs=inputs.head(len(result.frames_written)),
    )
    digest = write_track(spec.cloth_track, track)
    return result.model_copy(update={"cloth_track_sha256": digest})


def check_track(spec: JobSpec, plan: ScenePlan, track: ClothTrack) -> None:
    """The track must be this video's simulation, of this blanket, frame for frame."""
    path = spec.cloth_track
    assert path is not None
    if track.video != spec.track_name:
        raise DataError(path, "video", f"the simulation of {spec.track_name}", track.video)
    dims = (plan.cloth.grid, plan.blanket.width_m, plan.blanket.length_m)
    if (track.grid, track.width_m, track.length_m) != dims:
        raise DataError(
            path,
            "grid",
            f"a blanket of grid {dims[0]}, {dims[1]} x {dims[2]} m",
            f"grid {track.grid}, {track.width_m} x {track.length_m} m",
        )
    n = len(track.frames)
    if list(track.frames) != [int(f) for f in plan.frames[:n]]:
        raise DataError(path, "frames", f"the video's first {n} source frames", str(track.frames))
