"""A video's ground truth (:class:`farm.labels.labels_file.VideoLabels`): computed, or read back.

:func:`compute_video_labels` evaluates every subject of the sequence over the video's
frames with smplx, projects it, reads each frame's blanket mask and derives the
bounding boxes and occlusion labels. The worker calls it once when it makes the video
and stores the result as ``labels.npz``; the export calls it only for a video whose
file is absent or was made from other inputs (:func:`reference_labels`).

:class:`JointLabeler` labels joints that come from elsewhere (a user's HybrIK JSON):
where they fall on the same mask pixels as the reference's joints, the reference's
bits are theirs; elsewhere the frame's mask is read.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from farm.errors import DataError
from farm.labels import camera, gt_check
from farm.labels.ground_truth import GroundTruthInputs, SubjectFrames, frame_indices, subject_frames
from farm.labels.labels_file import (
    N_H36M,
    N_SMPL,
    SubjectLabels,
    VideoLabels,
    read_labels,
)
from farm.labels.occlusion import (
    OcclusionLabels,
    blanket_coverage,
    joint_occlusion,
    joint_pixels,
    read_mask,
    visibility_at,
)
from farm.storage.finished_videos import VideoFolder

#: Intrinsics (pixels) closer than this to the ground truth's count as the same camera.
CAMERA_ATOL_PX = 1e-3


def compute_video_labels(dataset: GroundTruthInputs, entry: VideoFolder) -> VideoLabels:
    """Every subject's geometry and labels in every frame of a video, from its masks
    (what the worker writes as ``labels.npz``).

    A subject whose body is not finite in a frame is not labelled there and has no
    bounding box (the export writes no annotation for it). Every subject's
    ``gt_error`` is the 2D check of its ground truth against 3DPW's detections
    (:func:`farm.labels.gt_check.frame_errors`) on the same projected joints as the
    labels; NaN where the frame is not labelled or is no evidence.
    """
    seq = dataset.sequence(entry)
    idx = frame_indices(seq, entry)
    subjects = subject_frames(dataset, entry, seq, idx)
    faces = dataset.model(entry, seq.subjects[0].gender).faces
    focal = np.array([seq.K[0, 0], seq.K[1, 1]])
    princpt = np.array([seq.K[0, 2], seq.K[1, 2]])
    size = (seq.width, seq.height)
    n = len(entry.frames)
    cols = {
        s.person: {
            "labelled": np.zeros(n, bool),
            "bbox": np.full((n, 4), np.nan),
            "smpl_pixel": np.full((n, N_SMPL), -1, np.int64),
            "smpl_occluded": np.zeros((n, N_SMPL), bool),
            "h36m_pixel": np.full((n, N_H36M), -1, np.int64),
            "h36m_occluded": np.zeros((n, N_H36M), bool),
            "coverage": np.full(n, np.nan),
            "silhouette_area": np.full(n, -1, np.int64),
        }
        for s in subjects
    }
    # Projected SMPL joints per subject for the 2D check (NaN: not labelled, or a joint
    # behind the camera, whose pixel means nothing).
    joints_uv = {s.person: np.full((n, N_SMPL, 2), np.nan) for s in subjects}
    mask_shape: tuple[int, int] | None = None
    for row in range(n):
        path = entry.path / entry.masks[row]
        blanket = read_mask(path)
        if mask_shape is None:
            mask_shape = (int(blanket.shape[0]), int(blanket.shape[1]))
        elif blanket.shape != mask_shape:
            raise DataError(
                path, None, f"a mask of {mask_shape} like the video's first", str(blanket.shape)
            )
        flat = blanket.ravel()
        for s in subjects:
            if not (
                np.isfinite(s.joints_cam[row]).all()
                and np.isfinite(s.h36m_cam[row]).all()
                and np.isfinite(s.vertices_cam[row]).all()
            ):
                continue
            c = cols[s.person]
            v_img = camera.cam_to_pixels(s.vertices_cam[row], focal, princpt)
            bbox = camera.bbox_xywh(v_img[v_img[:, 2] > 0, :2], seq.width, seq.height)
            if bbox is not None:
                c["bbox"][row] = bbox
            j_img = camera.cam_to_pixels(s.joints_cam[row], focal, princpt)
            joints_uv[s.person][row] = np.where(j_img[:, 2:3] > 0, j_img[:, :2], np.nan)
            h_img = camera.cam_to_pixels(s.h36m_cam[row], focal, princpt)
            sp = joint_pixels(j_img[:, :2], j_img[:, 2], blanket.shape, size)
            hp = joint_pixels(h_img[:, :2], h_img[:, 2], blanket.shape, size)
            cov = blanket_coverage(v_img[:, :2], v_img[:, 2], faces, blanket, size)
            c["labelled"][row] = True
            c["smpl_pixel"][row] = sp
            c["smpl_occluded"][row] = visibility_at(sp, flat).occluded
            c["h36m_pixel"][row] = hp
            c["h36m_occluded"][row] = visibility_at(hp, flat).occluded
            c["coverage"][row] = float(cov.fraction)
            c["silhouette_area"][row] = -1 if cov.silhouette_px is None else cov.silhouette_px
    return VideoLabels(
        frames=tuple(entry.frames),
        source_frames=tuple(int(f) for f in idx),  # frame k is 3DPW's image_{k:05d}.jpg
        image_size=size,
        mask_shape=mask_shape or (0, 0),
        focal=(float(focal[0]), float(focal[1])),
        princpt=(float(princpt[0]), float(princpt[1])),
        inputs=dataset.geometry_digest(entry),
        subjects=tuple(
            SubjectLabels(
                person=s.person,
                gender=s.gender,
                betas=np.asarray(s.betas, dtype=np.float64)[:10],
                valid=np.asarray(s.valid, dtype=bool),
                pose_cam=s.pose_cam,
                trans_cam=s.trans_cam,
                joints_cam=s.joints_cam,
                h36m_cam=s.h36m_cam,
                joint_2d=np.asarray(s.joint_2d, dtype=np.float64),
                gt_error=_gt_error(s.joint_2d, joints_uv[s.person], cols[s.person]),
                **cols[s.person],
            )
            for s in subjects
        ),
    )


def _gt_error(
    joint_2d: np.ndarray, joints_uv: np.ndarray, cols: dict[str, np.ndarray]
) -> np.ndarray:
    """One subject's per-frame 2D check error, NaN wherever it is not labelled."""
    err = gt_check.frame_errors(joint_2d, joints_uv, cols["bbox"])
    return np.where(cols["labelled"], err, np.nan)


@dataclass(frozen=True)
class Reference:
    """The labels an export builds on for one video, and how far they can be trusted."""

    labels: VideoLabels | None
    #: Geometry and coverage are those of the current sequence files and models.
    geometry_current: bool
    #: The labels are the video's labels.npz (not computed now).
    from_file: bool
    #: Why there is no current geometry ("" when there is).
    why: str = ""


def reference_labels(
    dataset: GroundTruthInputs, entry: VideoFolder, *, use_file: bool = True, strict: bool = False
) -> Reference:
    """The video's ``labels.npz`` when it was made from the current inputs; else labels
    computed now (smplx and the masks); else, when the sequence files or models cannot
    be read here, the file for its joint bits alone, or nothing (``strict``: raise the
    DataError instead)."""
    stored = read_labels(entry.path) if use_file else None
    if stored is not None and stored.frames != tuple(entry.frames):
        stored = None  # not this video's frames: ignore it
    try:
        digest = dataset.geometry_digest(entry)
        if stored is not None and stored.inputs == digest:
            return Reference(stored, True, True)
        return Reference(compute_video_labels(dataset, entry), True, False)
    except (DataError, OSError) as exc:
        if strict:
            raise
        return Reference(stored, False, stored is not None, str(exc))


class JointLabeler:
    """Occlusion labels of one video's annotations whose joints come from elsewhere.

    ``mesh`` gives the bodies' vertices and faces (smplx, evaluated on first use) for a
    coverage that the reference cannot give (another camera); None: no coverage.
    """

    def __init__(
        self,
        entry: VideoFolder,
        reference: Reference,
        mesh: Callable[[], tuple[list[SubjectFrames], np.ndarray] | None] | None = None,
    ):
        self.entry = entry
        self.ref = reference
        self._mesh = mesh
        self._masks: dict[int, np.ndarray] = {}
        #: Annotations labelled from the reference / from the masks (bench and tests).
        self.from_reference = 0
        self.from_mask = 0

    def mask(self, row: int) -> np.ndarray:
        if row not in self._masks:
            self._masks = {row: read_mask(self.entry.path / self.entry.masks[row])}
        return self._masks[row]

    def _coverage(
        self, row: int, person: int, focal: np.ndarray, princpt: np.ndarray, size: tuple[int, int]
    ) -> tuple[float | None, int | None]:
        ref = self.ref.labels
        if ref is not None and self.ref.geometry_current:
            sub = ref.subject(person)
            # A user's file may round the intrinsics. A thousandth of a pixel changes
            # the rasterized silhouette by a boundary pixel at most, and rarely: treat it
            # as the same camera rather than run smplx again for every frame.
            same_camera = (
                tuple(size) == ref.image_size
                and np.allclose(focal, ref.focal, rtol=0, atol=CAMERA_ATOL_PX)
                and np.allclose(princpt, ref.princpt, rtol=0, atol=CAMERA_ATOL_PX)
            )
            if sub is not None and sub.labelled[row] and same_camera:
                return sub.coverage_at(row), sub.area_at(row)
        mesh = self._mesh() if self._mesh is not None and self.ref.geometry_current else None
        if mesh is None:
            return None, None
        bodies, faces = mesh
        body = next((b for b in bodies if b.person == person), None)
        if body is None:
            return None, None
        v_img = camera.cam_to_pixels(body.vertices_cam[row], focal, princpt)
        cov = blanket_coverage(v_img[:, :2], v_img[:, 2], faces, self.mask(row), size)
        return cov.fraction, cov.silhouette_px

    def labels(
        self,
        rows: np.ndarray,
        persons: np.ndarray,
        joints: np.ndarray,
        h36m: np.ndarray,
        focal: np.ndarray,
        princpt: np.ndarray,
        sizes: np.ndarray,
    ) -> list[OcclusionLabels]:
        """Labels of A annotations: frame rows (A,), persons (A,), SMPL joints (A, 24, 3)
        and H36M joints (A, 17, 3) in the camera frame, focal / princpt (A, 2), image
        sizes (A, 2) as (width, height)."""
        n = len(rows)
        j_img = camera.cam_to_pixels(joints, focal[:, None, :], princpt[:, None, :])
        h_img = camera.cam_to_pixels(h36m, focal[:, None, :], princpt[:, None, :])
        agree = np.zeros(n, dtype=bool)
        ref = self.ref.labels
        sp = hp = None
        if ref is not None and n:
            same_size = (sizes == np.asarray(ref.image_size)).all(axis=1)
            size = ref.image_size
            sp = joint_pixels(
                j_img[..., :2].reshape(-1, 2), j_img[..., 2].ravel(), ref.mask_shape, size
            ).reshape(n, N_SMPL)
            hp = joint_pixels(
                h_img[..., :2].reshape(-1, 2), h_img[..., 2].ravel(), ref.mask_shape, size
            ).reshape(n, N_H36M)
            for person in np.unique(persons):
                sub = ref.subject(int(person))
                if sub is None:
                    continue
                m = persons == person
                r = rows[m]
                agree[m] = (
                    sub.labelled[r]
                    & (sp[m] == sub.smpl_pixel[r]).all(axis=1)
                    & (hp[m] == sub.h36m_pixel[r]).all(axis=1)
                )
            agree &= same_size
        out = []
        for a in range(n):
            row, person = int(rows[a]), int(persons[a])
            size = (int(sizes[a, 0]), int(sizes[a, 1]))
            coverage, area = self._coverage(row, person, focal[a], princpt[a], size)
            if agree[a]:
                assert ref is not None and sp is not None
                sub = ref.subject(person)
                assert sub is not None
                self.from_reference += 1
                out.append(
                    OcclusionLabels(
                        smpl_joint_occluded=sub.smpl_occluded[row],
                        smpl_joint_in_image=sp[a] >= 0,
                        h36m_joint_occluded=sub.h36m_occluded[row],
                        coverage=coverage,
                        silhouette_area=area,
                    )
                )
                continue
            self.from_mask += 1
            blanket = self.mask(row)
            vis = joint_occlusion(j_img[a, :, :2], j_img[a, :, 2], blanket, size)
            hvis = joint_occlusion(h_img[a, :, :2], h_img[a, :, 2], blanket, size)
            out.append(
                OcclusionLabels(
                    smpl_joint_occluded=vis.occluded,
                    smpl_joint_in_image=vis.in_image,
                    h36m_joint_occluded=hvis.occluded,
                    coverage=coverage,
                    silhouette_area=area,
                )
            )
        return out
