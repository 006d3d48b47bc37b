"""The job's scene plan without Blender: placement, frame numbering, determinism."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from farm.contract import (
    BlanketPlacement,
    ClothSettings,
    FailureClass,
    JobResult,
    JobSpec,
    SceneSettings,
    StopReason,
)
from farm.errors import DataError
from farm.scene import geometry
from farm.scene.job_inputs import JobInputs, output_frame_count
from farm.scene.scene_plan import ScenePlan, build_scene_plan, check_inputs

N_FRAMES = 12
START = 30


def _inputs(tmp_path: Path, *, n_others: int = 1, n_frames: int = N_FRAMES) -> JobInputs:
    """A standing ellipsoid 'body' that steps 5 cm further from the camera each frame,
    seen by a camera 3 m in front of it (OpenCV axes: looking down world -z, y up)."""
    rng = np.random.default_rng(7)
    p = rng.normal(size=(400, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    body = p * [0.25, 0.85, 0.15]
    step = np.array([0.0, 0.0, -0.05])  # away from the camera at z = +3
    vertices = np.stack([body + k * step for k in range(n_frames)]).astype(np.float32)
    j = np.zeros((24, 3))
    j[:, 1] = np.linspace(-0.9, 0.7, 24)
    j[7], j[8], j[15] = [-0.1, -0.85, 0.0], [0.1, -0.85, 0.0], [0.0, 0.75, 0.0]
    joints = np.stack([j + k * step for k in range(n_frames)]).astype(np.float32)
    R = np.diag([1.0, -1.0, -1.0])
    t = -R @ np.array([0.0, 0.0, 3.0])
    images = []
    for k in range(n_frames):
        path = tmp_path / f"image_{START + k:05d}.jpg"
        path.write_bytes(b"")
        images.append(str(path))
    others = np.stack([vertices + [1.0 + i, 0.0, 0.5] for i in range(n_others)])
    return JobInputs(
        frames=np.arange(START, START + n_frames, dtype=np.int64),
        valid=np.ones(n_frames, bool),
        vertices=vertices,
        joints=joints,
        faces=np.array([[0, 1, 2], [1, 2, 3]], np.int32),
        cam_R=np.repeat(R[None], n_frames, axis=0),
        cam_t=np.repeat(t[None], n_frames, axis=0),
        K=np.array([[300.0, 0.0, 89.5], [0.0, 300.0, 159.5], [0.0, 0.0, 1.0]]),
        width=180,
        height=320,
        image_paths=tuple(images),
        gender="neutral",
        others=others.reshape(n_others, n_frames, len(body), 3).astype(np.float32),
    )


def _spec(tmp_path: Path, *, seed: int = 11, **kw) -> JobSpec:
    return JobSpec(
        dataset_root=tmp_path,
        smpl_dir=tmp_path,
        split="test",
        sequence="synthetic",
        subject=0,
        start_frame=START,
        seed=seed,
        output_dir=tmp_path / "out",
        **kw,
    )


def _away(plan: ScenePlan, points: np.ndarray) -> np.ndarray:
    return np.asarray(points, dtype=np.float64).reshape(-1, 3) @ plan.axes.away


def test_blanket_starts_the_configured_drop_above_the_bed(tmp_path: Path) -> None:
    st = SceneSettings(
        blanket=BlanketPlacement(start_distance_m=0.07), bed_distance_m=0.04, bed_clearance="track"
    )
    inputs = _inputs(tmp_path)
    plan = build_scene_plan(_spec(tmp_path, scene=st), inputs)
    # Both planes face the camera: local +Z is -away.
    np.testing.assert_allclose(plan.blanket_matrix[:3, 2], -plan.axes.away, atol=1e-12)
    np.testing.assert_allclose(plan.bed_matrix[:3, 2], -plan.axes.away, atol=1e-12)
    blanket = _away(plan, plan.blanket_matrix[:3, 3])[0]
    # 7 cm in front of the start pose's nearest point along the bed normal ...
    assert blanket == pytest.approx(_away(plan, inputs.vertices[0]).min() - 0.07)
    # ... and the bed's top face 4 cm behind the deepest point of the whole track, which
    # the body reaches in its last frame (it walks away from the camera).
    bed_top = _away(plan, plan.bed_matrix[:3, 3])[0] - st.bed_size_m[2] / 2.0
    deepest = _away(plan, inputs.vertices).max()
    assert deepest == pytest.approx(_away(plan, inputs.vertices[-1]).max())
    assert bed_top == pytest.approx(deepest + 0.04)
    body_depth = np.ptp(_away(plan, inputs.vertices[0]))
    walk = deepest - _away(plan, inputs.vertices[0]).max()
    assert walk > 0.5  # the track clearance matters here
    assert bed_top - blanket == pytest.approx(0.07 + body_depth + walk + 0.04)
    # Gravity drops the blanket onto the bed: along away, at the configured strength.
    np.testing.assert_allclose(plan.gravity, plan.axes.away * st.cloth.gravity_m_s2)


def test_first_frame_clearance_ignores_the_later_track(tmp_path: Path) -> None:
    st = SceneSettings(bed_distance_m=0.04, bed_clearance="first_frame")
    inputs = _inputs(tmp_path)
    plan = build_scene_plan(_spec(tmp_path, scene=st), inputs)
    bed_top = _away(plan, plan.bed_matrix[:3, 3])[0] - st.bed_size_m[2] / 2.0
    assert bed_top == pytest.approx(_away(plan, inputs.vertices[0]).max() + 0.04)


@pytest.mark.parametrize(
    ("driver", "settle", "settle_max", "cap"),
    [("mesh_cache", 24, 72, 72), ("mesh_cache", 30, 10, 30), ("shape_keys", 24, 72, 24)],
)
def test_frame_range_honours_the_settle_frames(
    tmp_path: Path, driver: str, settle: int, settle_max: int, cap: int
) -> None:
    cloth = ClothSettings(settle_frames=settle, settle_max_frames=settle_max)
    spec = _spec(tmp_path, scene=SceneSettings(cloth=cloth, body_driver=driver))
    plan = build_scene_plan(spec, _inputs(tmp_path))
    assert plan.settle_min == settle
    assert plan.settle_cap == cap
    assert plan.frames == tuple(range(START, START + N_FRAMES))
    assert plan.limit_frame is None
    assert plan.n_scene_frames == cap + N_FRAMES
    # scene frame 1 is the start state, then the settle frames, then the video
    assert plan.scene_frame(0, settle) == settle + 1
    assert plan.scene_frame(N_FRAMES - 1, cap) == plan.n_scene_frames
    assert len(plan.body_track) == N_FRAMES


def test_frame_limit_cuts_the_track(tmp_path: Path) -> None:
    inputs = _inputs(tmp_path)
    spec = _spec(tmp_path, frame_limit=5)
    plan = build_scene_plan(spec, inputs)
    assert output_frame_count(spec, inputs) == 5
    assert plan.frames == tuple(range(START, START + 5))
    assert plan.limit_frame == START + 5
    assert plan.body_track.shape[0] == 5
    assert all(track.shape[0] == 5 for track in plan.other_tracks)
    assert plan.n_scene_frames == plan.settle_cap + 5
    # a limit beyond the track is the track
    assert build_scene_plan(_spec(tmp_path, frame_limit=99), inputs).limit_frame is None


def test_other_subjects_are_held_out_or_left_out(tmp_path: Path) -> None:
    inputs = _inputs(tmp_path, n_others=2)
    plan = build_scene_plan(_spec(tmp_path), inputs)
    assert len(plan.other_tracks) == 2
    np.testing.assert_array_equal(plan.other_tracks[1], inputs.others[1])
    none = _spec(tmp_path, scene=SceneSettings(other_subjects="none"))
    assert build_scene_plan(none, inputs).other_tracks == ()


def _fields_equal(a: object, b: object) -> bool:
    if dataclasses.is_dataclass(a):
        return type(a) is type(b) and all(
            _fields_equal(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a)
        )
    if isinstance(a, tuple) and a and isinstance(a[0], np.ndarray):
        return len(a) == len(b) and all(_fields_equal(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and np.array_equal(a, b)
    return a == b


def test_plan_is_deterministic_for_a_seed(tmp_path: Path) -> None:
    inputs = _inputs(tmp_path)
    a = build_scene_plan(_spec(tmp_path, seed=5), inputs)
    b = build_scene_plan(_spec(tmp_path, seed=5), inputs)
    assert _fields_equal(a, b)
    expected = tuple(float(c) for c in np.random.default_rng(5).uniform(0.0, 1.0, 3))
    assert a.color == expected
    # another seed draws another colour and places nothing differently
    c = build_scene_plan(_spec(tmp_path, seed=6), inputs)
    assert c.color != a.color
    assert _fields_equal(dataclasses.replace(c, color=a.color), a)


def test_camera_and_sun_come_from_the_settings(tmp_path: Path) -> None:
    inputs = _inputs(tmp_path)
    spec = _spec(tmp_path, scene=SceneSettings(sun_elevation_deg=30.0, sun_strength=2.5))
    plan = build_scene_plan(spec, inputs)
    assert (plan.camera.resolution_x, plan.camera.resolution_y) == (180, 320)
    np.testing.assert_allclose(plan.camera.K, inputs.K)
    assert plan.sun_strength == 2.5
    np.testing.assert_allclose(plan.sun_direction, geometry.sun_direction(plan.axes, 30.0))
    # 30 degrees above the bed plane, on the camera's side
    assert float(plan.sun_direction @ -plan.axes.away) == pytest.approx(0.5)


def test_check_inputs_names_what_is_wrong(tmp_path: Path) -> None:
    inputs = _inputs(tmp_path)
    spec = _spec(tmp_path)
    source = tmp_path / "inputs.npz"
    check_inputs(spec, inputs, N_FRAMES, source)
    bad = inputs.vertices.copy()
    bad[3, 0, 0] = np.nan
    nan = dataclasses.replace(inputs, vertices=bad)
    with pytest.raises(DataError, match="vertices"):
        check_inputs(spec, nan, N_FRAMES, source)
    check_inputs(spec, nan, 3, source)  # the NaN frame is past the output frames
    Path(inputs.image_paths[2]).unlink()
    with pytest.raises(DataError, match=f"frame {START + 2}"):
        check_inputs(spec, inputs, N_FRAMES, source)


@pytest.mark.parametrize("with_spec", [True, False])
def test_failure_result(tmp_path: Path, with_spec: bool) -> None:
    spec = _spec(tmp_path) if with_spec else None
    r = JobResult.failure(spec, FailureClass.DEVICE, "no GPU", 1.5)
    assert not r.ok
    assert r.stop_reason is StopReason.ERROR
    assert (r.failure_class, r.message, r.timings.total_s) == (FailureClass.DEVICE, "no GPU", 1.5)
    assert r.frames_written == []
    assert r.video == (spec.video_name if spec else "")
    assert r.spec_digest == (spec.digest() if spec else "")
    assert JobResult.model_validate_json(r.model_dump_json()) == r


def test_a_render_of_fewer_frames_places_the_scene_as_its_simulation_did(tmp_path: Path) -> None:
    """The body steps away from the camera each frame, so with ``bed_clearance = track``
    the bed goes behind the deepest frame *planned*. A simulation planned 12 frames and
    kept 4; its render (frame limit 4, as ``render_jobs`` makes it) would plan a nearer
    bed, one the simulated blanket lies behind, unless it takes the simulation's axes."""
    inputs = _inputs(tmp_path)
    st = SceneSettings(bed_clearance="track")
    sim = build_scene_plan(_spec(tmp_path, scene=st), inputs)
    render_spec = _spec(tmp_path, scene=st, frame_limit=4)
    alone = build_scene_plan(render_spec, inputs.head(4))
    assert alone.axes.depth_m < sim.axes.depth_m - 0.1  # the bug the axes fix
    plan = build_scene_plan(render_spec, inputs.head(4), bed_axes=sim.axes)
    for name in ("bed_matrix", "gravity", "blanket_matrix", "sun_direction"):
        assert np.array_equal(getattr(plan, name), getattr(sim, name)), name
    assert plan.frames == sim.frames[:4] and plan.body_track.shape[0] == 4


def test_inputs_head_keeps_the_first_frames_of_every_array(tmp_path: Path) -> None:
    inputs = _inputs(tmp_path, n_others=2)
    head = inputs.head(3)
    assert head.n_frames == 3 and list(head.frames) == [START, START + 1, START + 2]
    assert head.others.shape == (2, 3, inputs.vertices.shape[1], 3)
    assert head.image_paths == inputs.image_paths[:3] and np.array_equal(head.faces, inputs.faces)
    back = JobInputs.from_bytes(head.to_bytes())
    assert np.array_equal(back.vertices, head.vertices) and back.image_paths == head.image_paths
    assert np.array_equal(back.others_valid, head.others_valid)
