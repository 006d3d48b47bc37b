"""HybrIK / I2L-style COCO records for the augmented frames, with stable ids.

The records keep HybrIK's 3DPW contract (``sequence`` is the source sequence,
``file_name`` is ``<video>/image_XXXXX.jpg``) and add the occlusion labels; the fields
and the id scheme are listed in ARCHITECTURE.md, "The export". The camera-frame math is
:mod:`farm.labels.camera`.
"""

from __future__ import annotations

import numpy as np

from farm.labels.occlusion import OcclusionLabels

#: Frame numbers of one video stay below this (3DPW sequences have < 2,000 frames).
IMAGE_ID_STRIDE = 100_000
#: Decimals kept in the JSON (micrometres, micro-radians, 1e-6 pixel).
DECIMALS = 6


def image_id(slot: int, frame: int) -> int:
    if not 0 <= frame < IMAGE_ID_STRIDE:
        raise ValueError(f"frame number {frame} outside 0..{IMAGE_ID_STRIDE - 1}")
    return int(slot) * IMAGE_ID_STRIDE + int(frame)


def annotation_id(img_id: int, person: int) -> int:
    if not 0 <= person <= 9:
        raise ValueError(f"person index {person} outside 0..9")
    return int(img_id) * 10 + int(person)


def rounded(a: np.ndarray | list) -> list:
    """Nested lists of floats rounded to :data:`DECIMALS` (one call per whole array is
    far cheaper than one per annotation)."""
    return np.round(np.asarray(a, dtype=np.float64), DECIMALS).tolist()


def cam_param(focal: np.ndarray | list, princpt: np.ndarray | list) -> dict:
    """An image's ``cam_param`` as HybrIK reads it, rounded."""
    return {"focal": rounded(focal), "princpt": rounded(princpt)}


def image_record(
    *,
    img_id: int,
    video: str,
    split: str,
    sequence: str,
    frame: int,
    source_file_name: str,
    width: int,
    height: int,
    camera: dict,
    extra: dict | None = None,
) -> dict:
    """One ``images[]`` entry pointing at an augmented frame; ``camera`` from
    :func:`cam_param` (one per video, not per frame)."""
    rec = {
        "id": int(img_id),
        "file_name": f"{video}/{source_file_name}",
        "sequence": sequence,
        "width": int(width),
        "height": int(height),
        "cam_param": camera,
        "split": split,
        "video": video,
        "frame_idx": int(frame),
        "source_file_name": source_file_name,
        "blanket_video": True,
    }
    if extra:
        rec.update(extra)
    return rec


def occlusion_fields(labels: OcclusionLabels) -> dict:
    """An annotation's occlusion fields as the JSON carries them."""
    return {
        "smpl_joint_occluded": labels.smpl_joint_occluded.astype(int).tolist(),
        "smpl_joint_in_image": labels.smpl_joint_in_image.astype(int).tolist(),
        "h36m_joint_occluded": labels.h36m_joint_occluded.astype(int).tolist(),
        "blanket_coverage": None if labels.coverage is None else round(labels.coverage, DECIMALS),
        "silhouette_area": labels.silhouette_area,
    }


def annotation_record(
    *,
    ann_id: int,
    img_id: int,
    person_id: int,
    occluded: bool,
    video: str,
    bbox: list[float],
    shape: list,
    pose_cam: list,
    trans_cam: list,
    gender: str,
    joints_cam: list,
    joints_img: list,
    h36m_cam: list,
    joint_2d: list | None,
    labels: dict,
) -> dict:
    """One ``annotations[]`` entry computed from the sequence files (module doc).

    The arrays come already :func:`rounded` (nested lists), ``labels`` as
    :func:`occlusion_fields`.
    """
    rec = {
        "id": int(ann_id),
        "image_id": int(img_id),
        "category_id": 1,
        "iscrowd": 0,
        "person_id": int(person_id),
        "bbox": bbox,
        "area": round(float(bbox[2] * bbox[3]), 3),
        "smpl_param": {"shape": shape, "pose": pose_cam, "trans": trans_cam, "gender": gender},
        "smpl_joint_cam": joints_cam,
        "smpl_joint_img": joints_img,
        "h36m_joints": h36m_cam,
        "fitted_3d_pose": joints_cam,
        "occluded": bool(occluded),
        "blanket_video": video,
    }
    if joint_2d is not None:
        rec["joint_2d"] = joint_2d
    rec.update(labels)
    return rec


def derived_annotation(
    source: dict, *, ann_id: int, img_id: int, person_id: int, occluded: bool, video: str,
    labels: OcclusionLabels,
) -> dict:  # fmt: skip
    """A user's HybrIK annotation re-pointed at an augmented frame: kept as is, with new
    ids and this export's occlusion fields added."""
    rec = dict(source)
    # The export's file lists categories; pycocotools then indexes every annotation
    # by category_id, which 3DPW files made for HybrIK may lack.
    rec.setdefault("category_id", 1)
    rec.setdefault("iscrowd", 0)
    rec["id"] = int(ann_id)
    rec["image_id"] = int(img_id)
    rec["person_id"] = int(person_id)
    rec["occluded"] = bool(occluded)
    rec["blanket_video"] = video
    rec.update(occlusion_fields(labels))
    return rec
