"""The picture that lets a reviewer judge a ground-truth suspect at a glance.

The 2D check (:mod:`farm.labels.gt_check`) flags a video when the subject's projected
SMPL joints lie off 3DPW's OpenPose detections. A number alone does not say whether
the body or the detector is wrong, so the review page shows, on the composited worst
frame (cropped to the subject), both: every confident detection as a filled circle,
every projected SMPL joint as a cross, and a line from each detection to the SMPL
joint it is compared with
(:data:`~farm.labels.gt_check.OPENPOSE_TO_SMPL`). Long lines all pointing one way are a
displaced ground truth; one long line among short ones is a detector's mistake, which
the check's median already ignores.

Everything here works on arrays (the frame, the labels); where the files come from,
and that they may be served at all, is the route's business
(:mod:`farm.dashboard.routes.evidence`).
"""

from __future__ import annotations

import cv2
import numpy as np

from farm.labels.camera import cam_to_pixels
from farm.labels.gt_check import MIN_CONFIDENCE, OPENPOSE_TO_SMPL
from farm.labels.labels_file import VideoLabels

#: The evidence's height in pixels, whatever the frame's: cropped to a person of a few
#: dozen rows (the sample, a reduced render resolution) the marks would be pixels wide.
HEIGHT = 480
#: Margin around the subject and the drawn points, as a share of their extent.
CROP_MARGIN = 0.25
#: BGR colours: detections, SMPL joints, the line between a matched pair, the marks'
#: dark outline (3DPW's people wear every colour, the sample's green and blue).
DETECTION_COLOR = (255, 255, 0)
SMPL_COLOR = (255, 0, 255)
PAIR_COLOR = (0, 230, 255)
OUTLINE_COLOR = (20, 20, 20)
JPEG_QUALITY = 90


class NoEvidence(Exception):
    """The video has nothing to draw (no check, no labels for the subject or frame)."""


def evidence_points(
    labels: VideoLabels, person: int, frame: int
) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int]]]:
    """(detections (18, 2), SMPL joints (24, 2), matched pairs) of one subject in one
    frame of the video (a number of ``labels.frames``, as the check's ``worst_frames``),
    in the labels' full-resolution image pixels.

    Detections are the confident ones only (at least ``MIN_CONFIDENCE``, the check's own
    rule), as rows of OpenPose keypoints with NaN where not confident; SMPL joints behind
    the camera are NaN. A pair is (OpenPose keypoint, SMPL joint) where both are drawn.
    """
    subject = labels.subject(person)
    if subject is None:
        raise NoEvidence(f"the labels have no subject {person}")
    if frame not in labels.frames:
        raise NoEvidence(f"frame {frame} is not in the video")
    row = labels.frames.index(frame)
    det = np.asarray(subject.joint_2d[row], dtype=np.float64)  # (18, 3)
    confident = det[:, 2] >= MIN_CONFIDENCE
    det_uv = np.where(confident[:, None], det[:, :2], np.nan)
    focal, princpt = np.asarray(labels.focal), np.asarray(labels.princpt)
    uvz = cam_to_pixels(subject.joints_cam[row], focal, princpt)
    smpl_uv = np.where(uvz[:, 2:3] > 0, uvz[:, :2], np.nan)
    pairs = [
        (op, sm)
        for op, sm in OPENPOSE_TO_SMPL
        if np.isfinite(det_uv[op]).all() and np.isfinite(smpl_uv[sm]).all()
    ]
    return det_uv, smpl_uv, pairs


def evidence_region(
    labels: VideoLabels, person: int, frame: int, points: np.ndarray
) -> tuple[float, float, float, float]:
    """(x0, y0, x1, y1), full-resolution pixels: the subject's box and every drawn point,
    with a margin, inside the image. The picture is cropped to it: on a 3DPW frame the
    person is a fraction of the image and a joint's offset a few pixels of it."""
    full_w, full_h = labels.image_size
    pts = points[np.isfinite(points).all(axis=1)]
    pts = pts[(pts[:, 0] > -full_w) & (pts[:, 0] < 2 * full_w)]
    pts = pts[(pts[:, 1] > -full_h) & (pts[:, 1] < 2 * full_h)]
    subject = labels.subject(person)
    if subject is not None and frame in labels.frames:
        x, y, w, h = subject.bbox[labels.frames.index(frame)]
        if np.isfinite([x, y, w, h]).all():
            pts = np.vstack([pts, [[x, y], [x + w, y + h]]])
    if not len(pts):
        return 0.0, 0.0, float(full_w), float(full_h)
    (x0, y0), (x1, y1) = pts.min(axis=0), pts.max(axis=0)
    pad = CROP_MARGIN * max(x1 - x0, y1 - y0, 0.05 * max(full_w, full_h))
    return (
        max(0.0, x0 - pad),
        max(0.0, y0 - pad),
        min(float(full_w), x1 + pad),
        min(float(full_h), y1 + pad),
    )


def draw_evidence(image: np.ndarray, labels: VideoLabels, person: int, frame: int) -> np.ndarray:
    """The frame (BGR), cropped to the subject (:func:`evidence_region`) and scaled to
    :data:`HEIGHT` rows, with the subject's detections, SMPL joints and matched pairs
    drawn over it.

    The labels' pixels are full-resolution (``labels.image_size``); a frame composited
    at a reduced resolution gets the points scaled to it.
    """
    det_uv, smpl_uv, pairs = evidence_points(labels, person, frame)
    height, width = image.shape[:2]
    full_w, full_h = labels.image_size
    to_frame = np.array([width / full_w, height / full_h])  # full-resolution -> this frame
    rx0, ry0, rx1, ry1 = evidence_region(labels, person, frame, np.vstack([det_uv, smpl_uv]))
    x0, y0 = int(rx0 * to_frame[0]), int(ry0 * to_frame[1])
    x1 = max(x0 + 1, min(width, int(np.ceil(rx1 * to_frame[0]))))
    y1 = max(y0 + 1, min(height, int(np.ceil(ry1 * to_frame[1]))))
    crop = image[y0:y1, x0:x1]
    zoom = HEIGHT / crop.shape[0]
    canvas = cv2.resize(
        crop,
        (max(1, round(crop.shape[1] * zoom)), HEIGHT),
        interpolation=cv2.INTER_LINEAR if zoom > 1 else cv2.INTER_AREA,
    )
    reach = 4 * max(canvas.shape[:2])  # a joint near the camera plane projects far away

    def px(uv: np.ndarray) -> tuple[int, int]:
        x, y = np.clip((uv * to_frame - (x0, y0)) * zoom, -reach, reach)
        return round(float(x)), round(float(y))

    size = max(3, round(HEIGHT / 80))
    thick = max(1, size // 3)
    for op, sm in pairs:
        cv2.line(canvas, px(det_uv[op]), px(smpl_uv[sm]), PAIR_COLOR, thick, cv2.LINE_AA)
    for uv in det_uv:
        if np.isfinite(uv).all():
            cv2.circle(canvas, px(uv), size + 1, OUTLINE_COLOR, -1, cv2.LINE_AA)
            cv2.circle(canvas, px(uv), size, DETECTION_COLOR, -1, cv2.LINE_AA)
    for uv in smpl_uv:
        if np.isfinite(uv).all():
            at = px(uv)
            cv2.drawMarker(canvas, at, OUTLINE_COLOR, cv2.MARKER_CROSS, 2 * size + 4, thick + 3)
            cv2.drawMarker(canvas, at, SMPL_COLOR, cv2.MARKER_CROSS, 2 * size + 2, thick + 1)
    return canvas


def encode_jpeg(image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise ValueError("the evidence image could not be encoded as JPEG")
    return buf.tobytes()
