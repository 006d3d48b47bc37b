"""One job's frame loop: build the scene, settle the blanket, then simulate, check and
render one output frame at a time until a stop reason is reached.

Scene frames: 1 is the blanket's start state, frames 2 .. S + 1 settle it on the body
held in its start pose, and scene frame ``S + 1 + k`` is output frame ``k`` (source
frame ``inputs.frames[k]``). S is at least ``settle_frames`` (the paper's 24) and grows
until the blanket is at rest, at most to ``settle_max_frames``: the body's point cache
holds the start pose that long and is rewritten once S is known.
"""

from __future__ import annotations

import json
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import bpy
import cv2
import numpy as np

import farm
from blender_jobs import body as body_mod
from blender_jobs import cloth as cloth_mod
from blender_jobs import render as render_mod
from blender_jobs import scene as scene_mod
from farm.contract import (
    NO_HOLDOUT_PATTERN,
    PROGRESS_PREFIX,
    RENDER_PATTERN,
    SILHOUETTE_PATTERN,
    FailureClass,
    JobResult,
    JobSpec,
    StageTimings,
    StopReason,
)
from farm.errors import DataError
from farm.render import geometry
from farm.render.job_inputs import JobInputs

#: Samples of the diagnostic layers. The silhouette's alpha is thresholded at 0.5 by
#: the camera-alignment test: with 2 samples a pixel half covered by one sample reads
#: 0.5 (128/255 > 0.5) and silhouettes grow by ~2 % at 180x320; 16 keeps them exact.
SILHOUETTE_SAMPLES = 16
NO_HOLDOUT_SAMPLES = 4
#: Margin around the blanket's projected box for the border render, in pixels.
BORDER_MARGIN_PX = 4.0

Emit = Callable[[dict[str, Any]], None]
#: Returns the name of the signal that asked the job to stop, or None.
StopRequested = Callable[[str], str | None]


class Terminated(Exception):
    """The process was asked to stop (SIGTERM: cancelled, or out of time)."""


def emit_progress(event: dict[str, Any]) -> None:
    """One machine-readable progress line on stdout (parsed by farm.worker.execute)."""
    sys.stdout.write(PROGRESS_PREFIX + json.dumps(event, separators=(",", ":")) + "\n")
    sys.stdout.flush()


def blanket_color(seed: int) -> tuple[float, float, float]:
    """The video's colour, uniform in RGB, drawn from the job's seed."""
    r, g, b = np.random.default_rng(seed).uniform(0.0, 1.0, 3)
    return float(r), float(g), float(b)


def versions(device: str) -> dict[str, str]:
    return {
        "blanketgen-farm": farm.__version__,
        "blender": bpy.app.version_string,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "render_device": device,
    }


def output_frame_count(spec: JobSpec, inputs: JobInputs) -> int:
    n = inputs.n_frames
    return n if spec.frame_limit is None else min(n, spec.frame_limit)


def check_inputs(spec: JobSpec, inputs: JobInputs, n_out: int, source: Path) -> None:
    """Refuse inputs that cannot make a video, naming what is wrong."""
    if n_out == 0:
        raise DataError(source, "frames", f"at least one frame from start frame {spec.start_frame}")
    if int(inputs.frames[0]) != spec.start_frame:
        raise DataError(
            source,
            "frames",
            f"the track to start at frame {spec.start_frame}",
            str(int(inputs.frames[0])),
        )
    v = inputs.vertices[:n_out]
    if not np.all(np.isfinite(v)):
        raise DataError(source, "vertices", "finite body vertices", "NaN or inf")
    others = inputs.others
    if others is not None and others.size and not np.all(np.isfinite(others[:, :n_out])):
        raise DataError(source, "others", "finite bodies of the other subjects", "NaN or inf")
    faces = inputs.faces
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.min() < 0 or faces.max() >= v.shape[1]:
        raise DataError(source, "faces", f"(T, 3) vertex indices below {v.shape[1]}")
    for k in range(n_out):
        path = Path(inputs.image_paths[k])
        if not path.is_file():
            raise DataError(path, None, f"the source image of frame {int(inputs.frames[k])}")


def run_job(
    spec: JobSpec,
    inputs: JobInputs,
    *,
    inputs_source: Path,
    emit: Emit,
    stop: StopRequested = lambda key: None,
) -> JobResult:
    """Simulate and render one video into ``spec.output_dir``; returns its result.

    ``stop("signal")`` is polled between frames; when it names a signal the job raises
    :class:`Terminated` at that safe point. The bodies' point caches (derived data, tens
    of MB each for a long track) are removed afterwards.
    """
    try:
        return _run_job(spec, inputs, inputs_source=inputs_source, emit=emit, stop=stop)
    finally:
        (spec.output_dir / body_mod.PC2_FILE).unlink(missing_ok=True)
        for i in range(len(inputs.others)):
            (spec.output_dir / body_mod.other_pc2_file(i)).unlink(missing_ok=True)


def _run_job(
    spec: JobSpec,
    inputs: JobInputs,
    *,
    inputs_source: Path,
    emit: Emit,
    stop: StopRequested,
) -> JobResult:
    def check_stop(where: str) -> None:
        sig = stop("signal")
        if sig:
            raise Terminated(f"terminated by {sig} {where}")

    t_start = time.perf_counter()
    out = spec.output_dir
    st = spec.scene
    cs = st.cloth
    n_out = output_frame_count(spec, inputs)
    check_inputs(spec, inputs, n_out, inputs_source)
    color = blanket_color(spec.seed)
    frames = [int(f) for f in inputs.frames[:n_out]]

    def result(
        reason: StopReason,
        stop_frame: int | None,
        written: list[int],
        message: str,
        failure: FailureClass | None = None,
    ) -> JobResult:
        n = max(1, len(written))
        timings["total_s"] = time.perf_counter() - t_start
        return JobResult(
            spec_digest=spec.digest(),
            video=spec.video_name,
            frames_written=written,
            stop_frame=stop_frame,
            stop_reason=reason,
            failure_class=failure,
            message=message,
            timings=StageTimings(**timings),
            per_frame_simulate_s=timings["simulate_s"] / n,
            per_frame_render_s=timings["render_s"] / n,
            blanket_color=color,
            versions=versions(device),
            min_body_distance_m=distances,
            coverage=coverages,
            settle_frames=settle_used,
            settle_residual_m_s=residual,
        )

    timings = {k: 0.0 for k in StageTimings.model_fields}
    distances: list[float] = []
    coverages: list[float] = []
    settle_used = 0
    residual: float | None = None
    device = "unset"
    # The body holds its start pose for up to settle_cap frames (retimed once at rest).
    can_retime = st.body_driver == "mesh_cache"
    settle_cap = max(cs.settle_frames, cs.settle_max_frames) if can_retime else cs.settle_frames

    # --- the scene (paper: Data loading, Positioning) --------------------------------
    t0 = time.perf_counter()
    scene = scene_mod.new_empty_scene()
    cols = scene_mod.make_collections(scene)
    render_mod.configure_cycles(scene, spec.profile, spec.seed)
    device = render_mod.select_device(scene, spec.device)
    scene_mod.setup_view_layers(
        scene,
        silhouette=spec.diagnostics.body_silhouette,
        no_holdout=spec.diagnostics.blanket_without_holdout,
        silhouette_samples=SILHOUETTE_SAMPLES,
        no_holdout_samples=NO_HOLDOUT_SAMPLES,
    )
    cam_params = geometry.blender_camera(
        inputs.K, inputs.width, inputs.height, spec.profile.resolution_scale
    )
    camera = scene_mod.add_camera(scene, cam_params)
    n_scene_frames = settle_cap + n_out
    scene_mod.set_timeline(scene, n_scene_frames)

    first_body = inputs.vertices[0].astype(np.float64)
    axes = geometry.bed_axes(
        first_body,
        inputs.cam_R[0],
        inputs.cam_t[0],
        reading=st.bed_axes,
        joints=inputs.joints[0],
        track=inputs.vertices[:n_out] if st.bed_clearance == "track" else None,
    )
    g = geometry.gravity(axes, cs.gravity_m_s2)
    scene.use_gravity = True
    scene.gravity = tuple(float(x) for x in g)
    scene_mod.add_world(scene)
    scene_mod.add_sun(scene, geometry.sun_direction(axes, st.sun_elevation_deg), st.sun_strength)

    timeline = body_mod.body_timeline(inputs.vertices[:n_out], settle_cap)
    body_mod.add_body(cols[scene_mod.BODY], timeline, inputs.faces, out, driver=st.body_driver)
    # The other subjects: held out (a nearer person hides the blanket), never colliders;
    # in every frame, also where 3DPW marks their camera pose invalid: their body is
    # then less exact, but a blanket drawn over a nearer person is the worse error (it
    # showed on the demo's pair while the near subject's camera poses were invalid).
    others = [
        inputs.others[i, :n_out]
        for i in range(len(inputs.others) if st.other_subjects == "holdout" else 0)
    ]
    for i, track in enumerate(others):
        body_mod.add_other_body(
            cols[scene_mod.OTHERS],
            body_mod.body_timeline(track, settle_cap),
            inputs.faces,
            out,
            i,
            driver=st.body_driver,
        )
    bed_M = geometry.bed_matrix(
        axes,
        st.bed_distance_m,
        st.bed_size_m[2],
        first_body if st.bed_centre == "body" else None,
    )
    body_mod.add_bed(cols[scene_mod.BED], bed_M, st.bed_size_m)
    blanket_M = geometry.blanket_matrix(first_body, axes, st.blanket)
    blanket = cloth_mod.add_blanket(
        cols[scene_mod.BLANKET], blanket_M, st.blanket, cs, n_scene_frames, color
    )
    timings["scene_s"] = time.perf_counter() - t0

    def check(body_vertices: np.ndarray, cloth: np.ndarray) -> geometry.ClothCheck:
        return geometry.check_cloth(
            cloth,
            body_vertices,
            blanket.edges,
            blanket.rest_lengths,
            falloff_threshold_m=st.falloff_threshold_m,
            max_distance_m=st.blowup_max_distance_m,
            max_stretch=st.blowup_max_stretch,
            max_stretched_fraction=st.blowup_stretched_fraction,
        )

    # --- settle (paper: 24 frames before the video starts; then until at rest) -------
    t0 = time.perf_counter()
    scene.frame_set(1)
    previous = cloth_mod.cloth_world_vertices(blanket)
    for i in range(1, settle_cap + 1):
        check_stop(f"while settling (step {i})")
        scene.frame_set(1 + i)
        settle_used = i
        current = cloth_mod.cloth_world_vertices(blanket)
        verdict = check(first_body, current)
        if verdict.verdict == "unstable":
            timings["settle_s"] = time.perf_counter() - t0
            return result(
                StopReason.SIMULATION_UNSTABLE,
                frames[0],
                [],
                f"while settling (step {i}, at least {cs.settle_frames}): {verdict.message}",
                FailureClass.SIMULATION,
            )
        residual = geometry.max_vertex_speed(previous, current, scene.render.fps)
        previous = current
        emit(
            {
                "stage": "settle",
                "done": i,
                "total": cs.settle_frames if i <= cs.settle_frames else i,
                "speed_m_s": round(residual, 4),
            }
        )
        if i >= cs.settle_frames and residual < cs.rest_speed_m_s:
            break
    if settle_used < settle_cap:
        body_mod.retime_body(out, inputs.vertices[:n_out], settle_used)
        for i, track in enumerate(others):
            body_mod.retime_body(out, track, settle_used, pc2_name=body_mod.other_pc2_file(i))
    timings["settle_s"] = time.perf_counter() - t0

    # --- the video ---------------------------------------------------------------
    written: list[int] = []
    low_run: list[int] = []  # source frames of the current stretch of low coverage

    def low_coverage(n_written_low: int) -> JobResult:
        """Stop with the stretch of too little coverage left out of the video."""
        keep = len(written) - n_written_low
        for dropped in written[keep:]:
            drop_renders(spec, dropped)
        del written[keep:], distances[keep:], coverages[keep:]
        return result(
            StopReason.LOW_COVERAGE,
            low_run[0],
            written,
            f"at frame {low_run[0]}: the blanket hid less than {st.min_coverage:.0%} of the"
            f" torso and leg joints for {len(low_run)} frames in a row",
        )

    for k, src in enumerate(frames):
        check_stop(f"before frame {src}")
        if not bool(inputs.valid[k]):
            return result(
                StopReason.INVALID_CAMERA_POSE,
                src,
                written,
                f"campose_valid is false for subject {spec.subject} at frame {src}",
            )
        t0 = time.perf_counter()
        scene.frame_set(settle_used + 1 + k)
        cloth = cloth_mod.cloth_world_vertices(blanket)
        verdict = check(inputs.vertices[k], cloth)
        timings["simulate_s"] += time.perf_counter() - t0
        if verdict.verdict == "unstable":
            return result(
                StopReason.SIMULATION_UNSTABLE,
                src,
                written,
                f"at frame {src}: {verdict.message}",
                FailureClass.SIMULATION,
            )
        if verdict.verdict == "fell_off":
            return result(
                StopReason.BLANKET_FELL_OFF, src, written, f"at frame {src}: {verdict.message}"
            )
        eye = geometry.camera_center(inputs.cam_R[k], inputs.cam_t[k])
        cov = geometry.joint_coverage(
            inputs.joints[k],
            cloth,
            blanket.triangles,
            eye,
            body=(inputs.vertices[k], inputs.faces),
        )
        low_run = [*low_run, src] if cov < st.min_coverage else []
        if len(low_run) >= st.coverage_frames:
            return low_coverage(len(low_run) - 1)
        distances.append(verdict.min_distance_m)
        coverages.append(round(cov, 4))

        t0 = time.perf_counter()
        scene_mod.set_camera_pose(camera, inputs.cam_R[k], inputs.cam_t[k])
        render_frame(spec, scene, blanket, cam_params, inputs.cam_R[k], inputs.cam_t[k], src)
        timings["render_s"] += time.perf_counter() - t0
        check_stop(f"while rendering frame {src}")  # Cycles may have been cut short
        written.append(src)
        emit(
            {
                "stage": "frame",
                "frame": src,
                "done": len(written),
                "total": n_out,
                "min_distance_m": round(verdict.min_distance_m, 5),
                "coverage": round(cov, 3),
                "simulate_s": round(timings["simulate_s"] / len(written), 3),
                "render_s": round(timings["render_s"] / len(written), 3),
            }
        )

    if low_run:  # the video ends on too little coverage: those frames are no examples
        return low_coverage(len(low_run))
    if n_out < inputs.n_frames:
        return result(
            StopReason.FRAME_LIMIT,
            int(inputs.frames[n_out]),
            written,
            f"frame limit of {spec.frame_limit} output frames reached",
        )
    return result(StopReason.END_OF_SEQUENCE, None, written, "reached the end of the sequence")


def drop_renders(spec: JobSpec, src: int) -> None:
    """Remove the renders of a frame that will not be part of the video."""
    for pattern in (RENDER_PATTERN, SILHOUETTE_PATTERN, NO_HOLDOUT_PATTERN):
        (spec.output_dir / pattern.format(frame=src)).unlink(missing_ok=True)


def render_frame(
    spec: JobSpec,
    scene: bpy.types.Scene,
    blanket: cloth_mod.Blanket,
    cam: geometry.BlenderCamera,
    R: np.ndarray,
    t: np.ndarray,
    src: int,
) -> None:
    """The blanket render (and diagnostics) of the current scene frame."""
    out = spec.output_dir
    path = out / RENDER_PATTERN.format(frame=src)
    box = (0.0, 1.0, 0.0, 1.0)
    if spec.profile.crop_to_blanket:
        cloth = cloth_mod.cloth_world_vertices(blanket)
        uv, depth = geometry.project(cloth, cam.K, R, t)
        uv = uv[depth > 0]
        box = geometry.bbox_of_points(uv, cam.resolution_x, cam.resolution_y, BORDER_MARGIN_PX)
    if box is None:  # the blanket is out of view: nothing to render
        empty = np.zeros((cam.resolution_y, cam.resolution_x, 4), dtype=np.uint8)
        if not cv2.imwrite(str(path), empty):
            raise render_mod.RenderError(f"could not write {path}")
    else:
        render_mod.set_border(scene, None if box == (0.0, 1.0, 0.0, 1.0) else box)
        render_mod.render_layer(scene, scene_mod.MAIN_LAYER, path, denoise=spec.profile.denoise)
    render_mod.set_border(scene, None)
    if spec.diagnostics.body_silhouette:
        path = out / SILHOUETTE_PATTERN.format(frame=src)
        render_mod.render_layer(scene, scene_mod.SILHOUETTE_LAYER, path, denoise=False)
    if spec.diagnostics.blanket_without_holdout:
        path = out / NO_HOLDOUT_PATTERN.format(frame=src)
        render_mod.render_layer(scene, scene_mod.NO_HOLDOUT_LAYER, path, denoise=False)
