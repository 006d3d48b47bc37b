"""A video's per-frame ground truth, ``labels.npz``, computed once when the video is made.

The worker writes it next to the frames (the manifest checksums it), so the export only
formats instead of running smplx and decoding every mask; where the file is absent or
was made from other inputs the export computes the labels itself. Its layout and why
the export can trust it: ARCHITECTURE.md, "File formats".
"""

from __future__ import annotations

import io
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import orjson

from farm.errors import DataError
from farm.storage.atomic import atomic_write

LABELS_FILE = "labels.npz"
LABELS_FORMAT = "blanketgen-labels"
#: The layout's version; a file of any other version is refused, naming it.
LABELS_VERSION = 3
N_SMPL = 24
N_H36M = 17
N_OPENPOSE = 18


@dataclass(frozen=True)
class SubjectLabels:
    """One subject's ground truth over a video's frames (rows: the video's frames)."""

    person: int
    gender: str
    betas: np.ndarray  # (10,)
    valid: np.ndarray  # (F,) bool: 3DPW's campose_valid
    labelled: np.ndarray  # (F,) bool: geometry finite, labels computed for this frame
    pose_cam: np.ndarray  # (F, 72) global orientation rotated into the camera frame
    trans_cam: np.ndarray  # (F, 3)
    joints_cam: np.ndarray  # (F, 24, 3) metres, camera frame
    h36m_cam: np.ndarray  # (F, 17, 3)
    joint_2d: np.ndarray  # (F, 18, 3) OpenPose x, y, confidence
    bbox: np.ndarray  # (F, 4) x, y, w, h of the projected mesh; NaN: not in the image
    smpl_pixel: np.ndarray  # (F, 24) int64 flat mask pixel, -1 outside the image
    smpl_occluded: np.ndarray  # (F, 24) bool
    h36m_pixel: np.ndarray  # (F, 17) int64
    h36m_occluded: np.ndarray  # (F, 17) bool
    coverage: np.ndarray  # (F,) fraction of the silhouette under the blanket; NaN: none
    silhouette_area: np.ndarray  # (F,) int64 pixels; -1: not rasterized (coverage 0)
    #: (F,) the 2D check's frame error (:func:`farm.labels.gt_check.frame_errors`): the
    #: projected SMPL joints' distance from 3DPW's detections as a share of the box
    #: size; NaN where the frame is no evidence (not labelled, too few confident
    #: detections, no box).
    gt_error: np.ndarray

    def coverage_at(self, row: int) -> float | None:
        c = float(self.coverage[row])
        return None if np.isnan(c) else c

    def area_at(self, row: int) -> int | None:
        a = int(self.silhouette_area[row])
        return None if a < 0 else a


#: The per-frame fields of a subject, in column order, with their shape after the
#: frame axis and dtype. The file holds them all in one float64 matrix of shape
#: (subjects, frames, columns): every array costs a zip member and a header to read,
#: and a video is read in well under a millisecond this way. Pixel indices, areas and
#: bits are exact in float64; NaN marks "none" for the bounding box and coverage.
COLUMNS: tuple[tuple[str, tuple[int, ...], type], ...] = (
    ("valid", (), np.bool_),
    ("labelled", (), np.bool_),
    ("pose_cam", (72,), np.float64),
    ("trans_cam", (3,), np.float64),
    ("joints_cam", (N_SMPL, 3), np.float64),
    ("h36m_cam", (N_H36M, 3), np.float64),
    ("joint_2d", (N_OPENPOSE, 3), np.float64),
    ("bbox", (4,), np.float64),
    ("smpl_pixel", (N_SMPL,), np.int64),
    ("smpl_occluded", (N_SMPL,), np.bool_),
    ("h36m_pixel", (N_H36M,), np.int64),
    ("h36m_occluded", (N_H36M,), np.bool_),
    ("coverage", (), np.float64),
    ("silhouette_area", (), np.int64),
    ("gt_error", (), np.float64),
)


def _width(tail: tuple[int, ...]) -> int:
    return int(np.prod(tail, dtype=np.int64)) if tail else 1


N_COLUMNS = sum(_width(tail) for _, tail, _ in COLUMNS)
_LAYOUT = [[name, _width(tail)] for name, tail, _ in COLUMNS]


def _pack(s: SubjectLabels, n: int) -> np.ndarray:
    return np.concatenate(
        [np.asarray(getattr(s, name)).reshape(n, _width(tail)) for name, tail, _ in COLUMNS],
        axis=1,
        dtype=np.float64,
    )


def _unpack(matrix: np.ndarray, n: int) -> dict[str, np.ndarray]:
    out, col = {}, 0
    for name, tail, dtype in COLUMNS:
        w = _width(tail)
        block = matrix[:, col : col + w].reshape((n, *tail))
        out[name] = block if dtype is np.float64 else block.astype(dtype)
        col += w
    return out


@dataclass(frozen=True)
class VideoLabels:
    """``labels.npz``: the camera the labels were computed with and every subject's."""

    frames: tuple[int, ...]
    source_frames: tuple[int, ...]  # 3DPW image of each frame: k is image_{k:05d}.jpg (= frames)
    image_size: tuple[int, int]  # (width, height) of the frames
    mask_shape: tuple[int, int]  # (height, width) of the masks
    focal: tuple[float, float]
    princpt: tuple[float, float]
    inputs: str  # digest of the sequence file, SMPL models and H36M regressor
    subjects: tuple[SubjectLabels, ...]

    def subject(self, person: int) -> SubjectLabels | None:
        for s in self.subjects:
            if s.person == person:
                return s
        return None

    def to_bytes(self) -> bytes:
        n = len(self.frames)
        header = {
            "format": LABELS_FORMAT,
            "version": LABELS_VERSION,
            "frames": [int(f) for f in self.frames],
            "source_frames": [int(f) for f in self.source_frames],
            "image_size": [int(v) for v in self.image_size],
            "mask_shape": [int(v) for v in self.mask_shape],
            "focal": [float(v) for v in self.focal],
            "princpt": [float(v) for v in self.princpt],
            "inputs": self.inputs,
            "columns": _LAYOUT,
            "subjects": [
                {
                    "person": int(s.person),
                    "gender": s.gender,
                    "betas": [float(b) for b in np.asarray(s.betas)[:10]],
                }
                for s in self.subjects
            ],
        }
        matrix = (
            np.stack([_pack(s, n) for s in self.subjects])
            if self.subjects
            else np.zeros((0, n, N_COLUMNS))
        )
        buf = io.BytesIO()
        np.savez(  # uncompressed: read back in well under a millisecond
            buf, header=np.frombuffer(orjson.dumps(header), dtype=np.uint8), subjects=matrix
        )
        return buf.getvalue()


def write_labels(folder: Path, labels: VideoLabels) -> Path:
    return atomic_write(Path(folder) / LABELS_FILE, labels.to_bytes())


def _array(path: Path, npz: np.lib.npyio.NpzFile, key: str, kind: str) -> np.ndarray:
    """Array ``key`` of kind ``kind`` (numpy dtype kind); a DataError names it."""
    if key not in npz.files:
        raise DataError(path, key, "present")
    try:
        a = npz[key]
    except ValueError as exc:  # an object array (pickle) is refused by allow_pickle=False
        raise DataError(path, key, "a numeric array", str(exc)) from None
    if a.dtype.kind != kind:
        raise DataError(path, key, f"a {'float' if kind == 'f' else 'byte'} array", str(a.dtype))
    return a


def read_labels(folder: Path) -> VideoLabels | None:
    """The video's ``labels.npz``, None when it has none (the worker could not label
    it); a file of another :data:`LABELS_VERSION`, or any other damage, raises a
    :class:`DataError` that names the field."""
    path = Path(folder) / LABELS_FILE
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise DataError(path, None, "a video's label file (.npz)", str(exc)) from None
    return parse_labels(data, path)


def parse_labels(data: bytes, path: Path) -> VideoLabels:
    """A ``labels.npz`` from its bytes (read from a folder or an object store);
    ``path`` names it in errors."""
    try:
        npz = np.load(io.BytesIO(data), allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise DataError(path, None, "a video's label file (.npz)", str(exc)) from None
    with npz:
        try:
            header = orjson.loads(_array(path, npz, "header", "u").tobytes())
        except orjson.JSONDecodeError as exc:
            raise DataError(path, "header", "a JSON header", str(exc)) from None
        matrix = _array(path, npz, "subjects", "f")
    if not isinstance(header, dict) or header.get("format") != LABELS_FORMAT:
        raise DataError(path, "header.format", repr(LABELS_FORMAT))
    if header.get("version") != LABELS_VERSION:
        raise DataError(
            path, "header.version", f"labels version {LABELS_VERSION}", repr(header.get("version"))
        )
    if header.get("columns") != _LAYOUT:
        raise DataError(
            path, "header.columns", f"the columns {_LAYOUT}", repr(header.get("columns"))
        )
    try:
        frames = tuple(int(f) for f in header["frames"])
        source_frames = tuple(int(f) for f in header["source_frames"])
        image_size = tuple(int(v) for v in header["image_size"])
        mask_shape = tuple(int(v) for v in header["mask_shape"])
        focal = tuple(float(v) for v in header["focal"])
        princpt = tuple(float(v) for v in header["princpt"])
        inputs = str(header["inputs"])
        people = [
            (int(s["person"]), str(s["gender"]), np.asarray(s["betas"], dtype=np.float64))
            for s in header["subjects"]
        ]
    except KeyError as exc:
        raise DataError(path, f"header.{exc.args[0]}", "present") from None
    except (TypeError, ValueError) as exc:
        what = "numbers in frames, image_size, mask_shape, focal, princpt, subjects[].betas"
        raise DataError(path, "header", what, str(exc)) from None
    for key, v in (("image_size", image_size), ("mask_shape", mask_shape), ("focal", focal),
                   ("princpt", princpt)):  # fmt: skip
        if len(v) != 2:
            raise DataError(path, f"header.{key}", "two numbers", f"{len(v)}")
    n = len(frames)
    if source_frames != frames:
        raise DataError(
            path,
            "header.source_frames",
            "the video's frame numbers (frame k is image_{k:05d}.jpg)",
            str(list(source_frames)),
        )
    shape = (len(people), n, N_COLUMNS)
    if matrix.shape != shape:
        raise DataError(
            path, "subjects", f"shape {shape} (subjects, frames, columns)", f"{matrix.shape}"
        )
    subjects = []
    for k, (person, gender, betas) in enumerate(people):
        if betas.shape != (10,):
            raise DataError(path, f"header.subjects[{k}].betas", "10 numbers", str(betas.shape))
        fields = _unpack(matrix[k], n)
        subjects.append(SubjectLabels(person=person, gender=gender, betas=betas, **fields))
    return VideoLabels(
        frames=frames,
        source_frames=source_frames,
        image_size=image_size,  # type: ignore[arg-type]
        mask_shape=mask_shape,  # type: ignore[arg-type]
        focal=focal,  # type: ignore[arg-type]
        princpt=princpt,  # type: ignore[arg-type]
        inputs=inputs,
        subjects=tuple(subjects),
    )
