"""Annotations computed from the 3DPW sequence files and the SMPL models.

Every field comes from the video's ground truth (:class:`farm.labels.labels_file.VideoLabels`):
the ``labels.npz`` the worker wrote when it made the video, when that was made from
the same sequence file, models and regressor as this export sees (checked by content
digest), else computed now with smplx and the video's masks. Either way the JSON is
the same, byte for byte; the first costs no smplx and no mask decoding.

Formatting works per video on whole arrays (projection, rounding, conversion to
lists), so a video of a hundred frames costs a few dozen numpy calls, not thousands.
"""

from __future__ import annotations

import numpy as np

from farm.dataset.threedpw import IMAGE_PATTERN
from farm.export import annotations as ann_mod
from farm.export.sources import RECORDS_VERSION, VideoRecords
from farm.labels.camera import cam_to_pixels
from farm.labels.compute import reference_labels
from farm.labels.ground_truth import GroundTruthInputs, short_digest
from farm.labels.labels_file import SubjectLabels, VideoLabels
from farm.storage.finished_videos import VideoEntry


def _ints(a: np.ndarray) -> list:
    return np.asarray(a).astype(int).tolist()


class _Formatted:
    """One subject's fields over the video, rounded and converted to lists once."""

    def __init__(self, s: SubjectLabels, focal: np.ndarray, princpt: np.ndarray):
        r = ann_mod.rounded
        self.shape = r(s.betas[:10])
        self.pose = r(s.pose_cam)
        self.trans = r(s.trans_cam)
        self.joints = r(s.joints_cam)
        self.joints_img = r(cam_to_pixels(s.joints_cam, focal, princpt))
        self.h36m = r(s.h36m_cam)
        self.joint_2d = r(s.joint_2d)
        self.bbox = r(s.bbox)
        self.smpl_occluded = _ints(s.smpl_occluded)
        self.smpl_in_image = _ints(s.smpl_pixel >= 0)
        self.h36m_occluded = _ints(s.h36m_occluded)
        self.coverage = [
            None if np.isnan(c) else round(float(c), ann_mod.DECIMALS) for c in s.coverage
        ]
        self.area = [None if a < 0 else int(a) for a in s.silhouette_area.tolist()]

    def labels(self, row: int) -> dict:
        return {
            "smpl_joint_occluded": self.smpl_occluded[row],
            "smpl_joint_in_image": self.smpl_in_image[row],
            "h36m_joint_occluded": self.h36m_occluded[row],
            "blanket_coverage": self.coverage[row],
            "silhouette_area": self.area[row],
        }


def has_annotation(entry: VideoEntry, s: SubjectLabels, row: int) -> bool:
    """Whether subject ``s`` gets an annotation in the video's frame ``row``: the other
    subject only where its camera pose is valid (else it cannot be placed in the
    frame), and neither when its body is entirely outside the frame or not finite."""
    if not s.valid[row] and s.person != entry.subject:
        return False
    return not np.isnan(s.bbox[row, 0])


def format_records(entry: VideoEntry, labels: VideoLabels, slot: int) -> VideoRecords:
    """The COCO records of a video from its ground truth: one image per frame, one
    annotation per subject in the image (the other subject only where its camera pose
    is valid)."""
    focal = np.asarray(labels.focal, dtype=np.float64)
    princpt = np.asarray(labels.princpt, dtype=np.float64)
    width, height = labels.image_size
    subjects = [(s, _Formatted(s, focal, princpt)) for s in labels.subjects]
    camera = ann_mod.cam_param(focal, princpt)
    out = VideoRecords()
    for row, frame in enumerate(entry.frames):
        img_id = ann_mod.image_id(slot, frame)
        src_name = IMAGE_PATTERN.format(frame=labels.source_frames[row])
        out.images.append(
            ann_mod.image_record(
                img_id=img_id, video=entry.video, split=entry.split, sequence=entry.sequence,
                frame=frame, source_file_name=src_name, width=width, height=height,
                camera=camera,
            )
        )  # fmt: skip
        n_before = len(out.annotations)
        for s, f in subjects:
            if not has_annotation(entry, s, row):
                continue
            out.annotations.append(
                ann_mod.annotation_record(
                    ann_id=ann_mod.annotation_id(img_id, s.person), img_id=img_id,
                    person_id=s.person, occluded=s.person == entry.subject, video=entry.video,
                    bbox=f.bbox[row], shape=f.shape, pose_cam=f.pose[row],
                    trans_cam=f.trans[row], gender=s.gender, joints_cam=f.joints[row],
                    joints_img=f.joints_img[row], h36m_cam=f.h36m[row],
                    joint_2d=f.joint_2d[row], labels=f.labels(row),
                )
            )  # fmt: skip
        if len(out.annotations) == n_before:
            out.frames_without_annotation += 1
    return out


class ComputedSource:
    """Annotations computed from the 3DPW sequence files and the SMPL models."""

    description = "computed from the sequence files and SMPL models"

    def __init__(self, dataset: GroundTruthInputs, *, use_label_files: bool = True):
        self.dataset = dataset
        #: False: ignore the videos' ``labels.npz`` and compute everything (smplx, masks).
        self.use_label_files = use_label_files

    def prepare(self) -> None:
        """Nothing to load up front: each video reads its own files."""

    def digest(self, entry: VideoEntry) -> str:
        return short_digest("computed", str(RECORDS_VERSION), self.dataset.input_key(entry))

    def records(self, entry: VideoEntry, slot: int) -> VideoRecords:
        ref = reference_labels(self.dataset, entry, use_file=self.use_label_files, strict=True)
        assert ref.labels is not None
        records = format_records(entry, ref.labels, slot)
        records.label_sources["videos from labels.npz" if ref.from_file else "videos computed"] += 1
        return records
