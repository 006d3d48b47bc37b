"""Per-job inputs for the Blender process: the subject's body per frame and the camera,
with the paper's positioning convention applied once, in numpy (ARCHITECTURE.md,
"Job inputs").
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO

import cv2
import numpy as np

if TYPE_CHECKING:
    from farm.contract import JobSpec

INPUTS_FILE = "inputs.npz"


@dataclass(frozen=True)
class JobInputs:
    """One subject's track from the job's start frame to the end of the sequence."""

    frames: np.ndarray  # (F,) int64 source frame numbers
    valid: np.ndarray  # (F,) bool: camera pose valid for this subject
    vertices: np.ndarray  # (F, V, 3) float32, body fixed at the origin
    joints: np.ndarray  # (F, 24, 3) float32, same frame as vertices
    faces: np.ndarray  # (T, 3) int32
    cam_R: np.ndarray  # (F, 3, 3) float64 world-to-camera rotation (OpenCV axes)
    cam_t: np.ndarray  # (F, 3) float64 world-to-camera translation
    K: np.ndarray  # (3, 3) float64
    width: int
    height: int
    image_paths: tuple[str, ...]  # (F,) source frame images
    gender: str  # 'neutral' | 'male' | 'female'
    #: (S, F, V, 3) float32: the sequence's other subjects (S may be 0), same frame as
    #: ``vertices`` (world body minus this subject's root of each frame).
    others: np.ndarray | None = None
    #: (S, F) bool: each other subject's campose_valid (its body matches the image).
    others_valid: np.ndarray | None = None
    #: (S,) int64: the other subjects' indices in the sequence.
    other_subjects: np.ndarray | None = None
    #: (V,) int8: each body vertex's joint of largest skinning weight (the body model's
    #: ``weights``), which tells a limb's vertices (farm.scene.body_parts); None in a
    #: file from before it was kept: no limb can then lie on top of the blanket.
    vertex_joint: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.frames)
        for name in ("valid", "vertices", "joints", "cam_R", "cam_t"):
            if len(getattr(self, name)) != n:
                raise ValueError(
                    f"JobInputs.{name} has {len(getattr(self, name))} rows, expected {n}"
                )
        if len(self.image_paths) != n:
            raise ValueError(
                f"JobInputs.image_paths has {len(self.image_paths)} rows, expected {n}"
            )
        v = self.vertices.shape[1] if self.vertices.ndim == 3 else 0
        others = self.others
        if others is None:
            others = np.zeros((0, n, v, 3), np.float32)
        others = np.asarray(others)
        s = len(others)
        if others.ndim != 4 or others.shape[1:] != (n, v, 3):
            raise ValueError(
                f"JobInputs.others has shape {others.shape}, expected ({s}, {n}, {v}, 3)"
            )
        valid = np.ones((s, n), bool) if self.others_valid is None else self.others_valid
        if np.shape(valid) != (s, n):
            raise ValueError(
                f"JobInputs.others_valid has shape {np.shape(valid)}, expected ({s}, {n})"
            )
        ids = np.arange(s, dtype=np.int64) if self.other_subjects is None else self.other_subjects
        if np.shape(ids) != (s,):
            raise ValueError(f"JobInputs.other_subjects has shape {np.shape(ids)}, expected ({s},)")
        object.__setattr__(self, "others", others)
        object.__setattr__(self, "others_valid", np.asarray(valid, bool))
        object.__setattr__(self, "other_subjects", np.asarray(ids, np.int64))
        if self.vertex_joint is not None and np.shape(self.vertex_joint) != (v,):
            raise ValueError(
                f"JobInputs.vertex_joint has shape {np.shape(self.vertex_joint)}, expected ({v},)"
            )

    @property
    def n_frames(self) -> int:
        return len(self.frames)

    def head(self, n: int) -> JobInputs:
        """The inputs of the first ``n`` frames only (a render of a cloth track needs the
        bodies and cameras of the frames the track holds, not the rest of the sequence)."""
        assert self.others is not None and self.others_valid is not None  # __post_init__
        return JobInputs(
            frames=self.frames[:n],
            valid=self.valid[:n],
            vertices=self.vertices[:n],
            joints=self.joints[:n],
            faces=self.faces,
            cam_R=self.cam_R[:n],
            cam_t=self.cam_t[:n],
            K=self.K,
            width=self.width,
            height=self.height,
            image_paths=self.image_paths[:n],
            gender=self.gender,
            others=self.others[:, :n],
            others_valid=self.others_valid[:, :n],
            other_subjects=self.other_subjects,
            vertex_joint=self.vertex_joint,
        )

    def to_bytes(self) -> bytes:
        """The :meth:`save` file's bytes, for a container of its own (a cloth track)."""
        buf = io.BytesIO()
        self._write(buf)
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> JobInputs:
        """:meth:`to_bytes`'s inverse (``ValueError``/``KeyError`` if they are not)."""
        return cls.load(io.BytesIO(data))

    def save(self, path: Path) -> None:
        """Write the arrays to ``path`` (via a temporary file, so a reader never sees half
        a file). A failed write removes what it wrote: on a full disk the partial file
        would take the space the job's ``result.json`` still needs."""
        tmp = path.with_name(path.name + ".tmp.npz")
        try:
            self._write(tmp)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        tmp.replace(path)

    def _write(self, tmp: Path | BinaryIO) -> None:
        optional = {} if self.vertex_joint is None else {"vertex_joint": self.vertex_joint}
        np.savez(
            tmp,
            **optional,
            frames=self.frames,
            valid=self.valid,
            vertices=self.vertices,
            joints=self.joints,
            faces=self.faces,
            cam_R=self.cam_R,
            cam_t=self.cam_t,
            K=self.K,
            size=np.array([self.width, self.height]),
            image_paths=np.array(self.image_paths, dtype=str),
            gender=np.array(self.gender),
            others=self.others,
            others_valid=self.others_valid,
            other_subjects=self.other_subjects,
        )

    @classmethod
    def load(cls, path: Path | BinaryIO) -> JobInputs:
        """Read :meth:`save`'s file; one written before ``others`` or ``vertex_joint``
        existed has none."""
        optional = ("others", "others_valid", "other_subjects", "vertex_joint")
        with np.load(path, allow_pickle=False) as z:
            extra = {k: z[k] for k in optional if k in z.files}
            return cls(
                frames=z["frames"],
                valid=z["valid"],
                vertices=z["vertices"],
                joints=z["joints"],
                faces=z["faces"],
                cam_R=z["cam_R"],
                cam_t=z["cam_t"],
                K=z["K"],
                width=int(z["size"][0]),
                height=int(z["size"][1]),
                image_paths=tuple(str(p) for p in z["image_paths"]),
                gender=str(z["gender"]),
                **extra,
            )


def output_frame_count(spec: JobSpec, inputs: JobInputs) -> int:
    """Output frames of the video: the track from the start frame, cut at the limit."""
    n = inputs.n_frames
    return n if spec.frame_limit is None else min(n, spec.frame_limit)


def check_source_images(inputs: JobInputs, n_frames: int) -> None:
    """Decode the source images of the first ``n_frames`` frames of the track: the ones
    the job will render and composite onto.

    Each must exist and decode (``cv2.imread`` returns None for a truncated header, a
    file of the wrong format or random bytes); the first that does not is a
    :class:`~farm.errors.DataError` naming the file and the frame. Checked before Blender
    starts, so a bad image fails the job in seconds as bad input instead of after the
    simulation and render, in compositing. Only these frames: a damaged image elsewhere
    in the sequence does not concern this job (another job, whose frames include it,
    fails on it). Decoded at an eighth of the size: the decoder still reads the whole
    stream, for a fraction of the time and memory of a full-size image.
    """
    from farm.errors import DataError

    for k in range(min(n_frames, inputs.n_frames)):
        path = Path(inputs.image_paths[k])
        frame = int(inputs.frames[k])
        if not path.is_file():
            raise DataError(path, None, f"the source image of frame {frame}", "missing")
        if cv2.imread(str(path), cv2.IMREAD_REDUCED_GRAYSCALE_8) is None:
            raise DataError(
                path, None, f"a readable image (the source image of frame {frame})", "unreadable"
            )


def prepare_job_inputs(
    spec: JobSpec, *, neutral_fallback: bool = False, check_images: bool = True
) -> JobInputs:
    """The job's subject track from ``spec.start_frame`` to the end of the sequence.

    Loads ``<dataset_root>/sequenceFiles/<split>/<sequence>.pkl`` with the validating
    reader, picks the SMPL model of the subject's gender from ``spec.smpl_dir`` (the
    neutral one only with ``neutral_fallback``), evaluates the bodies with smplx and
    applies the positioning convention above: vertices and joints shifted so the root
    joint is at the origin, cameras moved by ``t' = R c + t``. Bodies are computed in
    float64 and stored as float32 only after the shift, so the projection through
    ``(R, t')`` matches the world-space body through the original camera to well
    below a thousandth of a pixel. The other subjects of the sequence (``others``) are
    evaluated the same way with their own gender's model and shifted by this subject's
    root, so they keep their place relative to it and to the camera.

    Only the images of the frames the job will render (from the start frame, at most
    ``spec.frame_limit``) are checked, and decoded (:func:`check_source_images`), with
    ``check_images``; of the others only frame 0's is read, for the image size.

    Raises :class:`~farm.errors.DataError` for a malformed sequence or model, a
    subject index or start frame outside the sequence, a missing or unreadable image.
    """
    import torch

    from farm.dataset.body import BodyModel
    from farm.dataset.threedpw import load_sequence, sequence_path
    from farm.errors import DataError
    from farm.scene.body_parts import vertex_joints

    path = sequence_path(spec.dataset_root, spec.split, spec.sequence)
    if not path.is_file():
        raise DataError(path, None, f"the sequence file of {spec.split}/{spec.sequence}", "missing")
    # Not every frame's image: a job over frames 0-5 must not fail on a missing frame 25.
    seq = load_sequence(path, spec.split, dataset_root=spec.dataset_root, check_images=False)
    if not 0 <= spec.subject < len(seq.subjects):
        raise DataError(
            path,
            "subject",
            f"a subject index in 0..{len(seq.subjects) - 1} ({len(seq.subjects)} in 'genders')",
            str(spec.subject),
        )
    if not 0 <= spec.start_frame < seq.n_frames:
        raise DataError(
            path,
            "start_frame",
            f"a start frame in 0..{seq.n_frames - 1} ({seq.n_frames} frames in 'cam_poses')",
            str(spec.start_frame),
        )
    subject = seq.subjects[spec.subject]
    base = BodyModel.from_dir(spec.smpl_dir, subject.gender, neutral_fallback=neutral_fallback)
    model = BodyModel(base.model, base.gender, dtype=torch.float64)
    frames = np.arange(spec.start_frame, seq.n_frames, dtype=np.int64)
    body = model.forward(subject.poses[frames], subject.betas)  # posed about the rest root
    root_rest = model.rest_joints(subject.betas)[0]  # J0(betas)
    # World root c = J0(betas) + trans; world body = posed + trans, so body - c = posed - J0.
    centre = root_rest + subject.trans[frames]
    R = seq.cam_R[frames].astype(np.float64)
    t = seq.cam_t[frames].astype(np.float64)
    t_shifted = np.einsum("nij,nj->ni", R, centre) + t
    vertices = (body.vertices.astype(np.float64) - root_rest).astype(np.float32)
    joints = (body.joints.astype(np.float64) - root_rest).astype(np.float32)
    ids = [i for i in range(len(seq.subjects)) if i != spec.subject]
    others = np.zeros((len(ids), len(frames), vertices.shape[1], 3), np.float32)
    others_valid = np.zeros((len(ids), len(frames)), bool)
    for row, i in enumerate(ids):
        other = seq.subjects[i]
        base_o = BodyModel.from_dir(spec.smpl_dir, other.gender, neutral_fallback=neutral_fallback)
        model_o = BodyModel(base_o.model, base_o.gender, dtype=torch.float64)
        world = model_o.forward(other.poses[frames], other.betas, other.trans[frames]).vertices
        others[row] = (world.astype(np.float64) - centre[:, None, :]).astype(np.float32)
        others_valid[row] = other.campose_valid[frames]
    inputs = JobInputs(
        frames=frames,
        valid=subject.campose_valid[frames].astype(bool),
        vertices=vertices,
        joints=joints,
        faces=model.faces.astype(np.int32),
        cam_R=R,
        cam_t=t_shifted,
        K=seq.K.astype(np.float64),
        width=seq.width,
        height=seq.height,
        image_paths=tuple(str(seq.image_path(int(f))) for f in frames),
        gender=model.gender,
        others=others,
        others_valid=others_valid,
        other_subjects=np.array(ids, dtype=np.int64),
        vertex_joint=vertex_joints(base.model.weights),
    )
    if check_images:
        check_source_images(inputs, output_frame_count(spec, inputs))
    return inputs
