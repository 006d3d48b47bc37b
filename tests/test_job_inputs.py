"""prepare_job_inputs: the positioning convention, checked against smplx directly."""

from __future__ import annotations

import contextlib
import io
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from farm.contract import JobSpec
from farm.errors import DataError
from farm.scene.job_inputs import INPUTS_FILE, JobInputs, prepare_job_inputs

PAIR = "courtyard_pair_00"
SOLO = "outdoors_solo_00"


def _spec(sample_root, tmp_path: Path, *, sequence=PAIR, split="test", subject=0, start=0, **kw):
    return JobSpec(
        dataset_root=kw.pop("dataset_root", sample_root.dataset_root),
        smpl_dir=kw.pop("smpl_dir", sample_root.smpl_dir),
        split=split,
        sequence=sequence,
        subject=subject,
        start_frame=start,
        seed=1,
        output_dir=tmp_path / "job",
        **kw,
    )


def _raw(path: Path) -> dict:
    with path.open("rb") as fh:
        return pickle.load(fh, encoding="latin1")


def _project(points: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    cam = np.einsum("nij,nvj->nvi", R, points) + t[:, None, :]
    uvw = cam @ K.T
    return uvw[..., :2] / uvw[..., 2:3]


def _smplx_world(model_path: Path, gender: str, poses, betas, trans) -> np.ndarray:
    """The body as 3DPW places it, straight from smplx in float64 (with transl)."""
    import smplx

    with contextlib.redirect_stdout(io.StringIO()):
        m = smplx.SMPL(model_path=str(model_path), gender=gender, num_betas=10, dtype=torch.float64)
    n = len(poses)
    with torch.inference_mode():
        out = m(
            betas=torch.tensor(np.tile(betas, (n, 1))),
            global_orient=torch.tensor(poses[:, :3]),
            body_pose=torch.tensor(poses[:, 3:]),
            transl=torch.tensor(trans),
        )
    return out.vertices.numpy(), out.joints.numpy()[:, :24]


@pytest.mark.parametrize(("subject", "start"), [(0, 0), (1, 13)])
def test_projection_identity(sample_root, tmp_path: Path, subject: int, start: int) -> None:
    """The shifted body through (R, t') projects exactly where smplx's world body
    projects through the original camera pose."""
    spec = _spec(sample_root, tmp_path, subject=subject, start=start)
    inputs = prepare_job_inputs(spec)
    raw = _raw(sample_root.sequence(PAIR).path)
    n = sample_root.n_frames
    frames = np.arange(start, n)
    gender = {"m": "male", "f": "female"}[raw["genders"][subject]]
    world_v, world_j = _smplx_world(
        sample_root.smpl_dir / f"SMPL_{gender.upper()}.pkl",
        gender,
        raw["poses"][subject][frames],
        raw["betas"][subject][:10],
        raw["trans"][subject][frames],
    )
    poses = raw["cam_poses"][frames]
    K = raw["cam_intrinsics"]
    expected = _project(world_v, K, poses[:, :3, :3], poses[:, :3, 3])
    got = _project(inputs.vertices.astype(np.float64), inputs.K, inputs.cam_R, inputs.cam_t)
    assert np.abs(got - expected).max() < 1e-4  # pixels
    got_j = _project(inputs.joints.astype(np.float64), inputs.K, inputs.cam_R, inputs.cam_t)
    assert np.abs(got_j - _project(world_j, K, poses[:, :3, :3], poses[:, :3, 3])).max() < 1e-4
    # The body is fixed at the origin: root joint at (0, 0, 0) in every frame.
    assert np.abs(inputs.joints[:, 0]).max() < 1e-6
    # The same body, only moved: vertices minus the world root joint.
    np.testing.assert_allclose(inputs.vertices, world_v - world_j[:, :1], atol=2e-6)
    np.testing.assert_array_equal(inputs.cam_R, poses[:, :3, :3])


def test_fields_and_valid_flags(sample_root, tmp_path: Path) -> None:
    seq_info = sample_root.sequence(PAIR)
    inputs = prepare_job_inputs(_spec(sample_root, tmp_path, subject=0, start=5))
    n = sample_root.n_frames - 5
    np.testing.assert_array_equal(inputs.frames, np.arange(5, sample_root.n_frames))
    assert inputs.frames.dtype == np.int64
    assert inputs.vertices.shape == (n, 6890, 3) and inputs.vertices.dtype == np.float32
    assert inputs.joints.shape == (n, 24, 3) and inputs.joints.dtype == np.float32
    assert inputs.faces.shape == (13776, 3) and inputs.faces.dtype == np.int32
    assert inputs.cam_R.shape == (n, 3, 3) and inputs.cam_t.shape == (n, 3)
    assert inputs.cam_R.dtype == inputs.cam_t.dtype == inputs.K.dtype == np.float64
    assert (inputs.width, inputs.height) == (sample_root.width, sample_root.height)
    assert inputs.gender == "male"
    invalid = set(seq_info.invalid_frames[0])
    assert {int(f) for f, v in zip(inputs.frames, inputs.valid, strict=True) if not v} == invalid
    assert inputs.image_paths[0].endswith(f"imageFiles/{PAIR}/image_00005.jpg")
    # frame k is image k (img_frame_ids are 60 Hz pose indices, not image numbers)
    assert [Path(p).name for p in inputs.image_paths] == [
        f"image_{f:05d}.jpg" for f in inputs.frames
    ]
    assert all(Path(p).is_file() for p in inputs.image_paths)
    other = prepare_job_inputs(_spec(sample_root, tmp_path, subject=1))
    assert other.gender == "female" and other.valid.all()
    # The male and female models differ, as do the subjects' bodies.
    assert np.ptp(inputs.vertices[0, :, 1]) != pytest.approx(np.ptp(other.vertices[0, :, 1]))


def test_save_and_load_round_trip(sample_root, tmp_path: Path) -> None:
    inputs = prepare_job_inputs(
        _spec(sample_root, tmp_path, sequence=SOLO, split="train", start=30)
    )
    path = tmp_path / INPUTS_FILE
    inputs.save(path)
    back = JobInputs.load(path)
    for name in ("frames", "valid", "vertices", "joints", "faces", "cam_R", "cam_t", "K"):
        np.testing.assert_array_equal(getattr(back, name), getattr(inputs, name))
    assert back.image_paths == inputs.image_paths and back.gender == "female"
    assert back.n_frames == sample_root.n_frames - 30
    # A one-subject sequence has no other subjects.
    assert back.others.shape == (0, back.n_frames, 6890, 3) and back.other_subjects.size == 0


def test_other_subjects_round_trip_and_older_files(sample_root, tmp_path: Path) -> None:
    """The other subjects are saved and loaded; a file written before they existed
    loads with none (S = 0)."""
    inputs = prepare_job_inputs(_spec(sample_root, tmp_path, subject=1, start=10))
    n = sample_root.n_frames - 10
    assert inputs.others.shape == (1, n, 6890, 3) and inputs.others.dtype == np.float32
    assert inputs.other_subjects.tolist() == [0]
    # Subject 0's stretch of invalid camera poses is carried along.
    invalid = set(sample_root.sequence(PAIR).invalid_frames[0])
    assert {
        int(f) for f, v in zip(inputs.frames, inputs.others_valid[0], strict=True) if not v
    } == (invalid & set(range(10, sample_root.n_frames)))
    path = tmp_path / INPUTS_FILE
    inputs.save(path)
    back = JobInputs.load(path)
    for name in ("others", "others_valid", "other_subjects"):
        np.testing.assert_array_equal(getattr(back, name), getattr(inputs, name))
    with np.load(path) as z:
        old = {k: z[k] for k in z.files if k not in ("others", "others_valid", "other_subjects")}
    np.savez(path, **old)
    back = JobInputs.load(path)
    assert back.others.shape == (0, n, 6890, 3)
    assert back.others_valid.shape == (0, n) and back.other_subjects.shape == (0,)
    np.testing.assert_array_equal(back.vertices, inputs.vertices)
    with pytest.raises(ValueError, match="others"):
        JobInputs(**{**vars(inputs), "others": inputs.others[:, :-1]})


def test_last_frame_is_a_one_frame_track(sample_root, tmp_path: Path) -> None:
    last = sample_root.n_frames - 1
    inputs = prepare_job_inputs(_spec(sample_root, tmp_path, start=last))
    assert inputs.frames.tolist() == [last]


@pytest.mark.parametrize(
    ("field", "kwargs"), [("subject", {"subject": 2}), ("start_frame", {"start": 40})]
)
def test_out_of_range(sample_root, tmp_path: Path, field: str, kwargs: dict) -> None:
    with pytest.raises(DataError) as err:
        prepare_job_inputs(_spec(sample_root, tmp_path, **kwargs))
    msg = str(err.value)
    assert f"{PAIR}.pkl" in msg and repr(field) in msg


def test_missing_sequence_and_model(sample_root, tmp_path: Path) -> None:
    with pytest.raises(DataError, match="missing"):
        prepare_job_inputs(_spec(sample_root, tmp_path, sequence="nowhere_00"))
    smpl = tmp_path / "smpl"
    smpl.mkdir()
    shutil.copy(sample_root.smpl_dir / "SMPL_NEUTRAL.pkl", smpl)
    spec = _spec(sample_root, tmp_path, smpl_dir=smpl)  # subject 0 is male: no male model
    with pytest.raises(DataError, match="male SMPL model"):
        prepare_job_inputs(spec)
    assert prepare_job_inputs(spec, neutral_fallback=True).gender == "neutral"


def test_damaged_sequence_is_a_data_error(sample_root, tmp_path: Path) -> None:
    root = tmp_path / "3DPW"
    src = sample_root.sequence(PAIR).path
    dest = root / "sequenceFiles" / "test" / src.name
    dest.parent.mkdir(parents=True)
    raw = _raw(src)
    raw["poses"][0] = raw["poses"][0][:-2]
    with dest.open("wb") as fh:
        pickle.dump(raw, fh, protocol=2)
    shutil.copytree(sample_root.dataset_root / "imageFiles", root / "imageFiles")
    with pytest.raises(DataError) as err:
        prepare_job_inputs(_spec(sample_root, tmp_path, dataset_root=root))
    assert str(dest) in str(err.value) and "'poses[0]'" in str(err.value)


def _damaged_copy(sample_root, tmp_path: Path) -> Path:
    """A copy of the pair sequence and its images (copied: the test damages them)."""
    root = tmp_path / "3DPW"
    src = sample_root.sequence(PAIR).path
    dest = root / "sequenceFiles" / "test" / src.name
    dest.parent.mkdir(parents=True)
    shutil.copy(src, dest)
    shutil.copytree(sample_root.dataset_root / "imageFiles" / PAIR, root / "imageFiles" / PAIR)
    return root


def test_only_the_job_frames_images_are_checked(sample_root, tmp_path: Path) -> None:
    """Frame 25's image deleted: a job over frames 0-5 (or 26 on) is not concerned, one
    whose frames include 25 fails naming the file and the frame."""
    root = _damaged_copy(sample_root, tmp_path)
    gone = root / "imageFiles" / PAIR / "image_00025.jpg"
    gone.unlink()
    early = prepare_job_inputs(_spec(sample_root, tmp_path, dataset_root=root, frame_limit=6))
    assert early.frames[:6].tolist() == list(range(6))
    late = prepare_job_inputs(_spec(sample_root, tmp_path, dataset_root=root, start=26))
    assert late.frames[0] == 26
    with pytest.raises(DataError) as err:
        prepare_job_inputs(
            _spec(sample_root, tmp_path, dataset_root=root, start=20, frame_limit=10)
        )
    assert str(gone) in str(err.value) and "frame 25" in str(err.value)
    assert "missing" in str(err.value)
    with pytest.raises(DataError, match="image_00025.jpg"):  # no limit: to the end
        prepare_job_inputs(_spec(sample_root, tmp_path, dataset_root=root))


def test_an_image_that_does_not_decode_is_a_data_error(sample_root, tmp_path: Path) -> None:
    """Random bytes under a frame's name exist but are no image: bad input, named, for a
    job that renders that frame (and only for such a job)."""
    root = _damaged_copy(sample_root, tmp_path)
    garbage = root / "imageFiles" / PAIR / "image_00003.jpg"
    garbage.write_bytes(np.random.default_rng(3).integers(0, 256, 5000, np.uint8).tobytes())
    with pytest.raises(DataError) as err:
        prepare_job_inputs(_spec(sample_root, tmp_path, dataset_root=root, frame_limit=6))
    assert str(garbage) in str(err.value) and "frame 3" in str(err.value)
    assert "unreadable" in str(err.value)
    ok = prepare_job_inputs(_spec(sample_root, tmp_path, dataset_root=root, start=4))
    assert ok.frames[0] == 4


def test_frame_zero_is_still_read_for_the_size(sample_root, tmp_path: Path) -> None:
    root = _damaged_copy(sample_root, tmp_path)
    (root / "imageFiles" / PAIR / "image_00000.jpg").unlink()
    with pytest.raises(DataError, match="image_00000.jpg"):
        prepare_job_inputs(_spec(sample_root, tmp_path, dataset_root=root, start=10, frame_limit=2))
