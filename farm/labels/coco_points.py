"""COCO's 17 body keypoints of each subject in each frame of a video, from the SMPL body,
with the blanket's occlusion of each one.

2D pose models (mmpose, ViTPose) train on COCO's keypoints, not on SMPL's joints, so
the export writes COCO's 17 points (:mod:`farm.export.coco_keypoints`). Which point of
the SMPL body is which COCO keypoint follows common practice:

- the 12 limb keypoints (shoulders, elbows, wrists, hips, knees, ankles) are SMPL's
  joints of the same name, as in mmhuman3d's SMPL -> COCO keypoint mapping;
- the 5 face keypoints are mesh vertices: nose 332, left eye 2800, right eye 6260,
  left ear 583, right ear 4071. These are the vertices smplx's SMPL layer appends to
  its output as the extra "nose", "leye", "reye", "lear", "rear" joints
  (``smplx.vertex_ids.vertex_ids["smplh"]``), the ones SPIN, VIBE and mmhuman3d use.
  The bundled stand-in body places the same vertex ids on its face.

Occlusion is the same test as every other label (:mod:`farm.labels.occlusion`): the
point's pixel of the blanket's alpha mask. The limb keypoints reuse the SMPL joints'
pixels and bits of the video's labels (so the COCO file agrees with the HybrIK file's
``smpl_joint_occluded``); the face points are projected and looked up in the masks
here, which is why this needs the SMPL model (smplx) and each frame's mask.
Self-occlusion (a body part behind another) is not a label of the farm: such a point
counts as visible.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from farm.dataset.smpl_layout import JOINT_NAMES
from farm.labels import camera
from farm.labels.ground_truth import GroundTruthInputs, frame_indices, subject_frames
from farm.labels.labels_file import VideoLabels
from farm.labels.occlusion import joint_pixels, read_mask, visibility_at
from farm.storage.finished_videos import VideoFolder

#: COCO's keypoint names, in COCO's order (``person_keypoints_*.json``).
COCO_KEYPOINTS: tuple[str, ...] = (
    "nose", "left_eye", "right_eye", "left_ear", "right_ear",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist", "left_hip", "right_hip",
    "left_knee", "right_knee", "left_ankle", "right_ankle",
)  # fmt: skip
N_COCO = len(COCO_KEYPOINTS)
#: The SMPL vertex of each face keypoint (COCO index -> vertex id; module doc).
FACE_VERTICES: dict[int, int] = {0: 332, 1: 2800, 2: 6260, 3: 583, 4: 4071}
#: The SMPL joint of each limb keypoint (COCO index -> SMPL joint), joined by name.
LIMB_JOINTS: dict[int, int] = {
    k: JOINT_NAMES.index(name) for k, name in enumerate(COCO_KEYPOINTS) if k not in FACE_VERTICES
}


@dataclass(frozen=True)
class CocoPoints:
    """One subject's COCO keypoints over a video's frames (rows: the video's frames)."""

    person: int
    uvd: np.ndarray  # (F, 17, 3) pixel u, v and camera depth (metres)
    in_image: np.ndarray  # (F, 17) bool: inside the image, in front of the camera
    occluded: np.ndarray  # (F, 17) bool: under the blanket (its mask pixel)


def coco_points(
    dataset: GroundTruthInputs, entry: VideoFolder, labels: VideoLabels
) -> list[CocoPoints]:
    """Every subject's COCO keypoints in every frame of the video (module doc).

    ``labels`` are the video's current ground truth (``labels.npz`` or computed:
    :func:`farm.labels.compute.reference_labels`); the face vertices come from smplx,
    which raises :class:`farm.labels.ground_truth.BodiesNotHere` in an export's
    forked worker (the video is then built where torch is safe). Where a subject is
    not labelled (no finite body) none of its points is in the image.
    """
    seq = dataset.sequence(entry)
    bodies = {b.person: b for b in subject_frames(dataset, entry, seq, frame_indices(seq, entry))}
    focal = np.asarray(labels.focal, dtype=np.float64)
    princpt = np.asarray(labels.princpt, dtype=np.float64)
    n = len(labels.frames)
    face, face_ids = list(FACE_VERTICES), list(FACE_VERTICES.values())
    limb, limb_joints = list(LIMB_JOINTS), list(LIMB_JOINTS.values())
    subjects = []
    for s in labels.subjects:
        uvd = np.zeros((n, N_COCO, 3))
        uvd[:, limb] = camera.cam_to_pixels(s.joints_cam[:, limb_joints], focal, princpt)
        uvd[:, face] = camera.cam_to_pixels(
            bodies[s.person].vertices_cam[:, face_ids], focal, princpt
        )
        pixels = np.full((n, N_COCO), -1, dtype=np.int64)
        pixels[:, limb] = s.smpl_pixel[:, limb_joints]
        pixels[:, face] = joint_pixels(
            uvd[:, face, :2].reshape(-1, 2), uvd[:, face, 2].ravel(), labels.mask_shape,
            labels.image_size,
        ).reshape(n, len(face))  # fmt: skip
        pixels[~s.labelled] = -1
        occluded = np.zeros((n, N_COCO), dtype=bool)
        occluded[:, limb] = s.smpl_occluded[:, limb_joints] & s.labelled[:, None]
        subjects.append((s.person, uvd, pixels, occluded))
    for row in range(n):  # the face points' bits: each frame's mask, read once
        if not any((pixels[row, face] >= 0).any() for _, _, pixels, _ in subjects):
            continue
        flat = read_mask(entry.path / entry.masks[row]).ravel()
        for _, _, pixels, occluded in subjects:
            occluded[row, face] = visibility_at(pixels[row, face], flat).occluded
    return [CocoPoints(person, uvd, pixels >= 0, occ) for person, uvd, pixels, occ in subjects]
