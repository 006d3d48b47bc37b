"""The Blender job end to end with real bpy cloth and Cycles, on the generated sample.

Each job runs as ``python -m blender_jobs`` through :func:`farm.worker.execute.execute_job`
exactly as a worker runs it, with small settings (16 x 16 cloth, a few settle and
output frames, few samples). Jobs are module-scoped and shared between tests. The
expected silhouettes are computed independently of the job: the world-space body
straight from the sequence file's poses, betas and translations through smplx, and the
sequence's K and *original* camera poses.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from farm_testing import job_pids, verify_checksums

from farm.contract import (
    NO_HOLDOUT_PATTERN,
    RENDER_PATTERN,
    RESULT_FILE,
    SILHOUETTE_PATTERN,
    BlanketPlacement,
    ClothSettings,
    DeviceSettings,
    Diagnostics,
    FailureClass,
    JobResult,
    JobSpec,
    RenderDevice,
    RenderProfile,
    SceneSettings,
    StopReason,
)
from farm.dataset.body import BodyModel
from farm.dataset.safe_pickle import load_restricted_pickle
from farm.scene import geometry
from farm.scene.job_inputs import INPUTS_FILE, prepare_job_inputs
from farm.storage.layout import promote, read_manifest, staging_dir, video_dir
from farm.storage.paths import spec_relative_to_roots
from farm.storage.run_roots import read_run_roots
from farm.worker.blender_call import BlenderCall
from farm.worker.execute import execute_job

pytestmark = pytest.mark.blender

PAIR = "courtyard_pair_00"  # two subjects, moving and panning camera
TEST_PROFILE = RenderProfile.named("fast").model_copy(update={"max_samples": 16})
TEST_CLOTH = ClothSettings(grid=16, settle_frames=6, settle_max_frames=6)


@dataclass(frozen=True)
class Run:
    spec: JobSpec
    result: JobResult
    video: Path | None  # promoted video folder
    events: list[dict]


def make_spec(
    sample, out: Path, *, subject: int = 0, start: int = 0, frames: int = 4, **kw
) -> JobSpec:
    seq = sample.sequence(PAIR)
    fields = {
        "dataset_root": sample.dataset_root,
        "smpl_dir": sample.smpl_dir,
        "split": seq.split,
        "sequence": PAIR,
        "subject": subject,
        "start_frame": start,
        "frame_limit": frames,
        "seed": 1234 + subject,
        "profile": TEST_PROFILE,
        "scene": SceneSettings(cloth=TEST_CLOTH),
        "diagnostics": Diagnostics(body_silhouette=True),
        "output_dir": out / "work",
    }
    fields.update(kw)
    return JobSpec(**fields)


def run_job(spec: JobSpec, out: Path, **kw) -> Run:
    events: list[dict] = []
    staging = staging_dir(out, spec.video_name, "t")
    call = BlenderCall(on_progress=events.append, log_path=out / "job.log", **kw)
    result = execute_job(spec, staging, call)
    final = None
    if result.ok:
        final = video_dir(out / "videos", spec.split, spec.sequence, spec.video_name)
        assert promote(staging, final)
    return Run(spec, result, final, events)


def _read_alpha(path: Path) -> np.ndarray:
    im = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert im is not None and im.shape[2] == 4, path
    return im[..., 3].astype(np.float32) / 255.0


class WorldBodies:
    """The subject's body in 3DPW world coordinates, from the sequence file itself."""

    def __init__(self, sample, subject: int):
        seq = sample.sequence(PAIR)
        raw = load_restricted_pickle(seq.path)
        model = BodyModel.from_dir(sample.smpl_dir, raw["genders"][subject])
        body = model.forward(raw["poses"][subject], raw["betas"][subject], raw["trans"][subject])
        self.vertices = body.vertices.astype(np.float64)
        self.faces = model.faces
        self.cam_poses = np.asarray(raw["cam_poses"], dtype=np.float64)
        self.K = np.asarray(raw["cam_intrinsics"], dtype=np.float64)
        self.width, self.height = sample.width, sample.height

    def coverage(self, frame: int, scale: float = 1.0, ss: int = 8) -> np.ndarray:
        """Pixel coverage (0..1) of the body projected with K and the original pose.

        Triangles are filled one by one (cv2.fillPoly of one polygon each: a single
        call with many overlapping triangles would cancel out overlaps) at ``ss``-fold
        supersampling with sub-pixel precision, then area-averaged to pixels.
        """
        w, h = geometry.render_resolution(self.width, self.height, scale)
        K = geometry.scale_intrinsics(self.K, w / self.width, h / self.height)
        R, t = self.cam_poses[frame, :3, :3], self.cam_poses[frame, :3, 3]
        uv, depth = geometry.world_to_pixels(self.vertices[frame], K, R, t)
        assert np.all(depth > 0)
        big = np.zeros((h * ss, w * ss), np.uint8)
        pts = np.round(((uv + 0.5) * ss - 0.5) * 16).astype(np.int32)  # 4 fractional bits
        for tri in pts[self.faces]:
            cv2.fillPoly(big, [tri], 255, lineType=cv2.LINE_8, shift=4)
        return cv2.resize(big.astype(np.float32) / 255.0, (w, h), interpolation=cv2.INTER_AREA)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max(1, (a | b).sum()))


# --- shared jobs ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def main_run(sample_root, tmp_path_factory) -> Run:
    """Subject 0 of the two-subject sequence, 4 output frames, with silhouettes."""
    out = tmp_path_factory.mktemp("main")
    return run_job(make_spec(sample_root, out), out)


@pytest.fixture(scope="module")
def main_run_again(sample_root, main_run, tmp_path_factory) -> Run:
    out = tmp_path_factory.mktemp("again")
    return run_job(main_run.spec.model_copy(update={"output_dir": out / "work"}), out)


@pytest.fixture(scope="module")
def subject1_run(sample_root, tmp_path_factory) -> Run:
    out = tmp_path_factory.mktemp("subject1")
    return run_job(make_spec(sample_root, out, subject=1, start=9, frames=3), out)


@pytest.fixture(scope="module")
def world0(sample_root) -> WorldBodies:
    return WorldBodies(sample_root, 0)


@pytest.fixture(scope="module")
def world1(sample_root) -> WorldBodies:
    return WorldBodies(sample_root, 1)


# --- a normal job ----------------------------------------------------------------


def test_normal_job_completes_and_is_promoted(main_run: Run) -> None:
    r = main_run.result
    assert r.ok, r.message
    assert r.stop_reason is StopReason.FRAME_LIMIT and r.stop_frame == 4
    assert r.frames_written == [0, 1, 2, 3]
    assert len(r.min_body_distance_m) == 4
    assert all(0 <= d < main_run.spec.scene.falloff_threshold_m for d in r.min_body_distance_m)
    assert r.timings.settle_s > 0 and r.timings.render_s > 0 and r.timings.composite_s > 0
    # The render's CPU split by Cycles' phases, from its own status lines: every phase
    # a render goes through seen, and together inside the render's CPU (which also
    # holds the camera's pose, set before the render call).
    t = r.timings
    phases = [t.render_sync_cpu_s, t.render_bvh_cpu_s, t.render_path_trace_cpu_s,
              t.render_write_cpu_s]  # fmt: skip
    assert all(p > 0 for p in phases), t
    in_phases = sum(phases) + t.render_denoise_cpu_s
    assert 0.8 * t.render_cpu_s <= in_phases <= t.render_cpu_s + 1e-6, t
    assert r.versions["blender"].startswith("5.") and r.versions["render_device"] == "CPU"
    frames = [e for e in main_run.events if e.get("stage") == "frame"]
    assert [e["frame"] for e in frames] == [0, 1, 2, 3]
    assert [e["done"] for e in main_run.events if e.get("stage") == "settle"] == list(range(1, 7))

    video = main_run.video
    assert video is not None and video.parent.name == PAIR and video.parent.parent.name == "test"
    names = sorted(p.name for p in video.glob("image_*.jpg"))
    assert names == [f"image_{f:05d}.jpg" for f in range(4)]
    assert sorted(p.name for p in (video / "masks").iterdir()) == [
        f"image_{f:05d}.png" for f in range(4)
    ]
    assert (video / "preview.jpg").is_file()
    m = read_manifest(video)
    assert m.result.frames_written == r.frames_written
    assert m.spec == spec_relative_to_roots(main_run.spec)
    assert m.settings["scene"]["cloth"]["grid"] == 16
    assert verify_checksums(video) == []
    for f in range(4):
        src = cv2.imread(str(sample_root_image(main_run.spec, f)))
        assert cv2.imread(str(video / f"image_{f:05d}.jpg")).shape == src.shape


def sample_root_image(spec: JobSpec, frame: int) -> Path:
    return spec.dataset_root / "imageFiles" / spec.sequence / f"image_{frame:05d}.jpg"


@pytest.mark.parametrize("which", ["subject0", "subject1"])
def test_body_silhouette_matches_the_original_camera(which, request) -> None:
    """Blender's camera (from K, image size, re-positioned pose) sees the body exactly
    where the sequence's original camera saw it, frame by frame as the camera moves."""
    run: Run = request.getfixturevalue("main_run" if which == "subject0" else "subject1_run")
    world: WorldBodies = request.getfixturevalue("world0" if which == "subject0" else "world1")
    assert run.result.ok, run.result.message
    ious = []
    for f in run.result.frames_written:
        rendered = _read_alpha(run.spec.output_dir / SILHOUETTE_PATTERN.format(frame=f)) > 0.5
        expected = world.coverage(f, run.spec.profile.resolution_scale) > 0.5
        assert expected.sum() > 500  # the body is well inside the frame
        ious.append(iou(rendered, expected))
    assert min(ious) >= 0.97, ious
    # the camera really moves (and pans) between these frames
    fw = run.result.frames_written
    first, last = world.cam_poses[fw[0]], world.cam_poses[fw[-1]]
    moved = geometry.camera_center(last[:3, :3], last[:3, 3]) - geometry.camera_center(
        first[:3, :3], first[:3, 3]
    )
    turned = np.degrees(
        np.arccos(np.clip((np.trace(last[:3, :3] @ first[:3, :3].T) - 1) / 2, -1, 1))
    )
    assert np.linalg.norm(moved) > 0.01 and turned > 0.1


def test_blanket_lands_on_the_body(main_run: Run, world0: WorldBodies) -> None:
    for f in main_run.result.frames_written:
        alpha = _read_alpha(main_run.spec.output_dir / RENDER_PATTERN.format(frame=f))
        body = world0.coverage(f) > 0.5
        blanket = alpha > 0.5
        covered = (blanket & body).sum() / body.sum()
        assert covered > 0.1, f"frame {f}: blanket covers {covered:.1%} of the body"
        mask = cv2.imread(
            str(main_run.video / "masks" / f"image_{f:05d}.png"), cv2.IMREAD_UNCHANGED
        )
        assert np.array_equal(mask > 127, alpha > 0.5) or np.mean((mask > 127) != blanket) < 1e-3


def test_same_spec_and_seed_give_the_same_video(main_run: Run, main_run_again: Run) -> None:
    a, b = main_run.result, main_run_again.result
    assert b.ok, b.message
    assert a.blanket_color == b.blanket_color
    assert a.frames_written == b.frames_written
    np.testing.assert_allclose(a.min_body_distance_m, b.min_body_distance_m, atol=1e-6)
    for f in a.frames_written:
        ra = cv2.imread(str(main_run.spec.output_dir / RENDER_PATTERN.format(frame=f)), -1)
        rb = cv2.imread(str(main_run_again.spec.output_dir / RENDER_PATTERN.format(frame=f)), -1)
        assert np.abs(ra.astype(int) - rb.astype(int)).max() <= 2
        ja = cv2.imread(str(main_run.video / f"image_{f:05d}.jpg")).astype(int)
        jb = cv2.imread(str(main_run_again.video / f"image_{f:05d}.jpg")).astype(int)
        assert np.abs(ja - jb).mean() < 0.5
    # the colour is the seed's uniform RGB draw
    expected = tuple(float(c) for c in np.random.default_rng(main_run.spec.seed).uniform(0, 1, 3))
    assert a.blanket_color == pytest.approx(expected)


# --- stop reasons -----------------------------------------------------------------


def test_fall_off_stops_at_the_right_frame(sample_root, tmp_path_factory) -> None:
    """The body jumps 2 m sideways at output frame 2: the blanket is left behind.

    With the blanket over the legs (``center_up=-0.3``) and Blender's friction (5):
    with the defaults (centred on the torso, friction 80) the blanket hangs round the
    thick torso and the jumping body (a 66 m/s collider) sweeps it along, and this test
    is about the fall-off check, not about how a teleported collider drags cloth.
    """
    out = tmp_path_factory.mktemp("falloff")
    scene = SceneSettings(
        cloth=TEST_CLOTH.model_copy(update={"body_friction": 5.0}),
        blanket=BlanketPlacement(center_up=-0.3),
    )
    spec = make_spec(sample_root, out, start=2, frames=5, scene=scene, diagnostics=Diagnostics())
    inputs = prepare_job_inputs(spec)
    jump = 2
    right = inputs.cam_R[jump][0]  # the camera's x axis in world coordinates
    v = inputs.vertices.copy()
    v[jump:] += (2.0 * right).astype(np.float32)
    spec.output_dir.mkdir(parents=True)
    replace(inputs, vertices=v).save(spec.output_dir / INPUTS_FILE)
    run = run_job(spec, out)
    r = run.result
    assert r.stop_reason is StopReason.BLANKET_FELL_OFF, r.message
    assert r.stop_frame == 2 + jump
    assert r.frames_written == [2, 3]
    assert not (spec.output_dir / RENDER_PATTERN.format(frame=2 + jump)).exists()
    saved = JobResult.model_validate_json((spec.output_dir / RESULT_FILE).read_text())
    assert saved.stop_reason is StopReason.BLANKET_FELL_OFF and saved.stop_frame == 4
    assert sorted(p.name for p in run.video.glob("image_*.jpg")) == [
        "image_00002.jpg",
        "image_00003.jpg",
    ]


def test_invalid_camera_pose_ends_the_video(sample_root, tmp_path_factory) -> None:
    seq = sample_root.sequence(PAIR)
    first_invalid = seq.invalid_frames[0][0]
    out = tmp_path_factory.mktemp("invalid")
    spec = make_spec(
        sample_root,
        out,
        start=first_invalid - 2,
        frames=None,
        scene=SceneSettings(cloth=ClothSettings(grid=8, settle_frames=2, settle_max_frames=2)),
        diagnostics=Diagnostics(),
    )
    r = run_job(spec, out).result
    assert r.stop_reason is StopReason.INVALID_CAMERA_POSE, r.message
    assert r.stop_frame == first_invalid
    assert r.frames_written == [first_invalid - 2, first_invalid - 1]


# --- holdouts --------------------------------------------------------------------


def test_body_holds_out_the_blanket_behind_it(sample_root, tmp_path_factory, world0) -> None:
    """Blanket started behind the body: inside the body's silhouette the output frame is
    the source frame, although the blanket is there (seen without the holdout)."""
    out = tmp_path_factory.mktemp("holdout")
    base = make_spec(sample_root, out, frames=2)
    inputs = prepare_job_inputs(base)
    axes = geometry.bed_axes(
        inputs.vertices[0],
        inputs.cam_R[0],
        inputs.cam_t[0],
        reading=base.scene.bed_axes,  # the job's own axes
        joints=inputs.joints[0],
    )
    nearest = axes.coords(inputs.vertices[0])[:, 2].min()  # < 0: in front of the far vertex
    blanket = BlanketPlacement(start_distance_m=float(nearest - 0.03), center_up=0.0)
    spec = base.model_copy(
        update={
            "scene": SceneSettings(
                blanket=blanket,
                bed_distance_m=0.4,
                falloff_threshold_m=2.0,
                min_coverage=0.0,  # a blanket behind the body covers nothing, by design
                cloth=ClothSettings(grid=16, settle_frames=2, settle_max_frames=2),
            ),
            "diagnostics": Diagnostics(body_silhouette=True, blanket_without_holdout=True),
        }
    )
    spec.output_dir.mkdir(parents=True)
    inputs.save(spec.output_dir / INPUTS_FILE)
    run = run_job(spec, out)
    assert run.result.ok, run.result.message
    assert run.result.frames_written == [0, 1]
    kernel = np.ones((5, 5), np.uint8)
    for f in run.result.frames_written:
        body = (world0.coverage(f) > 0.99).astype(np.uint8)
        inside = cv2.erode(body, kernel).astype(bool)  # clear of edges and JPEG ringing
        behind = _read_alpha(spec.output_dir / NO_HOLDOUT_PATTERN.format(frame=f)) > 0.5
        hidden = inside & behind
        assert hidden.sum() > 200, "the blanket should be behind the body here"
        mask = cv2.imread(str(run.video / "masks" / f"image_{f:05d}.png"), cv2.IMREAD_UNCHANGED)
        assert mask[hidden].max() == 0
        src = cv2.imread(str(sample_root_image(spec, f))).astype(int)
        comp = cv2.imread(str(run.video / f"image_{f:05d}.jpg")).astype(int)
        # the only change is JPEG's own: compare with the source re-encoded alone
        ok, enc = cv2.imencode(".jpg", src.astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 95])
        baseline = np.abs(cv2.imdecode(enc, cv2.IMREAD_COLOR).astype(int) - src)[hidden].mean()
        diff = np.abs(comp - src)[hidden].mean()
        assert diff < baseline + 1.0, (diff, baseline)
        # around the body the blanket is visible and changes the frame
        visible = (mask > 200) & ~cv2.dilate(body, kernel).astype(bool)
        assert visible.sum() > 200
        assert np.abs(comp - src).max(axis=2)[visible].mean() > 10


# --- bad input -------------------------------------------------------------------


def _blender(job: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "blender_jobs", str(job)],
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_unparsable_spec_gives_a_result(tmp_path: Path) -> None:
    job = tmp_path / "job.json"
    job.write_text("{not json")
    proc = _blender(job)
    assert proc.returncode == 2
    r = JobResult.model_validate_json((tmp_path / RESULT_FILE).read_text())
    assert r.stop_reason is StopReason.ERROR and r.failure_class is FailureClass.BAD_INPUT
    assert str(job) in r.message and "JSON" in r.message
    assert "invalid job spec" in proc.stderr


def test_invalid_spec_field_is_named(sample_root, tmp_path: Path) -> None:
    spec = make_spec(sample_root, tmp_path)
    data = spec.model_dump(mode="json")
    data["subject"] = 12
    data["scene"]["cloth"]["grid"] = 1
    job = tmp_path / "job.json"
    job.write_text(json.dumps(data))
    proc = _blender(job)
    assert proc.returncode == 2
    r = JobResult.model_validate_json((tmp_path / RESULT_FILE).read_text())
    assert r.failure_class is FailureClass.BAD_INPUT
    assert "subject" in r.message and "scene.cloth.grid" in r.message


def _copy_dataset(sample, dst: Path) -> Path:
    """A private copy of the pair sequence (images hard-linked) that a test may damage."""
    seq = sample.sequence(PAIR)
    root = dst / "3DPW"
    (root / "sequenceFiles" / seq.split).mkdir(parents=True)
    (root / "sequenceFiles" / seq.split / f"{PAIR}.pkl").write_bytes(seq.path.read_bytes())
    img_src = sample.dataset_root / "imageFiles" / PAIR
    img_dst = root / "imageFiles" / PAIR
    img_dst.mkdir(parents=True)
    for p in img_src.iterdir():
        os.link(p, img_dst / p.name)
    return root


def test_truncated_sequence_file(sample_root, tmp_path: Path) -> None:
    root = _copy_dataset(sample_root, tmp_path)
    pkl = root / "sequenceFiles" / "test" / f"{PAIR}.pkl"
    pkl.write_bytes(pkl.read_bytes()[:500])
    spec = make_spec(sample_root, tmp_path, dataset_root=root)
    r = run_job(spec, tmp_path).result
    assert r.stop_reason is StopReason.ERROR and r.failure_class is FailureClass.BAD_INPUT
    assert str(pkl) in r.message


def test_sequence_without_camera_poses(sample_root, tmp_path: Path) -> None:
    import pickle

    root = _copy_dataset(sample_root, tmp_path)
    pkl = root / "sequenceFiles" / "test" / f"{PAIR}.pkl"
    data = load_restricted_pickle(pkl)
    del data["cam_poses"]
    pkl.write_bytes(pickle.dumps(data, protocol=2))
    spec = make_spec(sample_root, tmp_path, dataset_root=root)
    r = run_job(spec, tmp_path).result
    assert r.failure_class is FailureClass.BAD_INPUT
    assert str(pkl) in r.message and "cam_poses" in r.message


def test_missing_image(sample_root, tmp_path: Path) -> None:
    root = _copy_dataset(sample_root, tmp_path)
    gone = root / "imageFiles" / PAIR / "image_00002.jpg"
    gone.unlink()
    spec = make_spec(sample_root, tmp_path, dataset_root=root)
    r = run_job(spec, tmp_path).result
    assert r.stop_reason is StopReason.ERROR and r.failure_class is FailureClass.BAD_INPUT
    assert "image_00002.jpg" in r.message


def test_missing_gpu_is_a_clear_error(sample_root, main_run: Run, tmp_path: Path) -> None:
    spec = main_run.spec.model_copy(
        update={
            "output_dir": tmp_path / "work",
            "device": DeviceSettings(device=RenderDevice.CUDA, gpu_index=0),
        }
    )
    spec.output_dir.mkdir()
    (spec.output_dir / INPUTS_FILE).write_bytes(
        (main_run.spec.output_dir / INPUTS_FILE).read_bytes()
    )
    r = run_job(spec, tmp_path).result
    if r.ok:  # a machine with a CUDA GPU: it must have rendered on exactly GPU 0
        assert r.versions["render_device"].startswith("CUDA [0: ")
        assert ";" not in r.versions["render_device"]
        return
    assert r.failure_class is FailureClass.DEVICE
    assert "CUDA" in r.message
    assert not (spec.output_dir / RENDER_PATTERN.format(frame=0)).exists()


# --- the runner: timeout and cancel kill the whole process group ------------------------


def test_timeout_kills_the_job(sample_root, main_run: Run, tmp_path: Path) -> None:
    spec = main_run.spec.model_copy(update={"output_dir": tmp_path / "work"})
    r = run_job(spec, tmp_path, timeout_s=1.5).result
    assert r.failure_class is FailureClass.TIMEOUT and r.stop_reason is StopReason.ERROR
    assert job_pids(spec.output_dir / "job.json") == []


def test_cancel_kills_the_job(sample_root, main_run: Run, tmp_path: Path) -> None:
    spec = main_run.spec.model_copy(update={"output_dir": tmp_path / "work"})
    spec.output_dir.mkdir()
    (spec.output_dir / INPUTS_FILE).write_bytes(
        (main_run.spec.output_dir / INPUTS_FILE).read_bytes()
    )
    cancel = threading.Event()
    events: list[dict] = []

    def on_progress(event: dict) -> None:
        events.append(event)
        if event.get("stage") == "settle":
            cancel.set()

    r = execute_job(spec, tmp_path / "staging", BlenderCall(on_progress=on_progress, cancel=cancel))
    assert r.failure_class is FailureClass.KILLED, r.message
    assert any(e.get("stage") == "settle" for e in events)
    assert not any(e.get("stage") == "frame" and e["done"] == 4 for e in events)
    assert job_pids(spec.output_dir / "job.json") == []
    assert not (tmp_path / "staging" / "meta.json").exists()


# --- the command line ----------------------------------------------------------------


@pytest.mark.smoke
def test_farm_job_command_promotes_a_video(sample_root, tmp_path: Path) -> None:
    """``farm job`` finds the split, renders at half size, composites at full size.

    It runs the paper's 24 settle frames; a 12 x 12 blanket keeps this quick (on this
    sample finer coarse grids snag more than 1 % of their edges on the legs)."""
    from typer.testing import CliRunner

    from farm.cli import app

    out = tmp_path / "out"
    args = [
        "job", str(sample_root.dataset_root), "--smpl", str(sample_root.smpl_dir),
        "--sequence", PAIR, "--subject", "0", "--start", "0", "--out", str(out),
        "--frames", "2", "--profile", "fast", "--grid", "12", "--scale", "0.5",
    ]  # fmt: skip
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "frame_limit" in res.output
    video = out / "test" / PAIR / f"{PAIR}_s0_f00000"
    assert sorted(p.name for p in video.glob("image_*.jpg")) == [
        "image_00000.jpg",
        "image_00001.jpg",
    ]
    assert cv2.imread(str(video / "image_00000.jpg")).shape == (
        sample_root.height,
        sample_root.width,
        3,
    )
    m = read_manifest(video)
    assert m.spec.profile.resolution_scale == 0.5 and m.spec.scene.cloth.grid == 12
    assert m.spec.scene.cloth.settle_frames == 24 and m.spec.profile.name == "fast"
    assert m.spec.split == "test"
    assert verify_checksums(video) == []
    # Its manifest names no folder of this machine: paths relative to the run's roots,
    # which the output root records once per run.
    text = (video / "meta.json").read_text()
    assert str(tmp_path) not in text and str(sample_root.dataset_root) not in text
    assert not [s for s in _strings(json.loads(text)) if s.startswith("/")]
    assert m.spec.dataset_root == Path(".") and m.attempt
    roots = read_run_roots(out, m.spec.run)
    assert roots and Path(roots.dataset_root) == sample_root.dataset_root.resolve()
    assert not list((out / ".staging").iterdir())  # promoted, nothing half-written left
    # the same video again is refused rather than overwritten
    again = CliRunner().invoke(app, args)
    assert again.exit_code == 3 and "already exists" in again.output  # ExitCode.CONFLICT


def test_farm_job_command_reports_bad_input(sample_root, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from farm.cli import app

    root = _copy_dataset(sample_root, tmp_path)
    pkl = root / "sequenceFiles" / "test" / f"{PAIR}.pkl"
    pkl.write_bytes(b"\x80\x02}q\x00(U\x08sequence")  # a pickle cut short
    out = tmp_path / "out"
    args = [
        "job", str(root), "--smpl", str(sample_root.smpl_dir), "--sequence", PAIR,
        "--out", str(out), "--frames", "1",
    ]  # fmt: skip
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 2, res.output
    assert f"{PAIR}.pkl" in res.output  # refused before Blender starts
    assert not (out / "test").exists()
    unknown = CliRunner().invoke(app, [*args[:5], "nope_00", *args[6:]])
    assert unknown.exit_code == 2 and "nope_00.pkl" in unknown.output


def _strings(value: object) -> list[str]:
    """Every string in a JSON document."""
    if isinstance(value, str):
        return [value]
    if isinstance(value, dict):
        return [s for v in value.values() for s in _strings(v)]
    if isinstance(value, list):
        return [s for v in value for s in _strings(v)]
    return []
