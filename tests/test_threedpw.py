"""The 3DPW reader: the sample reads back, and every kind of damage is a DataError
naming the file, the key and what was expected."""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from farm_testing import copy_dataset_root, raw_sequence

from farm.dataset.threedpw import (
    SEQUENCE_KEYS,
    SUBJECT_KEYS,
    find_sequences,
    image_path,
    load_sequence,
)
from farm.errors import DataError

PAIR = "courtyard_pair_00"
SOLO = "outdoors_solo_00"


def test_find_sequences_and_paths(sample_root) -> None:
    found = find_sequences(sample_root.dataset_root)
    assert [(s, n) for s, n, _ in found] == [("train", SOLO), ("test", PAIR)]
    assert find_sequences(sample_root.dataset_root, ["test"]) == [found[1]]
    assert find_sequences(sample_root.dataset_root, ("validation",)) == []
    with pytest.raises(DataError, match="splits"):
        find_sequences(sample_root.dataset_root, ["dev"])
    with pytest.raises(DataError, match="sequenceFiles"):
        find_sequences(sample_root.root)
    assert image_path(Path("/d"), PAIR, 7) == Path(f"/d/imageFiles/{PAIR}/image_00007.jpg")


def test_sample_sequence_reads_back(sample_root) -> None:
    path = sample_root.sequence(PAIR).path
    seq = load_sequence(path, "test")
    raw = raw_sequence(sample_root, PAIR)
    assert seq.name == PAIR and seq.split == "test" and seq.dataset_root == sample_root.dataset_root
    assert seq.n_frames == sample_root.n_frames
    assert (seq.width, seq.height) == (sample_root.width, sample_root.height)
    assert seq.cam_poses.shape == (seq.n_frames, 4, 4)
    np.testing.assert_array_equal(seq.K, raw["cam_intrinsics"])
    assert [s.gender for s in seq.subjects] == ["male", "female"]
    for i, s in enumerate(seq.subjects):
        assert s.index == i
        assert s.poses.shape == (seq.n_frames, 72) and s.trans.shape == (seq.n_frames, 3)
        assert s.betas.shape == (10,) and s.campose_valid.dtype == bool
        assert s.poses2d.shape == (seq.n_frames, 3, 18)
        assert s.joint_positions.shape == (seq.n_frames, 72)
        np.testing.assert_array_equal(s.poses, raw["poses"][i])
    assert seq.image_path(3) == image_path(sample_root.dataset_root, PAIR, 3)
    assert seq.image_path(3).is_file()
    np.testing.assert_array_equal(seq.cam_R, seq.cam_poses[:, :3, :3])
    # The split comes from the folder when not given.
    assert load_sequence(sample_root.sequence(SOLO).path).split == "train"
    with pytest.raises(DataError, match="subject index"):
        seq.subject(2)


def test_longer_betas_are_sliced(sample_root, tmp_path: Path) -> None:
    raw = raw_sequence(sample_root, PAIR)
    raw["betas"] = [np.concatenate([b, np.full(290, 0.5)]) for b in raw["betas"]]
    seq = load_sequence(copy_dataset_root(sample_root, tmp_path, raw, PAIR))
    np.testing.assert_array_equal(seq.subjects[1].betas, raw["betas"][1][:10])


def test_integer_campose_valid_is_accepted(sample_root, tmp_path: Path) -> None:
    raw = raw_sequence(sample_root, PAIR)
    raw["campose_valid"] = [v.astype(np.int64) for v in raw["campose_valid"]]
    seq = load_sequence(copy_dataset_root(sample_root, tmp_path, raw, PAIR))
    assert seq.subjects[0].campose_valid.dtype == bool
    assert not seq.subjects[0].campose_valid.all()


# --- damage ------------------------------------------------------------------------------


def _expect(path: Path, key: str | None, *fragments: str) -> Callable[[DataError], None]:
    def check(err: DataError) -> None:
        msg = str(err)
        assert str(path) in msg, msg
        if key is not None:
            assert repr(key) in msg, msg
        for f in fragments:
            assert f in msg, msg

    return check


def test_truncated_pickle(sample_root, tmp_path: Path) -> None:
    path = copy_dataset_root(sample_root, tmp_path, raw_sequence(sample_root, PAIR), PAIR)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError) as err:
        load_sequence(path)
    _expect(path, None, "pickle")(err.value)


def test_pickle_with_code_is_refused(sample_root, tmp_path: Path) -> None:
    path = copy_dataset_root(sample_root, tmp_path, {"sequence": os.system}, PAIR)
    with pytest.raises(DataError) as err:
        load_sequence(path)
    _expect(path, None, "posix.system")(err.value)


def test_top_level_must_be_a_dict(sample_root, tmp_path: Path) -> None:
    path = copy_dataset_root(sample_root, tmp_path, [1, 2, 3], PAIR)  # type: ignore[arg-type]
    with pytest.raises(DataError) as err:
        load_sequence(path)
    _expect(path, None, "dict")(err.value)


@pytest.mark.parametrize("key", SEQUENCE_KEYS + SUBJECT_KEYS)
def test_missing_key(sample_root, tmp_path: Path, key: str) -> None:
    raw = raw_sequence(sample_root, PAIR)
    del raw[key]
    path = copy_dataset_root(sample_root, tmp_path, raw, PAIR)
    with pytest.raises(DataError) as err:
        load_sequence(path)
    _expect(path, key, "missing")(err.value)


def _set(key: str, index: int | None, fn: Callable[[np.ndarray], np.ndarray]):
    def mutate(raw: dict) -> None:
        if index is None:
            raw[key] = fn(np.array(raw[key]))
        else:
            raw[key][index] = fn(np.array(raw[key][index]))

    return mutate


def _nan_at(r: int, c: int):
    def fn(a: np.ndarray) -> np.ndarray:
        a = a.astype(float)
        a[r, c] = np.nan
        return a

    return fn


def _inf_at(r: int, c: int):
    def fn(a: np.ndarray) -> np.ndarray:
        a = a.astype(float)
        a[r, c] = -np.inf
        return a

    return fn


DAMAGE = {
    # wrong shapes
    "poses shape": (_set("poses", 0, lambda a: a[:, :69]), "poses[0]", ("Nx72", "40x69")),
    "trans shape": (_set("trans", 1, lambda a: a[:, :2]), "trans[1]", ("Nx3",)),
    "cam_poses shape": (_set("cam_poses", None, lambda a: a[:, :3]), "cam_poses", ("Nx4x4",)),
    "K shape": (_set("cam_intrinsics", None, lambda a: a[:2]), "cam_intrinsics", ("3x3",)),
    "poses2d shape": (_set("poses2d", 0, lambda a: a[:, :2]), "poses2d[0]", ("Nx3x18",)),
    "joints shape": (
        _set("jointPositions", 1, lambda a: a[:, :70]),
        "jointPositions[1]",
        ("Nx72",),
    ),
    "betas short": (_set("betas", 0, lambda a: a[:5]), "betas[0]", ("at least 10",)),
    "valid shape": (_set("campose_valid", 0, lambda a: a[:, None]), "campose_valid[0]", ("N",)),
    # non-finite values
    "poses NaN": (_set("poses", 1, _nan_at(5, 7)), "poses[1]", ("finite", "NaN", "[5, 7]")),
    "trans inf": (_set("trans", 0, _inf_at(3, 1)), "trans[0]", ("finite", "infinite")),
    "cam_poses NaN": (
        _set("cam_poses", None, lambda a: np.where(np.arange(4) == 2, np.nan, a)),
        "cam_poses",
        ("NaN",),
    ),
    "K inf": (_set("cam_intrinsics", None, _inf_at(0, 2)), "cam_intrinsics", ("infinite",)),
    "betas NaN": (
        _set("betas", 1, lambda a: np.where(np.arange(len(a)) == 4, np.nan, a)),
        "betas[1]",
        ("NaN",),
    ),
    # frame counts that disagree between keys
    "trans frames": (_set("trans", 0, lambda a: a[:-1]), "trans[0]", ("40 frames", "39 frames")),
    "poses frames": (
        _set("poses", 1, lambda a: np.vstack([a, a[:1]])),
        "poses[1]",
        ("40 frames", "41 frames"),
    ),
    "valid frames": (
        _set("campose_valid", 1, lambda a: a[:-3]),
        "campose_valid[1]",
        ("40 frames", "37 frames"),
    ),
    "poses2d frames": (_set("poses2d", 0, lambda a: a[:10]), "poses2d[0]", ("10 frames",)),
    "ids frames": (_set("img_frame_ids", None, lambda a: a[:-1]), "img_frame_ids", ("40 frames",)),
    # other content
    "valid values": (
        _set("campose_valid", 0, lambda a: a.astype(float) * 2),
        "campose_valid[0]",
        ("booleans",),
    ),
    "ids negative": (_set("img_frame_ids", None, lambda a: a - 5), "img_frame_ids", ("non-neg",)),
    "K bottom row": (
        _set("cam_intrinsics", None, lambda a: a * np.array([[1], [1], [2]])),
        "cam_intrinsics",
        ("[0,0,1]",),
    ),
    "K focal": (
        _set("cam_intrinsics", None, lambda a: a * np.array([[-1], [1], [1]])),
        "cam_intrinsics",
        ("positive focal",),
    ),
    "K principal point": (
        _set("cam_intrinsics", None, lambda a: a + np.array([[0, 0, 5000], [0, 0, 0], [0, 0, 0]])),
        "cam_intrinsics",
        ("principal point inside",),
    ),
    "pose bottom row": (
        _set(
            "cam_poses", None, lambda a: a + np.array([0, 0, 0, 0.5]) * (np.arange(4) == 3)[:, None]
        ),
        "cam_poses",
        ("bottom row",),
    ),
    "pose not rigid": (
        _set("cam_poses", None, lambda a: a * np.where(np.diag([1, 1, 1, 0]) > 0, 1.1, 1.0)),
        "cam_poses",
        ("rotation",),
    ),
}


@pytest.mark.parametrize("case", sorted(DAMAGE))
def test_damaged_sequence(sample_root, tmp_path: Path, case: str) -> None:
    mutate, key, fragments = DAMAGE[case]
    raw = raw_sequence(sample_root, PAIR)
    mutate(raw)
    path = copy_dataset_root(sample_root, tmp_path, raw, PAIR)
    with pytest.raises(DataError) as err:
        load_sequence(path)
    _expect(path, key, *fragments)(err.value)


def test_subject_lists_must_agree(sample_root, tmp_path: Path) -> None:
    raw = raw_sequence(sample_root, PAIR)
    raw["trans"] = raw["trans"][:1]
    path = copy_dataset_root(sample_root, tmp_path, raw, PAIR)
    with pytest.raises(DataError) as err:
        load_sequence(path)
    _expect(path, "trans", "2 entries", "1 entries")(err.value)


def test_bad_gender(sample_root, tmp_path: Path) -> None:
    raw = raw_sequence(sample_root, PAIR)
    raw["genders"] = ["m", "x"]
    path = copy_dataset_root(sample_root, tmp_path, raw, PAIR)
    with pytest.raises(DataError) as err:
        load_sequence(path)
    _expect(path, "genders[1]", "'m', 'f'")(err.value)


def test_sequence_name_must_match_the_file(sample_root, tmp_path: Path) -> None:
    raw = raw_sequence(sample_root, PAIR)
    raw["sequence"] = "downtown_walking_00"
    path = copy_dataset_root(sample_root, tmp_path, raw, PAIR)
    with pytest.raises(DataError) as err:
        load_sequence(path)
    _expect(path, "sequence", PAIR, "downtown_walking_00")(err.value)
    # Loosely: case and separators do not matter.
    raw["sequence"] = PAIR.upper().replace("_", "-")
    path = copy_dataset_root(sample_root, tmp_path / "again", raw, PAIR)
    assert load_sequence(path).name == PAIR


def test_non_rigid_pose_allowed_where_no_subject_is_valid(sample_root, tmp_path: Path) -> None:
    raw = raw_sequence(sample_root, PAIR)
    frame = sample_root.sequence(PAIR).invalid_frames[0][0]
    for v in raw["campose_valid"]:
        v[frame] = False
    raw["cam_poses"][frame, :3, :3] *= 1.2
    path = copy_dataset_root(sample_root, tmp_path, raw, PAIR)
    seq = load_sequence(path)
    assert not any(s.campose_valid[frame] for s in seq.subjects)


def test_missing_image(sample_root, tmp_path: Path) -> None:
    path = copy_dataset_root(sample_root, tmp_path, raw_sequence(sample_root, PAIR), PAIR)
    root = path.parents[2]
    gone = image_path(root, PAIR, 23)
    gone.unlink()
    with pytest.raises(DataError) as err:
        load_sequence(path)
    _expect(gone, None, "image", "every frame", "missing")(err.value)
    assert err.value.key is None
    # Without the per-frame check the sequence reads (the size comes from frame 0).
    assert load_sequence(path, check_images=False).n_frames == 40


def test_missing_or_unreadable_first_image(sample_root, tmp_path: Path) -> None:
    path = copy_dataset_root(sample_root, tmp_path, raw_sequence(sample_root, PAIR), PAIR)
    first = image_path(path.parents[2], PAIR, 0)
    first.write_bytes(b"not a jpeg")
    with pytest.raises(DataError) as err:
        load_sequence(path)
    _expect(first, None, "readable image")(err.value)
    first.unlink()
    with pytest.raises(DataError) as err:
        load_sequence(path)
    _expect(first, None, "first frame", "missing")(err.value)


def test_image_size_comes_from_the_image(sample_root, tmp_path: Path) -> None:
    import cv2

    path = copy_dataset_root(sample_root, tmp_path, raw_sequence(sample_root, PAIR), PAIR)
    first = image_path(path.parents[2], PAIR, 0)
    img = cv2.imread(str(first))
    cv2.imwrite(str(first), cv2.resize(img, (img.shape[1] * 2, img.shape[0] * 2)))
    seq = load_sequence(path)
    assert (seq.width, seq.height) == (2 * sample_root.width, 2 * sample_root.height)


def test_unknown_split(sample_root, tmp_path: Path) -> None:
    path = tmp_path / "elsewhere" / f"{PAIR}.pkl"
    path.parent.mkdir()
    shutil.copy(sample_root.sequence(PAIR).path, path)
    with pytest.raises(DataError, match="split"):
        load_sequence(path)
