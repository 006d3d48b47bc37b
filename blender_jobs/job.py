"""One job's frame loop: build the scene, settle the blanket, then simulate, check and
render one output frame at a time until a stop reason is reached (ARCHITECTURE.md,
"A job's frame loop").
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import bpy
import cv2
import numpy as np

from blender_jobs import body as body_mod
from blender_jobs import cloth as cloth_mod
from blender_jobs import render as render_mod
from blender_jobs import scene as scene_mod
from blender_jobs.render_phases import recorded_phases
from blender_jobs.tally import Emit, JobTally, StopRequested, check_stop
from blender_jobs.track_stage import check_track, save_track
from farm.contract import (
    NO_HOLDOUT_PATTERN,
    RENDER_PATTERN,
    SILHOUETTE_PATTERN,
    FailureClass,
    JobResult,
    JobSpec,
    JobStage,
    SceneSettings,
    StopReason,
)
from farm.scene import geometry
from farm.scene.cloth_track import ClothTrack, read_track
from farm.scene.job_inputs import JobInputs, output_frame_count
from farm.scene.scene_plan import ScenePlan, build_scene_plan, check_inputs

#: Samples of the diagnostic layers. The silhouette's alpha is thresholded at 0.5 by
#: the camera-alignment test: with 2 samples a pixel half covered by one sample reads
#: 0.5 (128/255 > 0.5) and silhouettes grow by ~2 % at 180x320; 16 keeps them exact.
SILHOUETTE_SAMPLES = 16
NO_HOLDOUT_SAMPLES = 4
#: Margin around the blanket's projected box for the border render, in pixels.
BORDER_MARGIN_PX = 4.0


@dataclass
class BuiltScene:
    """The Blender objects the later stages drive (everything else stays as built)."""

    scene: bpy.types.Scene
    camera: bpy.types.Object
    blanket: cloth_mod.Blanket
    device: str  # the render device used, for the result's versions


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
        (spec.output_dir / body_mod.LIMBS_PC2_FILE).unlink(missing_ok=True)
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
    t_start = time.perf_counter()
    check_inputs(spec, inputs, output_frame_count(spec, inputs), inputs_source)
    # --- the scene (paper: Data loading, Positioning) --------------------------------
    t0, c0 = time.perf_counter(), time.process_time()
    if spec.stage is JobStage.RENDER:
        assert spec.cloth_track is not None  # the spec's validator makes sure
        track, digest = read_track(spec.cloth_track)
        # Placed as the simulation placed them (None: a version 1 track, planned anew).
        plan = build_scene_plan(
            spec, inputs, bed_axes=track.bed_axes, blanket_draw=track.blanket_draw
        )
        tally = JobTally(spec, plan, t_start)
        return render_from_track(spec, inputs, plan, tally, emit, stop, (track, digest), (t0, c0))
    plan = build_scene_plan(spec, inputs)
    tally = JobTally(spec, plan, t_start)
    built = build_scene(spec, plan)
    tally.device = built.device
    tally.timings["scene_s"] = time.perf_counter() - t0
    tally.timings["scene_cpu_s"] = time.process_time() - c0
    failed = settle_cloth(spec, plan, built, tally, emit, stop)
    if failed is None:
        failed = render_frames(spec, inputs, plan, built, tally, emit, stop)
    if spec.stage is JobStage.SIMULATE:
        return save_track(spec, inputs, plan, tally, failed)
    return failed


def render_from_track(
    spec: JobSpec,
    inputs: JobInputs,
    plan: ScenePlan,
    tally: JobTally,
    emit: Emit,
    stop: StopRequested,
    read: tuple[ClothTrack, str],
    started: tuple[float, float],
) -> JobResult:
    """Render the video a simulate job's cloth track (``read``: the track and its
    digest) describes: the same scene, with a blanket posed from the track at every
    frame (no cloth modifier, so no solver runs) and the track's stop reason, settle and
    per-frame checks as the result's. ``started``: when the scene's step began
    (``time.perf_counter()``, ``time.process_time()``)."""
    track, digest = read
    t0, c0 = started
    check_track(spec, plan, track)
    built = build_scene(spec, plan, track=track)
    tally.device = built.device
    tally.timings["scene_s"] = time.perf_counter() - t0
    tally.timings["scene_cpu_s"] = time.process_time() - c0
    tally.settle_used, tally.residual = track.settle_frames, track.settle_residual_m_s
    if track.settle_residual_m_s is not None:
        tally.at_rest = track.settle_residual_m_s < plan.cloth.rest_speed_m_s
    for k, src in enumerate(int(f) for f in track.frames):
        check_stop(stop, f"before frame {src}")
        t0, c0 = time.perf_counter(), time.process_time()
        built.scene.frame_set(plan.scene_frame(k, track.settle_frames))
        cloth_mod.set_blanket_vertices(built.blanket, track.vertices[k])
        R, t = inputs.cam_R[k], inputs.cam_t[k]
        scene_mod.set_camera_pose(built.camera, R, t)
        with recorded_phases(tally.timings):
            render_frame(spec, built.scene, built.blanket, plan.camera, R, t, src)
        tally.timings["render_s"] += time.perf_counter() - t0
        tally.timings["render_cpu_s"] += time.process_time() - c0
        check_stop(stop, f"while rendering frame {src}")
        tally.written.append(src)
        tally.distances.append(float(track.min_body_distance_m[k]))
        tally.coverages.append(round(float(track.coverage[k]), 4))
        n = len(tally.written)
        emit(
            {
                "stage": "frame",
                "frame": src,
                "done": n,
                "total": len(track.frames),
                "min_distance_m": round(tally.distances[-1], 5),
                "coverage": round(tally.coverages[-1], 3),
                "simulate_s": 0.0,
                "render_s": round(tally.timings["render_s"] / n, 3),
            }
        )
    failure = FailureClass(track.failure_class) if track.failure_class else None
    result = tally.result(StopReason(track.stop_reason), track.stop_frame, track.message, failure)
    return result.model_copy(update={"cloth_track_sha256": digest})


def build_scene(spec: JobSpec, plan: ScenePlan, track: ClothTrack | None = None) -> BuiltScene:
    """A fresh Blender scene with everything ``plan`` places, ready to simulate; with a
    ``track``, ready to render it: the bodies' motion starts after the track's settle
    frames and the blanket is a mesh the track poses, without a cloth modifier.

    The order is the one every render was made with: the collider settings are set
    when the blanket is added, for the body and the bed that exist by then.
    """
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
    camera = scene_mod.add_camera(scene, plan.camera)
    scene_mod.set_timeline(scene, plan.n_scene_frames)
    scene.use_gravity = True
    scene.gravity = tuple(float(x) for x in plan.gravity)
    scene_mod.add_world(scene, plan.world_strength)
    scene_mod.add_sun(scene, plan.sun_direction, plan.sun_strength)

    out, driver = spec.output_dir, spec.scene.body_driver
    hold = plan.settle_cap if track is None else track.settle_frames
    timeline = body_mod.body_timeline(plan.body_track, hold)
    # Limbs on top of the blanket: the body collides in two parts, the limbs' held up
    # while the blanket drapes (a render from a track simulates nothing).
    limbs = plan.limbs if track is None else None
    body_mod.add_body(cols[scene_mod.BODY], timeline, plan.faces, out, driver=driver, limbs=limbs)
    # The other subjects: held out (a nearer person hides the blanket), never colliders.
    for i, other in enumerate(plan.other_tracks):
        body_mod.add_other_body(
            cols[scene_mod.OTHERS],
            body_mod.body_timeline(other, hold),
            plan.faces,
            out,
            i,
            driver=driver,
        )
    body_mod.add_bed(cols[scene_mod.BED], plan.bed_matrix, plan.bed_size_m)
    if plan.floor_matrix is not None and plan.floor_size_m is not None:
        body_mod.add_bed(cols[scene_mod.BED], plan.floor_matrix, plan.floor_size_m, "Floor")
    if track is not None:
        blanket = cloth_mod.add_posed_blanket(
            cols[scene_mod.BLANKET], plan.blanket, plan.cloth, plan.color, plan.fabric
        )
        return BuiltScene(scene=scene, camera=camera, blanket=blanket, device=device)
    blanket = cloth_mod.add_blanket(
        cols[scene_mod.BLANKET],
        plan.blanket_matrix,
        plan.blanket,
        plan.cloth,
        plan.n_scene_frames,
        plan.color,
        plan.fabric,
    )
    return BuiltScene(scene=scene, camera=camera, blanket=blanket, device=device)


def check_blanket(
    st: SceneSettings,
    blanket: cloth_mod.Blanket,
    body_vertices: np.ndarray,
    cloth: np.ndarray,
) -> geometry.ClothCheck:
    """The per-frame checks of the simulated blanket with the scene's thresholds."""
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


def settle_cloth(
    spec: JobSpec,
    plan: ScenePlan,
    built: BuiltScene,
    tally: JobTally,
    emit: Emit,
    stop: StopRequested,
) -> JobResult | None:
    """Let the blanket settle on the body held in its start pose (paper: 24 frames
    before the video starts; then until at rest, at most ``plan.settle_cap``).

    Records the frames used and the residual speed in ``tally``, and retimes the bodies
    so their motion starts right after them. Returns the result of a blow-up while
    settling, else None.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    scene, blanket = built.scene, built.blanket
    rest_speed = plan.cloth.rest_speed_m_s
    scene.frame_set(1)
    previous = cloth_mod.cloth_world_vertices(blanket)
    for i in range(1, plan.settle_cap + 1):
        check_stop(stop, f"while settling (step {i})")
        scene.frame_set(1 + i)
        tally.settle_used = i
        current = cloth_mod.cloth_world_vertices(blanket)
        verdict = check_blanket(spec.scene, blanket, plan.first_body, current)
        if verdict.verdict == "unstable":
            tally.timings["settle_s"] = time.perf_counter() - t0
            tally.timings["settle_cpu_s"] = time.process_time() - c0
            return tally.result(
                StopReason.SIMULATION_UNSTABLE,
                plan.frames[0],
                f"while settling (step {i}, at least {plan.settle_min}): {verdict.message}",
                FailureClass.SIMULATION,
            )
        residual = geometry.max_vertex_speed(previous, current, scene.render.fps)
        tally.residual = residual
        previous = current
        emit(
            {
                "stage": "settle",
                "done": i,
                "total": plan.settle_min if i <= plan.settle_min else i,
                "speed_m_s": round(residual, 4),
            }
        )
        if i >= plan.settle_min and residual < rest_speed:
            break
    tally.at_rest = tally.residual is not None and tally.residual < rest_speed
    if tally.settle_used < plan.settle_cap:
        retime_bodies(spec.output_dir, plan, tally.settle_used)
    tally.timings["settle_s"] = time.perf_counter() - t0
    tally.timings["settle_cpu_s"] = time.process_time() - c0
    return None


def retime_bodies(work_dir: Path, plan: ScenePlan, settle_frames: int) -> None:
    """Start every body's motion right after ``settle_frames`` instead of the cap the
    scene was built for (their point caches are rewritten in place)."""
    body_mod.retime_body(work_dir, plan.body_track, settle_frames)
    if plan.limbs is not None:
        timeline = plan.limbs.timeline(body_mod.body_timeline(plan.body_track, settle_frames))
        body_mod.write_pc2(work_dir / body_mod.LIMBS_PC2_FILE, timeline)
    for i, track in enumerate(plan.other_tracks):
        pc2 = body_mod.other_pc2_file(i)
        body_mod.retime_body(work_dir, track, settle_frames, pc2_name=pc2)


def render_frames(
    spec: JobSpec,
    inputs: JobInputs,
    plan: ScenePlan,
    built: BuiltScene,
    tally: JobTally,
    emit: Emit,
    stop: StopRequested,
) -> JobResult:
    """The video: simulate, check and render one output frame at a time until a stop
    reason (an invalid camera pose, a blow-up, a fall-off, too little coverage, the
    frame limit or the end of the track)."""
    st = spec.scene
    timings = tally.timings
    low_run: list[int] = []  # source frames of the current stretch of low coverage
    for k, src in enumerate(plan.frames):
        check_stop(stop, f"before frame {src}")
        if not bool(inputs.valid[k]):
            return tally.result(
                StopReason.INVALID_CAMERA_POSE,
                src,
                f"campose_valid is false for subject {spec.subject} at frame {src}",
            )
        cloth, verdict = simulate_frame(spec, inputs, plan, built, tally, k)
        if verdict.verdict != "ok":
            return _cloth_stop(tally, verdict, src)
        cov = frame_coverage(inputs, plan, built.blanket, cloth, k)
        low_run = [*low_run, src] if cov < st.min_coverage else []
        if len(low_run) >= st.coverage_frames:
            return _low_coverage(spec, tally, low_run, len(low_run) - 1)
        tally.distances.append(verdict.min_distance_m)
        tally.coverages.append(round(cov, 4))

        if spec.stage is JobStage.SIMULATE:  # the render stage renders it from the track
            tally.cloth.append(cloth.astype(np.float32))
        else:
            t0, c0 = time.perf_counter(), time.process_time()
            R, t = inputs.cam_R[k], inputs.cam_t[k]
            scene_mod.set_camera_pose(built.camera, R, t)
            with recorded_phases(timings):
                render_frame(spec, built.scene, built.blanket, plan.camera, R, t, src)
            timings["render_s"] += time.perf_counter() - t0
            timings["render_cpu_s"] += time.process_time() - c0
            check_stop(stop, f"while rendering frame {src}")  # Cycles may have been cut short
        tally.written.append(src)
        emit(_frame_event(plan, tally, src, verdict, cov))

    if low_run:  # the video ends on too little coverage: those frames are no examples
        return _low_coverage(spec, tally, low_run, len(low_run))
    if plan.limit_frame is not None:
        return tally.result(
            StopReason.FRAME_LIMIT,
            plan.limit_frame,
            f"frame limit of {spec.frame_limit} output frames reached",
        )
    return tally.result(StopReason.END_OF_SEQUENCE, None, "reached the end of the sequence")


def simulate_frame(
    spec: JobSpec,
    inputs: JobInputs,
    plan: ScenePlan,
    built: BuiltScene,
    tally: JobTally,
    k: int,
) -> tuple[np.ndarray, geometry.ClothCheck]:
    """Step the simulation to output frame ``k``: the cloth's world vertices and the
    checks against that frame's body (timed as simulation)."""
    t0, c0 = time.perf_counter(), time.process_time()
    built.scene.frame_set(plan.scene_frame(k, tally.settle_used))
    cloth = cloth_mod.cloth_world_vertices(built.blanket)
    verdict = check_blanket(spec.scene, built.blanket, inputs.vertices[k], cloth)
    tally.timings["simulate_s"] += time.perf_counter() - t0
    tally.timings["simulate_cpu_s"] += time.process_time() - c0
    return cloth, verdict


def _cloth_stop(tally: JobTally, verdict: geometry.ClothCheck, src: int) -> JobResult:
    """The result of a frame whose cloth check failed (a blow-up or a fall-off)."""
    if verdict.verdict == "unstable":
        return tally.result(
            StopReason.SIMULATION_UNSTABLE,
            src,
            f"at frame {src}: {verdict.message}",
            FailureClass.SIMULATION,
        )
    return tally.result(StopReason.BLANKET_FELL_OFF, src, f"at frame {src}: {verdict.message}")


def frame_coverage(
    inputs: JobInputs, plan: ScenePlan, blanket: cloth_mod.Blanket, cloth: np.ndarray, k: int
) -> float:
    """Share of output frame ``k``'s torso and leg joints the blanket hides from its camera."""
    eye = geometry.camera_center(inputs.cam_R[k], inputs.cam_t[k])
    return geometry.joint_coverage(
        inputs.joints[k],
        cloth,
        blanket.triangles,
        eye,
        body=(inputs.vertices[k], plan.faces),
    )


def _frame_event(
    plan: ScenePlan, tally: JobTally, src: int, verdict: geometry.ClothCheck, cov: float
) -> dict[str, Any]:
    """The progress line of a frame just written (running per-frame averages)."""
    n = len(tally.written)
    return {
        "stage": "frame",
        "frame": src,
        "done": n,
        "total": plan.n_out,
        "min_distance_m": round(verdict.min_distance_m, 5),
        "coverage": round(cov, 3),
        "simulate_s": round(tally.timings["simulate_s"] / n, 3),
        "render_s": round(tally.timings["render_s"] / n, 3),
    }


def _low_coverage(
    spec: JobSpec, tally: JobTally, low_run: list[int], n_written_low: int
) -> JobResult:
    """Stop with the stretch of too little coverage left out of the video: the last
    ``n_written_low`` written frames of ``low_run`` are dropped with their renders."""
    keep = len(tally.written) - n_written_low
    for dropped in tally.written[keep:]:
        drop_renders(spec, dropped)
    del tally.written[keep:], tally.distances[keep:], tally.coverages[keep:], tally.cloth[keep:]
    st = spec.scene
    return tally.result(
        StopReason.LOW_COVERAGE,
        low_run[0],
        f"at frame {low_run[0]}: the blanket hid less than {st.min_coverage:.0%} of the"
        f" torso and leg joints for {len(low_run)} frames in a row",
    )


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
        uv, depth = geometry.world_to_pixels(cloth, cam.K, R, t)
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
