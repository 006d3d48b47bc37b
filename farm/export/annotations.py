"""HybrIK / I2L-style COCO records for the augmented frames, and the camera-frame math.

HybrIK reads 3DPW through ``pycocotools.COCO`` from ``<root>/json/3DPW_<split>_new.json``
and opens ``<root>/imageFiles/<image.sequence>/<image.file_name>``. The export keeps
that contract (see :mod:`farm.export.writer` for the folders): ``sequence`` stays
the source sequence name and ``file_name`` is ``<video>/image_XXXXX.jpg``.

``images[]``: ``id``, ``file_name``, ``sequence``, ``width``, ``height``,
``cam_param.focal`` [fx, fy], ``cam_param.princpt`` [cx, cy]; and, for this export,
``split``, ``video``, ``frame_idx`` (source frame number), ``source_file_name`` (the
3DPW frame it was composited on) and ``blanket_video: true``.

``annotations[]`` (one per subject visible with a valid camera pose in the frame):
``id``, ``image_id``, ``category_id`` (1, person), ``iscrowd`` (0), ``area``, ``bbox``
[x, y, w, h] (the projected mesh, clipped to the image), ``smpl_param`` {``shape``
(10), ``pose`` (72, global orientation rotated into the camera frame), ``trans``
(3, camera frame), ``gender``}, ``smpl_joint_cam`` (24 x 3, metres, camera frame),
``smpl_joint_img`` (24 x 3: u, v pixels and depth in metres), ``h36m_joints``
(17 x 3, metres, camera frame, from ``J_regressor_h36m.npy``), ``fitted_3d_pose``
(24 x 3, = ``smpl_joint_cam``), ``joint_2d`` (18 x 3 OpenPose x, y, confidence from
3DPW's ``poses2d``; zeros where undetected), ``person_id`` (3DPW actor index), and,
beyond the paper: ``occluded`` (this is the subject the video's blanket was simulated
on), ``blanket_video``, ``smpl_joint_occluded`` (24 x 0/1), ``h36m_joint_occluded``
(17 x 0/1), ``smpl_joint_in_image`` (24 x 0/1), ``blanket_coverage`` (fraction of the
body silhouette under the blanket, ``null`` when the mesh is not available) and
``silhouette_area`` (pixels; ``null`` where no blanket pixel is near the body, coverage 0).

The camera-frame math is :mod:`farm.labels.camera`.

Ids are stable across incremental exports: a video keeps the numeric *slot* it got
the first time it was exported, ``image id = slot * IMAGE_ID_STRIDE + frame`` and
``annotation id = image id * 10 + person_id``.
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
