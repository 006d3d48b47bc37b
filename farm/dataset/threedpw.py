"""3DPW sequence files, read as distributed and validated into typed records.

Everything a job relies on is checked once, here, so that a damaged file fails the job
at once, naming the file, the key and what was expected, rather than as a shape error
in smplx or a misplaced body in Blender. The layout, the frame numbering and
``img_frame_ids``: ARCHITECTURE.md, "Reading 3DPW".
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from farm.contract import SPLITS
from farm.dataset.safe_pickle import load_restricted_pickle
from farm.dataset.smpl_layout import N_JOINTS
from farm.dataset.smpl_model import normalize_gender
from farm.errors import DataError

SEQUENCE_DIR = "sequenceFiles"
IMAGE_DIR = "imageFiles"
IMAGE_PATTERN = "image_{frame:05d}.jpg"
N_BETAS = 10
N_KEYPOINTS_2D = 18

SEQUENCE_KEYS: tuple[str, ...] = ("sequence", "img_frame_ids", "cam_intrinsics", "cam_poses")
SUBJECT_KEYS: tuple[str, ...] = (
    "genders",
    "poses",
    "trans",
    "betas",
    "campose_valid",
    "poses2d",
    "jointPositions",
)
#: Per-subject 60 Hz keys that ``img_frame_ids`` indexes: checked where present.
SUBJECT_60HZ_KEYS: tuple[str, ...] = ("poses_60Hz", "trans_60Hz")
#: Per-subject keys of a real 3DPW file that the farm does not read (clothed models).
SUBJECT_UNREAD_KEYS: tuple[str, ...] = ("betas_clothed", "v_template_clothed", "texture_maps")
#: Every key of a real 3DPW sequence file, the per-subject ones each a list over subjects.
PER_SUBJECT_KEYS: tuple[str, ...] = (*SUBJECT_KEYS, *SUBJECT_60HZ_KEYS, *SUBJECT_UNREAD_KEYS)

_ROTATION_TOL = 1e-3
_BOTTOM_ROW_TOL = 1e-6


@dataclass(frozen=True)
class Subject:
    """One actor's track in a sequence."""

    index: int
    gender: str  # 'male' | 'female' | 'neutral'
    poses: np.ndarray  # (N, 72) float64 axis-angle, SMPL joint order
    trans: np.ndarray  # (N, 3) float64 metres, world
    betas: np.ndarray  # (10,) float64
    campose_valid: np.ndarray  # (N,) bool
    poses2d: np.ndarray  # (N, 3, 18) float64: x, y, confidence (OpenPose order)
    joint_positions: np.ndarray  # (N, 72) float64: 24 world joints

    @property
    def n_frames(self) -> int:
        return len(self.poses)


@dataclass(frozen=True)
class Sequence:
    """A validated 3DPW sequence."""

    name: str
    split: str
    path: Path  # the .pkl file
    dataset_root: Path
    K: np.ndarray  # (3, 3) float64
    cam_poses: np.ndarray  # (N, 4, 4) float64 world-to-camera, OpenCV axes
    #: (N,) int64: row of each frame in the subjects' ``poses_60Hz`` / ``trans_60Hz``
    #: (60 Hz indices, about 2 k); *not* an image number: frame k is image k.
    img_frame_ids: np.ndarray
    width: int
    height: int
    subjects: tuple[Subject, ...] = field(default_factory=tuple)

    @property
    def n_frames(self) -> int:
        return len(self.cam_poses)

    @property
    def cam_R(self) -> np.ndarray:  # noqa: N802 - the usual name
        return self.cam_poses[:, :3, :3]

    @property
    def cam_t(self) -> np.ndarray:
        return self.cam_poses[:, :3, 3]

    def image_path(self, frame: int) -> Path:
        """Image of frame index ``frame`` (0-based position in the sequence):
        ``imageFiles/<sequence>/image_{frame:05d}.jpg``."""
        frame = int(frame)
        if not 0 <= frame < self.n_frames:
            raise IndexError(f"frame {frame} outside 0..{self.n_frames - 1} of {self.name}")
        return image_path(self.dataset_root, self.name, frame)

    def subject(self, index: int) -> Subject:
        if not 0 <= index < len(self.subjects):
            raise DataError(
                self.path,
                "genders",
                f"a subject index in 0..{len(self.subjects) - 1}",
                str(index),
            )
        return self.subjects[index]


def sequence_path(dataset_root: Path, split: str, sequence: str) -> Path:
    return Path(dataset_root) / SEQUENCE_DIR / split / f"{sequence}.pkl"


def image_path(dataset_root: Path, sequence: str, frame: int) -> Path:
    """``<root>/imageFiles/<sequence>/image_<frame:05d>.jpg``."""
    return Path(dataset_root) / IMAGE_DIR / sequence / IMAGE_PATTERN.format(frame=int(frame))


def find_sequences(
    dataset_root: Path, splits: tuple[str, ...] | list[str] | None = None
) -> list[tuple[str, str, Path]]:
    """``(split, name, path)`` of every sequence file under the root, sorted."""
    root = Path(dataset_root)
    if not (root / SEQUENCE_DIR).is_dir():
        raise DataError(root, None, f"a 3DPW root with a {SEQUENCE_DIR}/ folder", "none found")
    wanted = tuple(splits) if splits is not None else SPLITS
    for s in wanted:
        if s not in SPLITS:
            raise DataError(root, None, f"splits among {SPLITS}", repr(s))
    found: list[tuple[str, str, Path]] = []
    for s in wanted:
        folder = root / SEQUENCE_DIR / s
        if folder.is_dir():
            found += [(s, p.stem, p) for p in sorted(folder.glob("*.pkl"))]
    return found


def _normalised_name(text: str) -> str:
    return re.sub(r"[^a-z0-9]", "", text.lower().removesuffix(".pkl"))


def _array(path: Path, key: str, value: Any, shape: tuple[int | None, ...], dtype=np.float64):
    """``value`` as an array of ``shape`` (None: any length), finite where float."""
    try:
        arr = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise DataError(path, key, "a numeric array", type(value).__name__) from exc
    want = "x".join("N" if s is None else str(s) for s in shape)
    if arr.ndim != len(shape) or any(
        s is not None and s != a for s, a in zip(shape, arr.shape, strict=True)
    ):
        raise DataError(path, key, f"an array of shape {want}", "x".join(map(str, arr.shape)))
    if arr.dtype.kind == "f":
        bad = ~np.isfinite(arr)
        if bad.any():
            first = np.argwhere(bad)[0].tolist()
            kind = "NaN" if np.isnan(arr[tuple(first)]) else "infinite"
            raise DataError(path, key, "finite values", f"{kind} at index {first}")
    return arr


def _check_frames(path: Path, key: str, arr: np.ndarray, n_frames: int) -> None:
    if len(arr) != n_frames:
        raise DataError(
            path,
            key,
            f"{n_frames} frames (the length of 'cam_poses')",
            f"{len(arr)} frames",
        )


def _check_intrinsics(path: Path, K: np.ndarray) -> None:
    fx, fy = K[0, 0], K[1, 1]
    if not (fx > 0 and fy > 0):
        raise DataError(path, "cam_intrinsics", "positive focal lengths fx, fy", f"{fx}, {fy}")
    if not np.allclose(K[2], [0.0, 0.0, 1.0], atol=1e-6) or abs(K[1, 0]) > 1e-6:
        raise DataError(
            path,
            "cam_intrinsics",
            "an intrinsics matrix [[fx,s,cx],[0,fy,cy],[0,0,1]]",
            str(K.tolist()),
        )
    if abs(K[0, 1]) > 1e-3 * fx:
        raise DataError(path, "cam_intrinsics", "negligible skew", f"{K[0, 1]}")


def _check_cam_poses(path: Path, poses: np.ndarray, check: np.ndarray) -> None:
    bottom = poses[:, 3, :]
    bad = np.abs(bottom - [0.0, 0.0, 0.0, 1.0]).max(axis=1) > _BOTTOM_ROW_TOL
    if bad.any():
        i = int(np.argmax(bad))
        raise DataError(
            path,
            "cam_poses",
            "4x4 poses with bottom row [0, 0, 0, 1]",
            f"{bottom[i].tolist()} at frame {i}",
        )
    R = poses[:, :3, :3]
    ortho = np.abs(np.einsum("nij,nkj->nik", R, R) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    bad = ((ortho > _ROTATION_TOL) | (np.abs(det - 1.0) > _ROTATION_TOL)) & check
    if bad.any():
        i = int(np.argmax(bad))
        raise DataError(
            path,
            "cam_poses",
            "a rotation in the upper-left 3x3 (R R^T = I, det R = 1)",
            f"|R R^T - I| = {ortho[i]:.3g}, det = {det[i]:.4f} at frame {i}",
        )


def _per_subject(path: Path, raw: dict, key: str, n_subjects: int | None) -> list:
    value = raw[key]
    if isinstance(value, np.ndarray) and key != "genders" and value.dtype != object:
        value = list(value)  # an array stacked over subjects
    if not isinstance(value, (list, tuple)):
        raise DataError(path, key, "a list with one entry per subject", type(value).__name__)
    if n_subjects is not None and len(value) != n_subjects:
        raise DataError(
            path,
            key,
            f"{n_subjects} entries (one per subject, like 'genders')",
            f"{len(value)} entries",
        )
    if not value:
        raise DataError(path, key, "at least one subject", "an empty list")
    return list(value)


def _read_image_size(image: Path) -> tuple[int, int]:
    """(width, height) of the image of frame 0."""
    if not image.is_file():
        raise DataError(image, None, "an image file for the sequence's first frame", "missing")
    img = cv2.imread(str(image), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DataError(image, None, "a readable image (frame 0)", "unreadable")
    return int(img.shape[1]), int(img.shape[0])


def _frame_ids(path: Path, value: Any, n_frames: int) -> np.ndarray:
    """``img_frame_ids`` as int64: one 60 Hz pose index per frame, integers,
    non-negative, non-decreasing."""
    key = "img_frame_ids"
    ids = _array(path, key, value, (None,), dtype=np.float64)
    _check_frames(path, key, ids, n_frames)
    frac = ids != np.round(ids)
    if frac.any():
        i = int(np.argmax(frac))
        raise DataError(path, key, "integer 60 Hz pose indices", f"{float(ids[i])} at frame {i}")
    if (ids < 0).any():
        i = int(np.argmax(ids < 0))
        raise DataError(path, key, "non-negative 60 Hz pose indices", f"{int(ids[i])} at frame {i}")
    down = np.diff(ids) < 0
    if down.any():
        i = int(np.argmax(down)) + 1
        raise DataError(
            path,
            key,
            "non-decreasing 60 Hz pose indices (one per frame, in time order)",
            f"{int(ids[i])} after {int(ids[i - 1])} at frame {i}",
        )
    return ids.astype(np.int64)


def _check_60hz_ids(path: Path, raw: dict, ids: np.ndarray, n_subjects: int) -> None:
    """Every ``img_frame_ids`` value is a row of each subject's 60 Hz arrays, where
    the file has them (the keys are optional here)."""
    top = int(ids.max())
    for key in SUBJECT_60HZ_KEYS:
        if key not in raw:
            continue
        for i, value in enumerate(_per_subject(path, raw, key, n_subjects)):
            shape = np.shape(value)
            if not shape:
                raise DataError(
                    path, f"{key}[{i}]", "an array with one row per 60 Hz sample", "a scalar"
                )
            if top >= shape[0]:
                frame = int(np.argmax(ids >= shape[0]))
                raise DataError(
                    path,
                    "img_frame_ids",
                    f"60 Hz pose indices below {shape[0]} (the rows of '{key}[{i}]')",
                    f"{int(ids[frame])} at frame {frame}",
                )


def load_sequence(
    path: Path,
    split: str | None = None,
    *,
    dataset_root: Path | None = None,
    check_images: bool = True,
) -> Sequence:
    """Read and validate one 3DPW sequence file.

    ``split`` defaults to the file's folder name; ``dataset_root`` to the folder
    above ``sequenceFiles``. ``check_images`` verifies that every frame's image
    exists (the size is always read from the first one).
    """
    path = Path(path)
    if split is None:
        split = path.parent.name
    if split not in SPLITS:
        raise DataError(path, None, f"a sequence file under one of {SPLITS}", f"split {split!r}")
    root = Path(dataset_root) if dataset_root is not None else path.parent.parent.parent
    raw = load_restricted_pickle(path)
    if not isinstance(raw, dict):
        raise DataError(path, None, "a dict of 3DPW keys at the top level", type(raw).__name__)
    for key in (*SEQUENCE_KEYS, *SUBJECT_KEYS):
        if key not in raw:
            raise DataError(path, key, "this key (a 3DPW sequence file)", "missing")

    name_value = raw["sequence"]
    if isinstance(name_value, bytes):
        name_value = name_value.decode("latin1")
    if not isinstance(name_value, str) or _normalised_name(name_value) != _normalised_name(
        path.stem
    ):
        raise DataError(path, "sequence", f"the file's own name {path.stem!r}", repr(name_value))
    name = path.stem

    cam_poses = _array(path, "cam_poses", raw["cam_poses"], (None, 4, 4))
    n = len(cam_poses)
    if n == 0:
        raise DataError(path, "cam_poses", "at least one frame", "0 frames")
    K = _array(path, "cam_intrinsics", raw["cam_intrinsics"], (3, 3))
    _check_intrinsics(path, K)
    img_frame_ids = _frame_ids(path, raw["img_frame_ids"], n)

    genders = _per_subject(path, raw, "genders", None)
    n_subjects = len(genders)
    _check_60hz_ids(path, raw, img_frame_ids, n_subjects)
    per_key = {k: _per_subject(path, raw, k, n_subjects) for k in SUBJECT_KEYS[1:]}
    subjects: list[Subject] = []
    for i in range(n_subjects):

        def arr(key: str, shape: tuple[int | None, ...], dtype=np.float64, *, frames=True, _i=i):
            a = _array(path, f"{key}[{_i}]", per_key[key][_i], shape, dtype)
            if frames:
                _check_frames(path, f"{key}[{_i}]", a, n)
            return a

        poses = arr("poses", (None, 3 * N_JOINTS))
        trans = arr("trans", (None, 3))
        betas_raw = np.asarray(per_key["betas"][i])
        if betas_raw.ndim == 2 and betas_raw.shape[0] == 1:
            betas_raw = betas_raw[0]
        betas = _array(path, f"betas[{i}]", betas_raw, (None,))
        if len(betas) < N_BETAS:
            raise DataError(
                path, f"betas[{i}]", f"at least {N_BETAS} shape values", str(len(betas))
            )
        valid_raw = _array(path, f"campose_valid[{i}]", per_key["campose_valid"][i], (None,))
        _check_frames(path, f"campose_valid[{i}]", valid_raw, n)
        if not np.isin(valid_raw, (0.0, 1.0)).all():
            raise DataError(
                path, f"campose_valid[{i}]", "booleans (or 0/1)", str(np.unique(valid_raw)[:5])
            )
        poses2d = arr("poses2d", (None, 3, N_KEYPOINTS_2D))
        joint_positions = arr("jointPositions", (None, 3 * N_JOINTS))
        gender = normalize_gender(genders[i], source=path, key=f"genders[{i}]")
        subjects.append(
            Subject(
                index=i,
                gender=gender,
                poses=poses,
                trans=trans,
                betas=betas[:N_BETAS].copy(),
                campose_valid=valid_raw.astype(bool),
                poses2d=poses2d,
                joint_positions=joint_positions,
            )
        )

    any_valid = np.any([s.campose_valid for s in subjects], axis=0)
    _check_cam_poses(path, cam_poses, any_valid)

    width, height = _read_image_size(image_path(root, name, 0))
    if not (0 < K[0, 2] < width and 0 < K[1, 2] < height):
        raise DataError(
            path,
            "cam_intrinsics",
            f"a principal point inside the {width}x{height} image",
            f"({K[0, 2]}, {K[1, 2]})",
        )
    if check_images:
        for k in range(n):
            p = image_path(root, name, k)
            if not p.is_file():
                raise DataError(
                    p, None, f"an image file for every frame ({n} in 'cam_poses')", "missing"
                )

    return Sequence(
        name=name,
        split=split,
        path=path,
        dataset_root=root,
        K=K,
        cam_poses=cam_poses,
        img_frame_ids=img_frame_ids,
        width=width,
        height=height,
        subjects=tuple(subjects),
    )
