"""The ground-truth inputs of an export: 3DPW sequences, SMPL models, H36M regressor.

:class:`GroundTruthInputs` loads each file once per export and names the inputs two ways: by
sizes and times (:meth:`GroundTruthInputs.input_key`, cheap, for the writer's "did anything
change" digest) and by content (:meth:`GroundTruthInputs.geometry_digest`, comparable across
machines, for trusting a video's ``labels.npz``). :func:`subject_frames` evaluates
every subject of a sequence over a video's frames in the camera frame with smplx,
exactly as the worker does when it writes the labels (:mod:`farm.labels.labels_file`).
"""

from __future__ import annotations

import contextlib
import hashlib
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from farm.dataset.body import BodyModel
from farm.dataset.smpl_model import find_smpl_model
from farm.dataset.threedpw import Sequence, load_sequence, sequence_path
from farm.errors import DataError
from farm.labels import camera
from farm.storage.finished_videos import VideoFolder
from farm.storage.layout import sha256_file

H36M_REGRESSOR = "J_regressor_h36m.npy"
GENDERS = ("male", "female", "neutral")
_bodies_allowed = True


class BodiesNotHere(Exception):  # noqa: N818 - a signal, not a failure
    """This process may not evaluate SMPL bodies: an export worker process, forked, in
    which torch's thread pools are not safe (:mod:`farm.export.builder`). The video
    is built again in the main process."""


def forbid_bodies() -> None:
    """Make :func:`subject_frames` raise :class:`BodiesNotHere` in this process."""
    global _bodies_allowed
    _bodies_allowed = False


def stat_key(path: Path) -> str:
    """A file's path, size and modification time: changes whenever the file does."""
    try:
        st = path.stat()
    except OSError:
        return f"{path}:missing"
    return f"{path}:{st.st_size}:{st.st_mtime_ns}"


def short_digest(*parts: str) -> str:
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:20]


class GroundTruthInputs:
    """Sequences, body models and the H36M regressor, loaded once and cached.

    ``dataset_root`` / ``smpl_dir`` override the paths in the job specs (a farm that
    ran on other machines recorded their paths, not this one's).
    """

    def __init__(self, dataset_root: Path | None = None, smpl_dir: Path | None = None):
        self.dataset_root = Path(dataset_root) if dataset_root else None
        self.smpl_dir = Path(smpl_dir) if smpl_dir else None
        self._sequences: OrderedDict[Path, Sequence] = OrderedDict()
        self._models: dict[tuple[Path, str], BodyModel] = {}
        self._h36m: dict[Path, np.ndarray] = {}
        self._file_sha: dict[str, str] = {}
        self._geometry_digests: dict[str, str] = {}

    def __getstate__(self) -> dict:
        """Sent to an export's spawned workers without its caches (they load their own)."""
        return {"dataset_root": self.dataset_root, "smpl_dir": self.smpl_dir}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["dataset_root"], state["smpl_dir"])

    def roots(self, entry: VideoFolder) -> tuple[Path, Path]:
        """The 3DPW root and SMPL folder of the video: given here, or its run's
        recorded roots (``.farm/runs/<run>/roots.json`` of its output root)."""
        dataset = self.dataset_root or (Path(entry.dataset_root) if entry.dataset_root else None)
        smpl = self.smpl_dir or (Path(entry.smpl_dir) if entry.smpl_dir else None)
        if dataset is None or smpl is None:
            raise DataError(
                entry.path / "meta.json",
                "spec.dataset_root",
                "its run's recorded roots (.farm/runs/<run>/roots.json in the output"
                " root), or the roots given here (farm export --dataset-root, --smpl)",
                "none",
            )
        return dataset, smpl

    def sequence_file(self, entry: VideoFolder) -> Path:
        return sequence_path(self.roots(entry)[0], entry.split, entry.sequence)

    def sequence(self, entry: VideoFolder) -> Sequence:
        path = self.sequence_file(entry)
        seq = self._sequences.get(path)
        if seq is None:
            seq = load_sequence(
                path, entry.split, dataset_root=self.roots(entry)[0], check_images=False
            )
            self._sequences[path] = seq
            while len(self._sequences) > 2:  # videos arrive sorted by sequence
                self._sequences.popitem(last=False)
        return seq

    def model(self, entry: VideoFolder, gender: str) -> BodyModel:
        if not _bodies_allowed:
            raise BodiesNotHere(entry.key)
        smpl_dir = self.roots(entry)[1]
        key = (smpl_dir, gender)
        if key not in self._models:
            # float64: in float32 smplx's sums change with torch's thread count (by
            # 2e-7 m, enough to flip the sixth decimal the JSON keeps), and the ground
            # truth must not depend on which machine or process computed it.
            self._models[key] = BodyModel.from_dir(smpl_dir, gender, dtype=torch.float64)
        return self._models[key]

    def h36m_regressor(self, entry: VideoFolder) -> np.ndarray:
        smpl_dir = self.roots(entry)[1]
        if smpl_dir not in self._h36m:
            path = smpl_dir / H36M_REGRESSOR
            if not path.is_file():
                raise DataError(
                    path,
                    None,
                    "the H36M joint regressor next to the SMPL models (shipped with SPIN / HybrIK"
                    " data) for the export's h36m_joints",
                    "missing",
                )
            reg = np.load(path, allow_pickle=False)
            if reg.ndim != 2 or reg.shape[0] != 17 or not np.isfinite(reg).all():
                raise DataError(path, None, "a finite 17 x V regressor", f"shape {reg.shape}")
            self._h36m[smpl_dir] = reg.astype(np.float64)
        return self._h36m[smpl_dir]

    def _model_files(self, smpl_dir: Path) -> list[Path]:
        files = []
        for gender in GENDERS:
            with contextlib.suppress(DataError):
                files.append(find_smpl_model(smpl_dir, gender))
        return files

    def input_key(self, entry: VideoFolder) -> str:
        """Sizes and times of every file the computed records depend on."""
        smpl_dir = self.roots(entry)[1]
        parts = [stat_key(self.sequence_file(entry)), stat_key(smpl_dir / H36M_REGRESSOR)]
        for gender in GENDERS:
            try:
                parts.append(stat_key(find_smpl_model(smpl_dir, gender)))
            except DataError:
                parts.append(f"{smpl_dir}:{gender}:missing")
        return "|".join(parts)

    def _sha(self, path: Path) -> str:
        """sha256 of a file's content, hashed once per export (cached by size and time):
        the SMPL models are tens of megabytes and shared by every sequence."""
        key = stat_key(path)
        if key not in self._file_sha:
            self._file_sha[key] = sha256_file(path) if path.is_file() else "missing"
        return self._file_sha[key]

    def geometry_digest(self, entry: VideoFolder) -> str:
        """Digest of the *content* of the files the bodies come from (sequence file,
        SMPL models, H36M regressor), comparable across machines."""
        key = self.input_key(entry)
        if key not in self._geometry_digests:
            smpl_dir = self.roots(entry)[1]
            paths = [self.sequence_file(entry), smpl_dir / H36M_REGRESSOR]
            paths += self._model_files(smpl_dir)
            self._geometry_digests[key] = short_digest(*(f"{p.name}:{self._sha(p)}" for p in paths))
        return self._geometry_digests[key]


def frame_indices(seq: Sequence, entry: VideoFolder) -> np.ndarray:
    """Positions in the sequence of the video's frames.

    A job's frame numbers are positions in the sequence (``prepare_job_inputs`` tracks
    ``range(start_frame, n_frames)``); in 3DPW they equal the image numbers.
    """
    idx = np.asarray(entry.frames, dtype=np.int64)
    bad = idx[(idx < 0) | (idx >= seq.n_frames)]
    if len(bad):
        raise DataError(
            seq.path,
            "cam_poses",
            f"the frames of video {entry.video}",
            f"frames {bad[:5].tolist()} absent",
        )
    return idx


@dataclass(frozen=True)
class SubjectFrames:
    """One subject's camera-frame body over a video's frames (rows: the video's frames)."""

    person: int
    gender: str
    valid: np.ndarray  # (F,) campose_valid
    betas: np.ndarray  # (10,)
    pose_cam: np.ndarray  # (F, 72)
    trans_cam: np.ndarray  # (F, 3)
    joints_cam: np.ndarray  # (F, 24, 3)
    vertices_cam: np.ndarray  # (F, V, 3)
    h36m_cam: np.ndarray  # (F, 17, 3)
    joint_2d: np.ndarray  # (F, 18, 3)


def subject_frames(
    dataset: GroundTruthInputs, entry: VideoFolder, seq: Sequence, idx: np.ndarray
) -> list[SubjectFrames]:
    """Every subject of the sequence over the video's frames, in the camera frame."""
    if not _bodies_allowed:
        raise BodiesNotHere(entry.key)
    out = []
    R = seq.cam_R[idx]
    t = seq.cam_t[idx]
    reg = dataset.h36m_regressor(entry)
    for subj in seq.subjects:
        model = dataset.model(entry, subj.gender)
        bodies = model.forward(subj.poses[idx], subj.betas, subj.trans[idx])
        verts = camera.to_camera(bodies.vertices.astype(np.float64), R, t)
        if reg.shape[1] != verts.shape[1]:
            raise DataError(
                dataset.roots(entry)[1] / H36M_REGRESSOR,
                None,
                f"a regressor over the model's {verts.shape[1]} vertices",
                f"{reg.shape[1]} columns",
            )
        cam = camera.camera_frame_smpl(subj.poses[idx], subj.trans[idx], bodies.joints[:, 0], R, t)
        out.append(
            SubjectFrames(
                person=subj.index,
                gender=subj.gender,
                valid=subj.campose_valid[idx],
                betas=subj.betas[:10],
                pose_cam=cam.pose,
                trans_cam=cam.trans,
                joints_cam=camera.to_camera(bodies.joints.astype(np.float64), R, t),
                vertices_cam=verts,
                h36m_cam=np.einsum("jv,fvc->fjc", reg, verts),
                joint_2d=np.swapaxes(subj.poses2d[idx], 1, 2),
            )
        )
    return out
