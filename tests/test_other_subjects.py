"""The sequence's other subjects, held out in a video.

One body per video collides with the cloth (the paper); the other subjects of a
two-person sequence are loaded as holdouts without collision, so a nearer person hides
the blanket of the subject behind them. Checked on the sample's two-subject sequence
against bodies computed independently of the job (smplx straight from the sequence
file's poses, betas and translations, the original camera poses): which subject is
farther and where the two overlap in the image is computed here, not assumed.

The Blender jobs are tiny (12 x 12 cloth, 2 settle frames, 4 frames, 8 samples) and run
with a 3 x 3 m blanket on the far subject, so the blanket reaches behind the nearer
person; the same job with ``other_subjects="none"`` shows the blanket there.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from farm.contract import (
    NO_HOLDOUT_PATTERN,
    SILHOUETTE_PATTERN,
    BlanketPlacement,
    ClothSettings,
    Diagnostics,
    JobResult,
    JobSpec,
    RenderProfile,
    SceneSettings,
)
from farm.dataset.body import BodyModel
from farm.dataset.safe_pickle import load_restricted_pickle
from farm.labels.labels_file import read_labels
from farm.scene import geometry
from farm.scene.job_inputs import prepare_job_inputs
from farm.storage.layout import promote, read_manifest, staging_dir, video_dir
from farm.worker.blender_call import BlenderCall
from farm.worker.execute import execute_job

PAIR = "courtyard_pair_00"
N_FRAMES = 4
PROFILE = RenderProfile.named("fast").model_copy(update={"max_samples": 8})
CLOTH = ClothSettings(grid=12, settle_frames=2, settle_max_frames=2)
#: Big enough to reach behind the nearer person from the far subject.
BIG_BLANKET = BlanketPlacement(width_m=3.0, length_m=3.0)
KERNEL = np.ones((5, 5), np.uint8)


class World:
    """Both subjects in 3DPW world coordinates, from the sequence file itself."""

    def __init__(self, sample):
        raw = load_restricted_pickle(sample.sequence(PAIR).path)
        self.n_subjects = len(raw["genders"])
        self.vertices, self.joints = [], []
        for s in range(self.n_subjects):
            model = BodyModel.from_dir(sample.smpl_dir, raw["genders"][s], dtype=torch.float64)
            body = model.forward(raw["poses"][s], raw["betas"][s], raw["trans"][s])
            self.vertices.append(body.vertices.astype(np.float64))
            self.joints.append(body.joints.astype(np.float64))
            self.faces = model.faces
        self.valid = [np.asarray(v, dtype=bool) for v in raw["campose_valid"]]
        self.cam_poses = np.asarray(raw["cam_poses"], dtype=np.float64)
        self.K = np.asarray(raw["cam_intrinsics"], dtype=np.float64)
        self.width, self.height = sample.width, sample.height
        self.n_frames = len(self.cam_poses)

    def _cam(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        return self.cam_poses[frame, :3, :3], self.cam_poses[frame, :3, 3]

    def project(self, points: np.ndarray, frame: int) -> tuple[np.ndarray, np.ndarray]:
        return geometry.world_to_pixels(points, self.K, *self._cam(frame))

    def depth(self, subject: int, frame: int) -> float:
        return float(np.median(self.project(self.vertices[subject][frame], frame)[1]))

    def coverage(self, subject: int, frame: int, ss: int = 4) -> np.ndarray:
        """Pixel coverage (0..1) of the subject's mesh: each triangle filled on its own
        at ``ss``-fold supersampling with sub-pixel precision, area-averaged to pixels."""
        uv, depth = self.project(self.vertices[subject][frame], frame)
        assert np.all(depth > 0)
        big = np.zeros((self.height * ss, self.width * ss), np.uint8)
        pts = np.round(((uv + 0.5) * ss - 0.5) * 16).astype(np.int32)
        for tri in pts[self.faces]:
            cv2.fillPoly(big, [tri], 255, lineType=cv2.LINE_8, shift=4)
        small = cv2.resize(big, (self.width, self.height), interpolation=cv2.INTER_AREA)
        return small.astype(np.float32) / 255.0

    def silhouette(self, subject: int, frame: int) -> np.ndarray:
        return self.coverage(subject, frame) > 0.5

    def core(self, subject: int, frame: int) -> np.ndarray:
        """Pixels well inside the silhouette: clear of its edges and of JPEG ringing."""
        full = (self.coverage(subject, frame) > 0.99).astype(np.uint8)
        return cv2.erode(full, KERNEL).astype(bool)

    def joint_pixels(self, subject: int, frame: int) -> np.ndarray:
        """(24, 2) nearest pixel (col, row) of the subject's SMPL joints."""
        uv, _ = self.project(self.joints[subject][frame], frame)
        return np.floor(uv + 0.5).astype(int)


def inside(mask: np.ndarray, px: np.ndarray) -> np.ndarray:
    h, w = mask.shape
    ok = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
    out = np.zeros(len(px), bool)
    out[ok] = mask[px[ok, 1], px[ok, 0]]
    return out


@dataclass(frozen=True)
class Layout:
    near: int
    far: int
    start: int  # the window of N_FRAMES where the far subject's joints are most hidden


@pytest.fixture(scope="module")
def world(sample_root) -> World:
    return World(sample_root)


@pytest.fixture(scope="module")
def layout(world: World) -> Layout:
    """Which subject is nearer the camera where the two overlap in the image, and the
    4-frame window in which most of the far subject's joints lie behind the near one."""
    assert world.n_subjects == 2
    n = world.n_frames
    overlap = np.zeros(n, int)
    nearer = np.zeros(n, int)
    sil = {s: [world.silhouette(s, f) for f in range(n)] for s in (0, 1)}
    for f in range(n):
        overlap[f] = (sil[0][f] & sil[1][f]).sum()
        nearer[f] = 0 if world.depth(0, f) < world.depth(1, f) else 1
    both = overlap > 0
    assert both.any(), "the two subjects never overlap in the sample"
    assert len(set(nearer[both])) == 1, "the nearer subject changes where they overlap"
    near = int(nearer[both][0])
    far = 1 - near
    hidden = np.zeros(n, int)
    for f in range(n):
        hidden[f] = inside(world.core(near, f), world.joint_pixels(far, f)).sum()
    valid = world.valid[0] & world.valid[1]  # a job stops at its own invalid pose
    windows = [
        hidden[s : s + N_FRAMES].sum() if valid[s : s + N_FRAMES].all() else -1
        for s in range(n - N_FRAMES + 1)
    ]
    start = int(np.argmax(windows))
    assert windows[start] > 0, "no joint of the far subject lies behind the near one"
    return Layout(near, far, start)


def _pair_spec(sample, subject: int, start: int, output_dir: Path, **kw: object) -> JobSpec:
    """A job of ``subject`` of the sample's two-subject sequence from frame ``start``."""
    return JobSpec(
        dataset_root=sample.dataset_root,
        smpl_dir=sample.smpl_dir,
        split="test",
        sequence=PAIR,
        subject=subject,
        start_frame=start,
        output_dir=output_dir,
        **kw,  # type: ignore[arg-type]
    )


# --- job inputs ----------------------------------------------------------------------


@pytest.mark.parametrize("subject", [0, 1])
def test_job_inputs_carry_the_other_subject(sample_root, world, tmp_path, subject) -> None:
    """The other subject, shifted by this subject's root, projects through the shifted
    camera exactly where its world body projects through the original camera."""
    start = 3
    spec = _pair_spec(sample_root, subject, start, tmp_path / "job", seed=1)
    inputs = prepare_job_inputs(spec)
    other = 1 - subject
    n = world.n_frames - start
    assert inputs.others.shape == (1, n, 6890, 3) and inputs.others.dtype == np.float32
    assert inputs.other_subjects.tolist() == [other]
    np.testing.assert_array_equal(inputs.others_valid[0], world.valid[other][start:])
    worst = 0.0
    for k in range(n):
        expected, depth = world.project(world.vertices[other][start + k], start + k)
        assert np.all(depth > 0)
        got, _ = geometry.world_to_pixels(
            inputs.others[0, k].astype(np.float64), inputs.K, inputs.cam_R[k], inputs.cam_t[k]
        )
        worst = max(worst, float(np.abs(got - expected).max()))
    assert worst < 1e-4, worst  # pixels
    # Same frame as the subject: the two bodies keep their world-space offset.
    c = world.joints[subject][start:, 0] - inputs.joints[:, 0].astype(np.float64)
    np.testing.assert_allclose(
        inputs.others[0].astype(np.float64) + c[:, None, :],
        world.vertices[other][start:],
        atol=1e-5,
    )


@pytest.mark.blender
def test_other_body_retime(tmp_path: Path) -> None:
    """Retiming an other body's point cache rewrites its own file."""
    from blender_jobs import body as body_mod

    rng = np.random.default_rng(0)
    track = rng.normal(size=(4, 10, 3)).astype(np.float32)
    name = body_mod.other_pc2_file(1)
    assert name != body_mod.PC2_FILE
    body_mod.retime_body(tmp_path, track, 3, pc2_name=name)
    assert not (tmp_path / body_mod.PC2_FILE).exists()
    data = (tmp_path / name).read_bytes()
    _, _, n_verts, _, _, n_frames = struct.unpack("<12siiffi", data[:32])
    assert (n_verts, n_frames) == (10, 3 + 4)
    frames = np.frombuffer(data[32:], "<f4").reshape(n_frames, n_verts, 3)
    np.testing.assert_array_equal(frames, body_mod.body_timeline(track, 3))


# --- real Blender jobs on the far subject ----------------------------------------------


@dataclass(frozen=True)
class Run:
    spec: JobSpec
    result: JobResult
    video: Path


def _run(sample, out: Path, subject: int, start: int, other_subjects: str) -> Run:
    spec = _pair_spec(
        sample,
        subject,
        start,
        out / "work",
        frame_limit=N_FRAMES,
        seed=77,
        profile=PROFILE,
        scene=SceneSettings(cloth=CLOTH, blanket=BIG_BLANKET, other_subjects=other_subjects),
        diagnostics=Diagnostics(body_silhouette=True, blanket_without_holdout=True),
    )
    staging = staging_dir(out, spec.video_name, "t")
    result = execute_job(spec, staging, BlenderCall(log_path=out / "job.log"))
    assert result.ok, result.message
    final = video_dir(out / "videos", spec.split, spec.sequence, spec.video_name)
    assert promote(staging, final)
    return Run(spec, result, final)


@pytest.fixture(scope="module")
def far_runs(sample_root, layout: Layout, tmp_path_factory) -> dict[str, Run]:
    """The far subject's video with the other subject held out (default) and without."""
    return {
        mode: _run(sample_root, tmp_path_factory.mktemp(mode), layout.far, layout.start, mode)
        for mode in ("holdout", "none")
    }


def _alpha(path: Path) -> np.ndarray:
    im = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert im is not None and im.shape[2] == 4, path
    return im[..., 3].astype(np.float32) / 255.0


@pytest.mark.blender
def test_setting_is_on_by_default_and_recorded(far_runs) -> None:
    assert SceneSettings().other_subjects == "holdout"
    for mode, run in far_runs.items():
        assert read_manifest(run.video).settings["scene"]["other_subjects"] == mode
        assert list(run.spec.output_dir.glob("*.pc2")) == []  # point caches removed
    # The held-out body never touches the cloth: the same simulation either way.
    on, off = far_runs["holdout"].result, far_runs["none"].result
    assert on.frames_written == off.frames_written
    np.testing.assert_allclose(on.min_body_distance_m, off.min_body_distance_m, atol=1e-5)
    np.testing.assert_allclose(on.coverage, off.coverage, atol=1e-3)


@pytest.mark.blender
def test_far_subjects_blanket_leaves_the_near_subject_untouched(far_runs, layout, world):
    on, off = far_runs["holdout"], far_runs["none"]
    assert on.result.frames_written == list(range(layout.start, layout.start + N_FRAMES))
    covered_when_off = 0
    for f in on.result.frames_written:
        near = world.core(layout.near, f)
        far_sil = world.silhouette(layout.far, f)
        assert near.sum() > 300
        src = cv2.imread(str(on.spec.dataset_root / "imageFiles" / PAIR / f"image_{f:05d}.jpg"))
        src = src.astype(int)
        ok, enc = cv2.imencode(".jpg", src.astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 95])
        jpeg_err = np.abs(cv2.imdecode(enc, cv2.IMREAD_COLOR).astype(int) - src)
        # Held out: the mask is empty on the near subject and the frame is the source's.
        mask = cv2.imread(str(on.video / "masks" / f"image_{f:05d}.png"), cv2.IMREAD_UNCHANGED)
        assert mask[near].max() == 0
        comp = cv2.imread(str(on.video / f"image_{f:05d}.jpg")).astype(int)
        diff = np.abs(comp - src)[near].mean()
        assert diff < jpeg_err[near].mean() + 1.0, (f, diff)
        # ... while the blanket is visible elsewhere in the frame.
        assert (mask > 200).sum() > 200
        # Diagnostics: the silhouette is the subject's own; the no-holdout layer still
        # holds the other subject out.
        silhouette = _alpha(on.spec.output_dir / SILHOUETTE_PATTERN.format(frame=f)) > 0.5
        only_near = near & ~cv2.dilate(far_sil.astype(np.uint8), KERNEL).astype(bool)
        assert only_near.sum() > 300 and not silhouette[only_near].any()
        far_core = cv2.erode(far_sil.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        assert silhouette[far_core].mean() > 0.98  # all of the far subject, near or not
        no_holdout = _alpha(on.spec.output_dir / NO_HOLDOUT_PATTERN.format(frame=f))
        assert no_holdout[near].max() == 0
        # Not held out: the blanket is composited over the near subject.
        mask_off = cv2.imread(str(off.video / "masks" / f"image_{f:05d}.png"), cv2.IMREAD_UNCHANGED)
        over = near & (mask_off > 200)
        covered_when_off += int(over.sum())
        if over.sum() > 50:
            comp_off = cv2.imread(str(off.video / f"image_{f:05d}.jpg")).astype(int)
            assert np.abs(comp_off - src).max(axis=2)[over].mean() > 10
    assert covered_when_off > 500, covered_when_off


@pytest.mark.blender
def test_joints_behind_the_near_subject_are_not_occluded(far_runs, layout, world) -> None:
    """labels.npz: a joint of the far subject hidden by the near subject's body is not
    occluded by the blanket (the blanket's mask is empty there); without the holdout
    the same joints are labelled occluded, since the blanket is drawn over them."""
    behind: dict[str, list[np.ndarray]] = {}
    occluded: dict[str, list[np.ndarray]] = {}
    near_coverage: dict[str, np.ndarray] = {}
    for mode, run in far_runs.items():
        labels = read_labels(run.video)
        assert labels is not None
        far = labels.subject(layout.far)
        near = labels.subject(layout.near)
        h, w = labels.mask_shape
        assert (w, h) == (world.width, world.height)
        behind[mode], occluded[mode] = [], []
        for row, f in enumerate(labels.frames):
            pix = far.smpl_pixel[row]
            np.testing.assert_array_equal(
                np.stack([pix % w, pix // w], axis=1), world.joint_pixels(layout.far, f)
            )
            behind[mode].append((pix >= 0) & world.core(layout.near, f).ravel()[pix])
            occluded[mode].append(far.smpl_occluded[row])
            if mode == "holdout":  # the near subject is in front of the blanket
                assert not near.smpl_occluded[row].any(), f
        near_coverage[mode] = near.coverage
    b = np.array(behind["holdout"])
    assert np.array_equal(b, np.array(behind["none"])) and b.sum() > 0
    assert not np.array(occluded["holdout"])[b].any(), np.nonzero(b)
    assert np.array(occluded["none"])[b].any()  # the test can fail
    # The near subject's silhouette is covered at its edges at most (the labels'
    # rasterization reaches a pixel beyond Blender's antialiased holdout).
    assert np.all(near_coverage["holdout"] < 0.1), near_coverage
    assert np.all(near_coverage["holdout"] < 0.5 * near_coverage["none"]), near_coverage
