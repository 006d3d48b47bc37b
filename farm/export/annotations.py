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

The camera-frame SMPL parameters. 3DPW gives the body in world coordinates,
``X = SMPL(theta, beta) + trans``, and cameras ``x = R X + t``. smplx rotates the body
about the *rest-pose pelvis* ``J0(beta)`` and adds ``transl`` after skinning:
``X = G (v - J0) + J0 + trans`` with ``G`` the global orientation. Then
``x = R G (v - J0) + R (J0 + trans) + t``, so in the camera frame the orientation is
``R G`` and the translation is ``R (J0 + trans) + t - J0``. ``J0 + trans`` is the
world pelvis, so no model is needed: ``trans_cam = pelvis_cam - J0`` with
``J0 = pelvis_world - trans``.

Ids are stable across incremental exports: a video keeps the numeric *slot* it got
the first time it was exported, ``image id = slot * IMAGE_ID_STRIDE + frame`` and
``annotation id = image id * 10 + person_id``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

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


@dataclass(frozen=True)
class CameraFrameSmpl:
    """SMPL parameters that reproduce a world-frame body directly in the camera frame."""

    pose: np.ndarray  # (F, 72): global orientation R G, body pose unchanged
    trans: np.ndarray  # (F, 3)


def camera_frame_smpl(
    poses: np.ndarray,
    trans: np.ndarray,
    pelvis_world: np.ndarray,
    cam_R: np.ndarray,
    cam_t: np.ndarray,
) -> CameraFrameSmpl:
    """Rotate the global orientation into the camera and move the translation so that
    ``smplx(pose_cam, beta, trans_cam)`` equals the camera-frame body (module doc).

    ``poses`` (F, 72), ``trans`` (F, 3) and ``pelvis_world`` (F, 3: SMPL joint 0 of the
    world-frame body) per frame; ``cam_R`` (F, 3, 3), ``cam_t`` (F, 3).
    """
    poses = np.asarray(poses, dtype=np.float64)
    R = np.asarray(cam_R, dtype=np.float64)
    g = Rotation.from_rotvec(poses[:, :3]).as_matrix()
    go_cam = Rotation.from_matrix(R @ g).as_rotvec()
    pelvis_world = np.asarray(pelvis_world, dtype=np.float64)
    j0 = pelvis_world - np.asarray(trans, dtype=np.float64)
    pelvis_cam = np.einsum("fij,fj->fi", R, pelvis_world) + np.asarray(cam_t, dtype=np.float64)
    pose_cam = poses.copy()
    pose_cam[:, :3] = go_cam
    return CameraFrameSmpl(pose=pose_cam, trans=pelvis_cam - j0)


def to_camera(points_world: np.ndarray, cam_R: np.ndarray, cam_t: np.ndarray) -> np.ndarray:
    """``R X + t`` per frame: points (F, P, 3), R (F, 3, 3), t (F, 3)."""
    return np.einsum("fij,fpj->fpi", cam_R, points_world) + np.asarray(cam_t)[:, None, :]


def project(points_cam: np.ndarray, focal: np.ndarray, princpt: np.ndarray) -> np.ndarray:
    """Pinhole projection as HybrIK's ``cam2pixel``: (..., 3) -> (..., 3) u, v, depth.

    ``focal`` and ``princpt`` are (2,) or broadcast against the points' leading axes
    (e.g. (A, 1, 2) for A bodies of J joints, each with its own camera).
    """
    p = np.asarray(points_cam, dtype=np.float64)
    focal = np.asarray(focal, dtype=np.float64)
    princpt = np.asarray(princpt, dtype=np.float64)
    z = p[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = p[..., 0] / z * focal[..., 0] + princpt[..., 0]
        v = p[..., 1] / z * focal[..., 1] + princpt[..., 1]
    return np.stack([u, v, z], axis=-1)


def bbox_xywh(uv: np.ndarray, width: int, height: int) -> list[float] | None:
    """Bounding box [x, y, w, h] of projected points, clipped to the image.

    ``None`` when nothing of the body is in the image (no annotation is written).
    """
    uv = np.asarray(uv, dtype=np.float64)
    ok = np.isfinite(uv).all(axis=1)
    if not ok.any():
        return None
    x0, y0 = uv[ok].min(axis=0)
    x1, y1 = uv[ok].max(axis=0)
    x0, x1 = max(x0, 0.0), min(x1, width - 1.0)
    y0, y1 = max(y0, 0.0), min(y1, height - 1.0)
    if x1 <= x0 or y1 <= y0:
        return None
    return [float(x0), float(y0), float(x1 - x0), float(y1 - y0)]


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


@dataclass(frozen=True)
class OcclusionLabels:
    """Per-annotation labels from the blanket mask (:mod:`farm.export.occlusion`)."""

    smpl_joint_occluded: np.ndarray  # (24,) bool
    smpl_joint_in_image: np.ndarray  # (24,) bool
    h36m_joint_occluded: np.ndarray  # (17,) bool
    coverage: float | None
    silhouette_area: int | None

    def fields(self) -> dict:
        return {
            "smpl_joint_occluded": self.smpl_joint_occluded.astype(int).tolist(),
            "smpl_joint_in_image": self.smpl_joint_in_image.astype(int).tolist(),
            "h36m_joint_occluded": self.h36m_joint_occluded.astype(int).tolist(),
            "blanket_coverage": None if self.coverage is None else round(self.coverage, DECIMALS),
            "silhouette_area": self.silhouette_area,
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
    :meth:`OcclusionLabels.fields`.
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
    rec.update(labels.fields())
    return rec
