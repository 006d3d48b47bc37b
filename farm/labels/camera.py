"""Camera-frame bodies and pinhole projection, shared by the labels and the export.

The camera-frame SMPL parameters. 3DPW gives the body in world coordinates,
``X = SMPL(theta, beta) + trans``, and cameras ``x = R X + t``. smplx rotates the body
about the *rest-pose pelvis* ``J0(beta)`` and adds ``transl`` after skinning:
``X = G (v - J0) + J0 + trans`` with ``G`` the global orientation. Then
``x = R G (v - J0) + R (J0 + trans) + t``, so in the camera frame the orientation is
``R G`` and the translation is ``R (J0 + trans) + t - J0``. ``J0 + trans`` is the
world pelvis, so no model is needed: ``trans_cam = pelvis_cam - J0`` with
``J0 = pelvis_world - trans``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation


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


def cam_to_pixels(points_cam: np.ndarray, focal: np.ndarray, princpt: np.ndarray) -> np.ndarray:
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
