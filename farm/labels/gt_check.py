"""Is the SMPL ground truth on the person? A 2D check against 3DPW's own detections.

A frame's error is the median distance of the subject's projected SMPL joints from
3DPW's OpenPose detections, as a share of the person's size; a video with enough
mismatching frames is *suspect*, for an operator to review (the paper's authors found
such videos by hand). The method and its thresholds: ARCHITECTURE.md, "The
ground-truth check".
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from farm.contract import GroundTruthCheck
from farm.labels.labels_file import VideoLabels

#: (OpenPose keypoint, SMPL joint) pairs that mark the same body point.
OPENPOSE_TO_SMPL: tuple[tuple[int, int], ...] = (
    (1, 12),  # neck
    (2, 17),  # right shoulder
    (3, 19),  # right elbow
    (4, 21),  # right wrist
    (5, 16),  # left shoulder
    (6, 18),  # left elbow
    (7, 20),  # left wrist
    (8, 2),  # right hip
    (9, 5),  # right knee
    (10, 8),  # right ankle
    (11, 1),  # left hip
    (12, 4),  # left knee
    (13, 7),  # left ankle
)
MIN_CONFIDENCE = 0.3
MIN_JOINTS = 6
FRAME_THRESHOLD = 0.1
SUSPECT_SHARE = 0.2
MIN_OVER_FRAMES = 3
MIN_EVIDENCE_FRAMES = 5
#: How many of the worst frames a check names (the review page shows the first).
WORST_FRAMES = 3

_OP = np.array([op for op, _ in OPENPOSE_TO_SMPL])
_SMPL = np.array([sm for _, sm in OPENPOSE_TO_SMPL])


def frame_errors(
    detections: np.ndarray,
    joints_uv: np.ndarray,
    bbox: np.ndarray,
    *,
    min_confidence: float = MIN_CONFIDENCE,
    min_joints: int = MIN_JOINTS,
) -> np.ndarray:
    """Per frame, the median distance between confident detections and the projected
    SMPL joints, as a share of the person's size; NaN where there is no evidence.

    ``detections`` (F, 18, 3) OpenPose x, y, confidence; ``joints_uv`` (F, 24, 2) the
    projected SMPL joints in the same pixels; ``bbox`` (F, 4) x, y, w, h of the
    projected mesh (NaN: not in the image).
    """
    det = np.asarray(detections, dtype=np.float64)
    uv = np.asarray(joints_uv, dtype=np.float64)[..., :2]
    box = np.asarray(bbox, dtype=np.float64)
    n = len(det)
    if det.shape[1:] != (18, 3) or uv.shape[:2] != (n, 24) or box.shape != (n, 4):
        raise ValueError(
            f"detections (F, 18, 3), joints (F, 24, 2) and boxes (F, 4) for one F; got"
            f" {det.shape}, {uv.shape}, {box.shape}"
        )
    d = det[:, _OP]  # (F, 13, 3)
    j = uv[:, _SMPL]  # (F, 13, 2)
    size = np.fmax(box[:, 2], box[:, 3])  # NaN only where there is no box
    dist = np.linalg.norm(d[..., :2] - j, axis=-1)  # (F, 13)
    ok = (d[..., 2] >= min_confidence) & np.isfinite(dist)
    out = np.full(n, np.nan)
    for f in range(n):
        if ok[f].sum() >= min_joints and np.isfinite(size[f]) and size[f] > 0:
            out[f] = float(np.median(dist[f, ok[f]])) / float(size[f])
    return out


def check_video(frames: Sequence[int], errors: np.ndarray) -> GroundTruthCheck:
    """The video's verdict from its frames' errors (:func:`frame_errors`)."""
    err = np.asarray(errors, dtype=np.float64)
    if len(err) != len(frames):
        raise ValueError(f"{len(frames)} frames but {len(err)} errors")
    evidence = np.isfinite(err)
    n_ev = int(evidence.sum())
    over = evidence & (np.nan_to_num(err, nan=0.0) > FRAME_THRESHOLD)
    n_over = int(over.sum())
    order = sorted(np.flatnonzero(evidence), key=lambda i: -err[i])[:WORST_FRAMES]
    share = n_over / n_ev if n_ev else None
    suspect = (
        n_ev >= MIN_EVIDENCE_FRAMES
        and n_over >= MIN_OVER_FRAMES
        and share is not None
        and share >= SUSPECT_SHARE
    )
    reason = ""
    if suspect:
        worst = order[0]
        reason = (
            f"SMPL joints off the 2D detections in {n_over} of {n_ev} frames"
            f" (over {FRAME_THRESHOLD:.0%} of the person's size); worst: frame {frames[worst]},"
            f" {err[worst]:.0%}"
        )
    return GroundTruthCheck(
        threshold=FRAME_THRESHOLD,
        evidence_frames=n_ev,
        missing_frames=len(err) - n_ev,
        over_frames=n_over,
        median_error=float(np.median(err[evidence])) if n_ev else None,
        over_share=share,
        worst_frames=[int(frames[i]) for i in order],
        worst_errors=[float(err[i]) for i in order],
        suspect=bool(suspect),
        reason=reason,
    )


def check_labels(labels: VideoLabels | None, subject: int) -> GroundTruthCheck | None:
    """The verdict on ``subject``'s ground truth from a video's labels (its frames and
    ``gt_error``); None when the video has no labels or they lack the subject: nothing
    was checked, which is not the same as a check that passed."""
    sub = labels.subject(subject) if labels is not None else None
    if labels is None or sub is None:
        return None
    return check_video(labels.frames, sub.gt_error)
