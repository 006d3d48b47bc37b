"""The generated sample: real 3DPW keys and formats, and frames that show the bodies."""

from __future__ import annotations

import io
import json
import pickle
import re
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
from farm_testing import displaced_frames
from scipy.spatial.transform import Rotation

from farm.dataset.body import BodyModel
from farm.dataset.threedpw import PER_SUBJECT_KEYS, image_path, load_sequence
from farm.sample import DisplacementError, GtDisplacement, images, write_sample
from farm.sample.sequence import DISPLACEMENTS_FILE

PAIR = "courtyard_pair_00"
SOLO = "outdoors_solo_00"


def _raw(path: Path) -> dict:
    with path.open("rb") as fh:
        return pickle.load(fh, encoding="latin1")


@pytest.fixture(scope="module")
def pair(sample_root):
    return load_sequence(sample_root.sequence(PAIR).path)


@pytest.fixture(scope="module")
def pair_bodies(sample_root, pair):
    """World-space bodies of both subjects from the file's own poses, betas and trans."""
    out = []
    for s in pair.subjects:
        model = BodyModel.from_dir(sample_root.smpl_dir, s.gender)
        out.append((model, model.forward(s.poses, s.betas, s.trans)))
    return out


def test_layout_and_keys(sample_root) -> None:
    assert {(s.split, s.name) for s in sample_root.sequences} == {("test", PAIR), ("train", SOLO)}
    for seq in sample_root.sequences:
        raw = _raw(seq.path)
        n = sample_root.n_frames
        for key in ("sequence", "img_frame_ids", "cam_intrinsics", "cam_poses", *PER_SUBJECT_KEYS):
            assert key in raw, key
        assert raw["sequence"] == seq.name
        assert raw["cam_poses"].shape == (n, 4, 4) and raw["cam_poses"].dtype == np.float64
        # 60 Hz pose indices as in 3DPW (rows of poses_60Hz), not image numbers.
        np.testing.assert_array_equal(raw["img_frame_ids"], 2 * np.arange(n) + 3)
        for key in PER_SUBJECT_KEYS:
            assert isinstance(raw[key], list) and len(raw[key]) == seq.n_subjects, key
        for i in range(seq.n_subjects):
            assert raw["poses"][i].shape == (n, 72)
            assert raw["trans"][i].shape == (n, 3)
            assert raw["betas"][i].shape == (10,)
            assert raw["campose_valid"][i].shape == (n,)
            assert raw["poses2d"][i].shape == (n, 3, 18)
            assert raw["jointPositions"][i].shape == (n, 72)
            ids = raw["img_frame_ids"]
            assert raw["poses_60Hz"][i].shape[0] > ids.max()
            assert raw["poses_60Hz"][i].shape[1:] == (72,)
            assert raw["trans_60Hz"][i].shape == (len(raw["poses_60Hz"][i]), 3)
            np.testing.assert_allclose(raw["trans_60Hz"][i][ids], raw["trans"][i], atol=1e-9)
            np.testing.assert_allclose(raw["poses_60Hz"][i][ids], raw["poses"][i], atol=1e-9)
            assert raw["betas_clothed"][i].shape == (10,)
            assert raw["v_template_clothed"][i].shape == (6890, 3)
            tex = raw["texture_maps"][i]
            assert tex.ndim == 3 and tex.shape[2] == 3 and tex.dtype == np.uint8 and tex.std() > 5
        files = sorted((sample_root.dataset_root / "imageFiles" / seq.name).glob("*.jpg"))
        assert [f.name for f in files] == [f"image_{i:05d}.jpg" for i in range(n)]
    smpl = sorted(p.name for p in sample_root.smpl_dir.iterdir())
    assert smpl == ["J_regressor_h36m.npy", "SMPL_FEMALE.pkl", "SMPL_MALE.pkl", "SMPL_NEUTRAL.pkl"]


def test_images_have_the_requested_size(sample_root) -> None:
    for seq in sample_root.sequences:
        img = cv2.imread(str(image_path(sample_root.dataset_root, seq.name, 5)))
        assert img.shape == (sample_root.height, sample_root.width, 3)


def test_two_subjects_with_different_genders_apart(pair, pair_bodies) -> None:
    assert len(pair.subjects) == 2
    assert {s.gender for s in pair.subjects} == {"male", "female"}
    assert not np.allclose(pair.subjects[0].betas, pair.subjects[1].betas)
    (_, a), (_, b) = pair_bodies
    root_gap = np.linalg.norm(a.joints[:, 0] - b.joints[:, 0], axis=1)
    assert (root_gap > 0.8).all() and (root_gap < 1.6).all()
    for i in range(0, len(root_gap), 7):  # the bodies never touch
        d = np.linalg.norm(a.vertices[i, ::7, None] - b.vertices[i, None, ::7], axis=-1)
        assert d.min() > 0.1


def test_people_walk_on_the_ground(pair, pair_bodies) -> None:
    for s, (_, body) in zip(pair.subjects, pair_bodies, strict=True):
        path = np.linalg.norm(np.diff(s.trans[:, [0, 2]], axis=0), axis=1).sum()
        speed = path / (len(s.trans) - 1) * 30.0
        assert 0.8 < speed < 1.5  # m/s
        feet = body.vertices[:, :, 1].min(axis=1)
        np.testing.assert_allclose(feet, 0.0, atol=1e-4)
        head = body.joints[:, 15, 1]
        assert (head > 1.3).all()
        # The legs swing: the hip rotations change sign over the clip.
        hip = s.poses[:, 3:6]
        assert hip[:, 0].max() > 0.2 and hip[:, 0].min() < -0.2


def test_joint_positions_are_the_bodies_joints(pair, pair_bodies) -> None:
    for s, (_, body) in zip(pair.subjects, pair_bodies, strict=True):
        np.testing.assert_allclose(s.joint_positions.reshape(-1, 24, 3), body.joints, atol=1e-4)


def test_camera_moves_pans_and_is_upright(pair, pair_bodies) -> None:
    centres = np.einsum("nji,nj->ni", pair.cam_R, -pair.cam_t)
    assert np.linalg.norm(centres[-1] - centres[0]) > 0.5
    forward0, forward1 = pair.cam_R[0, 2], pair.cam_R[-1, 2]
    pan = np.degrees(np.arccos(np.clip(forward0 @ forward1, -1, 1)))
    assert pan > 5
    # OpenCV axes in a y-up world: the camera's down axis points down.
    assert (pair.cam_R[:, 1, 1] < -0.9).all()
    K = pair.K
    assert K[0, 0] == K[1, 1] == pytest.approx(1.1 * pair.width)
    assert abs(K[0, 2] - pair.width / 2) < 0.03 * pair.width
    assert abs(K[1, 2] - pair.height / 2) < 0.03 * pair.height
    # People appear upright: the head projects above the ankles in every frame.
    for _, body in pair_bodies:
        for i in range(pair.n_frames):
            cam = body.joints[i] @ pair.cam_R[i].T + pair.cam_t[i]
            v = (cam @ K.T)[:, 1] / cam[:, 2]
            assert v[15] < v[7] - 50 and v[15] < v[8] - 50


def test_invalid_camera_stretch(sample_root, pair) -> None:
    expected = sample_root.sequence(PAIR).invalid_frames
    n = pair.n_frames
    invalid0 = np.flatnonzero(~pair.subjects[0].campose_valid)
    assert invalid0.tolist() == list(expected[0])
    assert len(invalid0) == 6 and np.all(np.diff(invalid0) == 1)
    assert n // 4 < invalid0[0] and invalid0[-1] < 3 * n // 4
    assert pair.subjects[1].campose_valid.all() and expected[1] == ()
    solo = load_sequence(sample_root.sequence(SOLO).path)
    assert solo.subjects[0].campose_valid.all()


def _silhouette(body_vertices: np.ndarray, faces: np.ndarray, K, R, t, w: int, h: int):
    cam = body_vertices @ R.T + t
    uv = (cam @ K.T)[:, :2] / cam[:, 2:3]
    mask = np.zeros((h, w), np.uint8)
    for tri in np.round(uv[faces] * 16).astype(np.int32):
        cv2.fillConvexPoly(mask, tri, 1, cv2.LINE_8, 4)
    return mask.astype(bool)


def test_frames_show_the_bodies(sample_root, pair, pair_bodies) -> None:
    w, h = pair.width, pair.height
    for i in (0, pair.n_frames // 2, pair.n_frames - 1):
        R, t = pair.cam_R[i], pair.cam_t[i]
        frame = cv2.imread(str(pair.image_path(i))).astype(float)
        background = images.render_background(pair.K, R, t, w, h).astype(float)
        masks = [
            _silhouette(body.vertices[i], model.model.f, pair.K, R, t, w, h)
            for model, body in pair_bodies
        ]
        anybody = masks[0] | masks[1]
        diff = np.abs(frame - background).sum(axis=2)
        for m in masks:
            # Each subject covers a good part of the frame and differs from the ground.
            assert m.sum() > 0.01 * w * h
            core = cv2.erode(m.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
            assert np.median(diff[core]) > 40
        far = ~cv2.dilate(anybody.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
        assert np.median(diff[far]) < 8  # elsewhere only JPEG noise
        # The two subjects have their own colours.
        only0 = cv2.erode((masks[0] & ~masks[1]).astype(np.uint8), np.ones((3, 3))).astype(bool)
        only1 = cv2.erode((masks[1] & ~masks[0]).astype(np.uint8), np.ones((3, 3))).astype(bool)
        if only0.sum() > 50 and only1.sum() > 50:
            assert np.abs(frame[only0].mean(axis=0) - frame[only1].mean(axis=0)).max() > 30


def test_poses2d_are_projected_keypoints(pair, pair_bodies) -> None:
    for s, (_, body) in zip(pair.subjects, pair_bodies, strict=True):
        neck = body.joints[:, 12]
        cam = np.einsum("nij,nj->ni", pair.cam_R, neck) + pair.cam_t
        uv = (cam @ pair.K.T)[:, :2] / cam[:, 2:3]
        detected = s.poses2d[:, 2, 1] > 0
        assert detected.mean() > 0.9
        err = np.linalg.norm(s.poses2d[detected, :2, 1] - uv[detected], axis=1)
        assert np.median(err) < 2.5
        # Failed detections are all-zero rows.
        missing = s.poses2d[:, 2, :] == 0
        assert (s.poses2d[:, 0, :][missing] == 0).all()


# --- the pickles read like the real, Python 2 ones ------------------------------------


class _Py2Pickler(pickle._Pickler):  # type: ignore[name-defined]
    """Writes byte strings and text the way Python 2 does (BINSTRING), not as
    ``_codecs.encode`` calls and unicode."""

    dispatch = dict(pickle._Pickler.dispatch)  # type: ignore[attr-defined]

    def _binstring(self, data: bytes) -> None:
        n = len(data)
        if n < 256:
            self.write(pickle.SHORT_BINSTRING + bytes([n]) + data)
        else:
            self.write(pickle.BINSTRING + struct.pack("<i", n) + data)

    def save_py2_str(self, obj: bytes) -> None:
        self._binstring(obj)
        self.memoize(obj)

    def save_py2_unicode(self, obj: str) -> None:
        if obj.isascii():  # Python 2 wrote such text as str
            self._binstring(obj.encode("ascii"))
            self.memoize(obj)
        else:
            pickle._Pickler.save_str(self, obj)  # type: ignore[attr-defined]

    dispatch[bytes] = save_py2_str
    dispatch[str] = save_py2_unicode


def test_python2_style_pickle_reads_the_same(sample_root, tmp_path: Path) -> None:
    src = sample_root.sequence(PAIR).path
    raw = _raw(src)
    buf = io.BytesIO()
    _Py2Pickler(buf, protocol=2).dump(raw)
    data = buf.getvalue()
    assert b"_codecs" not in data and pickle.SHORT_BINSTRING + b"\x01" in data
    root = tmp_path / "3DPW"
    dest = root / "sequenceFiles" / "test" / src.name
    dest.parent.mkdir(parents=True)
    dest.write_bytes(data)
    (root / "imageFiles").mkdir()
    (root / "imageFiles" / PAIR).symlink_to(sample_root.dataset_root / "imageFiles" / PAIR)
    a = load_sequence(src)
    b = load_sequence(dest)
    np.testing.assert_array_equal(a.cam_poses, b.cam_poses)
    for sa, sb in zip(a.subjects, b.subjects, strict=True):
        np.testing.assert_array_equal(sa.poses, sb.poses)
        np.testing.assert_array_equal(sa.campose_valid, sb.campose_valid)
        assert sa.gender == sb.gender


def test_sample_pickles_open_with_plain_latin1_pickle(sample_root) -> None:
    """What VIBE, SPIN or HybrIK's converters do with the real files."""
    raw = _raw(sample_root.sequence(SOLO).path)
    assert raw["genders"] == ["f"]
    assert raw["cam_intrinsics"].shape == (3, 3)


def test_sample_command(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from farm.cli import app

    result = CliRunner().invoke(
        app, ["sample", str(tmp_path / "s"), "--frames", "8", "--width", "96", "--height", "128"]
    )
    assert result.exit_code == 0, result.output
    assert "test/courtyard_pair_00" in result.output and "subject 0 frames 3-4" in result.output
    seq = load_sequence(tmp_path / "s" / "3DPW" / "sequenceFiles" / "test" / f"{PAIR}.pkl")
    assert (seq.n_frames, seq.width, seq.height) == (8, 96, 128)
    bad = CliRunner().invoke(app, ["sample", str(tmp_path / "t"), "--frames", "3"])
    assert bad.exit_code != 0


# --- ground truth displaced on purpose (farm sample --displace-gt) ---------------------

#: Subject 1 of the pair, turned and shifted over ten frames.
DISPLACED = GtDisplacement(
    sequence=PAIR, subject=1, first=10, last=19, shift_m=(0.2, 0.0, -0.1), rotate_deg=30.0
)


@pytest.fixture(scope="module")
def displaced_sample(sample_root, tmp_path_factory: pytest.TempPathFactory):
    """The session's sample again, with DISPLACED: everything else must be the same."""
    return write_sample(
        tmp_path_factory.mktemp("displaced"),
        n_frames=sample_root.n_frames,
        width=sample_root.width,
        height=sample_root.height,
        seed=sample_root.seed,
        displace=[DISPLACED],
    )


def test_displacement_leaves_images_and_detections(sample_root, displaced_sample) -> None:
    """The images and poses2d show the true person: byte for byte the intact sample's."""
    assert displaced_sample.displaced == (DISPLACED,) and sample_root.displaced == ()
    for seq in sample_root.sequences:
        for k in range(sample_root.n_frames):
            a = image_path(sample_root.dataset_root, seq.name, k).read_bytes()
            b = image_path(displaced_sample.dataset_root, seq.name, k).read_bytes()
            assert a == b, (seq.name, k)
        intact, moved = _raw(seq.path), _raw(displaced_sample.sequence(seq.name).path)
        for key in ("img_frame_ids", "cam_intrinsics", "cam_poses"):
            np.testing.assert_array_equal(intact[key], moved[key])
        for key in ("poses2d", "betas", "campose_valid", "v_template_clothed", "texture_maps"):
            for i in range(seq.n_subjects):
                np.testing.assert_array_equal(intact[key][i], moved[key][i])


def test_displacement_moves_the_stored_truth_of_its_frames_only(
    sample_root, displaced_sample
) -> None:
    n = sample_root.n_frames
    k = np.arange(DISPLACED.first, DISPLACED.last + 1)
    rest = np.setdiff1d(np.arange(n), k)
    intact = _raw(sample_root.sequence(PAIR).path)
    moved = _raw(displaced_sample.sequence(PAIR).path)
    ids = intact["img_frame_ids"]
    rows = np.arange(ids[DISPLACED.first], ids[DISPLACED.last] + 1)
    other_rows = np.setdiff1d(np.arange(len(intact["poses_60Hz"][1])), rows)
    keys = ("poses", "trans", "jointPositions", "poses_60Hz", "trans_60Hz")
    for key in keys:  # the other subject: untouched
        np.testing.assert_array_equal(intact[key][0], moved[key][0])
    for key in keys:  # subject 1: only the stretch (its frames, its 60 Hz rows) moved
        inside, outside = (rows, other_rows) if key.endswith("60Hz") else (k, rest)
        np.testing.assert_array_equal(intact[key][1][outside], moved[key][1][outside])
        changed = np.abs(intact[key][1][inside] - moved[key][1][inside]).max(axis=1)
        assert (changed > 1e-3).all(), key
    # Only the global orientation of the pose changes; the body pose is the same.
    np.testing.assert_array_equal(intact["poses"][1][:, 3:], moved["poses"][1][:, 3:])
    np.testing.assert_array_equal(intact["poses_60Hz"][1][:, 3:], moved["poses_60Hz"][1][:, 3:])
    shift = np.asarray(DISPLACED.shift_m)
    np.testing.assert_allclose(moved["trans"][1][k], intact["trans"][1][k] + shift, atol=1e-12)
    np.testing.assert_allclose(
        moved["trans_60Hz"][1][rows], intact["trans_60Hz"][1][rows] + shift, atol=1e-12
    )
    # The file stays self-consistent: the 60 Hz rows of the frames are the frames' values.
    np.testing.assert_allclose(moved["trans_60Hz"][1][ids], moved["trans"][1], atol=1e-9)
    np.testing.assert_allclose(moved["poses_60Hz"][1][ids], moved["poses"][1], atol=1e-9)

    # The body the file now describes: the true one turned about the vertical through
    # its pelvis, then shifted; jointPositions are that body's joints.
    seq_a = load_sequence(sample_root.sequence(PAIR).path)
    seq_b = load_sequence(displaced_sample.sequence(PAIR).path)
    a, b = seq_a.subjects[1], seq_b.subjects[1]
    model = BodyModel.from_dir(sample_root.smpl_dir, a.gender)
    true = model.forward(a.poses[k], a.betas, a.trans[k])
    now = model.forward(b.poses[k], b.betas, b.trans[k])
    turn = Rotation.from_euler("y", DISPLACED.rotate_deg, degrees=True).as_matrix()
    pelvis = true.joints[:, :1].astype(np.float64)
    expected = (true.vertices - pelvis) @ turn.T + pelvis + shift
    np.testing.assert_allclose(now.vertices, expected, atol=1e-4)
    np.testing.assert_allclose(b.joint_positions[k].reshape(-1, 24, 3), now.joints, atol=1e-4)
    # Turned about the vertical: the heights do not change, the pelvis only by the shift.
    np.testing.assert_allclose(now.vertices[..., 1], true.vertices[..., 1], atol=1e-4)
    np.testing.assert_allclose(now.joints[:, 0], true.joints[:, 0] + shift, atol=1e-4)


def test_displacements_are_recorded(displaced_sample) -> None:
    seq = displaced_sample.sequence(PAIR)
    assert seq.displaced == (DISPLACED,)
    assert displaced_frames(seq, 1) == tuple(range(10, 20)) and displaced_frames(seq, 0) == ()
    assert displaced_sample.sequence(SOLO).displaced == ()
    record = json.loads((displaced_sample.root / DISPLACEMENTS_FILE).read_text())
    assert [GtDisplacement.model_validate(d) for d in record["displaced"]] == [DISPLACED]


@pytest.mark.parametrize(
    ("displacement", "why"),
    [
        (DISPLACED.model_copy(update={"sequence": "nowhere_00"}), "no sequence 'nowhere_00'"),
        (DISPLACED.model_copy(update={"subject": 2}), "courtyard_pair_00 has subjects 0..1"),
        (DISPLACED.model_copy(update={"last": 40}), "the sequences have frames 0..39"),
    ],
)
def test_a_displacement_the_sample_lacks_is_refused_before_writing(
    tmp_path: Path, displacement: GtDisplacement, why: str
) -> None:
    with pytest.raises(DisplacementError, match=re.escape(why)):
        write_sample(tmp_path / "s", n_frames=40, displace=[displacement])
    assert not (tmp_path / "s").exists()


def test_a_displacement_that_moves_nothing_or_ends_first_is_invalid() -> None:
    with pytest.raises(ValueError, match="moves nothing"):
        GtDisplacement(sequence=PAIR, subject=0, first=1, last=2)
    with pytest.raises(ValueError, match="ends before it starts"):
        GtDisplacement(sequence=PAIR, subject=0, first=3, last=2, rotate_deg=5)
