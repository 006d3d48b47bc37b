"""Occlusion labels from a video's blanket alpha mask (beyond the paper).

The blanket is rendered with the body and the bed as holdouts, so its alpha is non-zero
exactly where it is visible: a body point whose pixel has alpha above one half is
hidden by it, with no depth test. Labels per joint and per silhouette (the coverage);
the details: ARCHITECTURE.md, "Occlusion labels".
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from farm.errors import DataError

#: Alpha above which a pixel counts as blanket.
ALPHA_THRESHOLD = 0.5
#: Sub-pixel bits for cv2 rasterization (coordinates are multiplied by 2**SHIFT).
_SHIFT = 4


def alpha_to_float(mask: np.ndarray) -> np.ndarray:
    """Alpha in [0, 1] from an 8- or 16-bit (or already float) single-channel mask."""
    if mask.ndim == 3:
        mask = mask[..., -1] if mask.shape[2] == 4 else mask[..., 0]
    if mask.dtype == np.uint8:
        return mask.astype(np.float32) / 255.0
    if mask.dtype == np.uint16:
        return mask.astype(np.float32) / 65535.0
    return mask.astype(np.float32)


def blanket_pixels(alpha: np.ndarray, threshold: float = ALPHA_THRESHOLD) -> np.ndarray:
    """Boolean mask of pixels where the blanket is visible."""
    return alpha_to_float(alpha) > threshold


def read_mask(path: Path) -> np.ndarray:
    """A video's blanket alpha for one frame as a boolean 'blanket visible' mask."""
    im = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if im is None:
        raise DataError(
            path, None, "the blanket alpha mask PNG of a frame", "missing or unreadable"
        )
    return blanket_pixels(im)


def to_mask_pixels(
    uv: np.ndarray, image_size: tuple[int, int], mask_shape: tuple[int, ...]
) -> np.ndarray:
    """Map frame pixel coordinates to the mask's pixel grid (same camera, resized)."""
    width, height = image_size
    sx = mask_shape[1] / width
    sy = mask_shape[0] / height
    if sx == 1.0 and sy == 1.0:
        return np.asarray(uv, dtype=np.float64)
    out = np.empty_like(np.asarray(uv, dtype=np.float64))
    out[..., 0] = (uv[..., 0] + 0.5) * sx - 0.5
    out[..., 1] = (uv[..., 1] + 0.5) * sy - 0.5
    return out


@dataclass(frozen=True)
class JointVisibility:
    occluded: np.ndarray  # (J,) bool: blanket in front of the joint
    in_image: np.ndarray  # (J,) bool: projected inside the image, in front of the camera


def joint_pixels(
    uv: np.ndarray,
    depth: np.ndarray,
    mask_shape: tuple[int, ...],
    image_size: tuple[int, int],
) -> np.ndarray:
    """Flat index (``row * width + col``) into the mask of each joint's pixel, -1 for a
    joint outside the image or behind the camera.

    A joint's labels depend on nothing else, so two joint sets with equal indices have
    equal labels: the export uses that to trust labels computed at promotion time.
    """
    muv = to_mask_pixels(np.asarray(uv, dtype=np.float64), image_size, mask_shape)
    h, w = mask_shape[:2]
    finite = np.isfinite(muv).all(axis=1) & (np.asarray(depth) > 0)
    cols = np.full(len(muv), -1, dtype=np.int64)
    rows = np.full(len(muv), -1, dtype=np.int64)
    cols[finite] = np.floor(muv[finite, 0] + 0.5).astype(np.int64)
    rows[finite] = np.floor(muv[finite, 1] + 0.5).astype(np.int64)
    inside = finite & (cols >= 0) & (cols < w) & (rows >= 0) & (rows < h)
    return np.where(inside, rows * w + cols, -1)


def joint_occlusion(
    uv: np.ndarray,
    depth: np.ndarray,
    blanket: np.ndarray,
    image_size: tuple[int, int],
) -> JointVisibility:
    """Per-joint labels for joints at frame pixels ``uv`` (J, 2) with camera depths (J,).

    ``blanket`` is the boolean mask from :func:`blanket_pixels`.
    """
    return visibility_at(joint_pixels(uv, depth, blanket.shape, image_size), blanket.ravel())


def visibility_at(pixels: np.ndarray, blanket_flat: np.ndarray) -> JointVisibility:
    """Labels of joints at flat mask ``pixels`` (:func:`joint_pixels`) of the raveled
    boolean mask ``blanket_flat``."""
    pixels = np.asarray(pixels)
    inside = pixels >= 0
    occluded = np.zeros(len(inside), dtype=bool)
    occluded[inside] = blanket_flat[pixels[inside]]
    return JointVisibility(occluded=occluded, in_image=inside)


def rasterize_silhouette(
    uv: np.ndarray, faces: np.ndarray, shape: tuple[int, int], origin: tuple[int, int] = (0, 0)
) -> np.ndarray:
    """Silhouette (uint8 0/1) of a mesh whose vertices project to pixels ``uv`` (V, 2).

    Only front-facing triangles are drawn: every camera ray that hits a closed mesh
    enters it through a front-facing triangle, so they alone cover the silhouette, at
    half the cost. Each triangle is drawn on its own (``cv2.fillConvexPoly``): one
    ``cv2.fillPoly`` call with all triangles fills by even-odd parity and would cut
    holes wherever body parts overlap. ``origin`` is the (x, y) pixel of the array's
    top-left corner, so a crop around the body can be drawn.
    """
    canvas = np.zeros(shape, dtype=np.uint8)
    pts = (np.asarray(uv, dtype=np.float64) - np.asarray(origin, dtype=np.float64)) * (1 << _SHIFT)
    tri = pts[np.asarray(faces)]  # (T, 3, 2)
    # Signed area in image axes (v down): negative for triangles whose vertex order is
    # counter-clockwise as seen by the camera, i.e. front-facing for an outward mesh.
    e1 = tri[:, 1] - tri[:, 0]
    e2 = tri[:, 2] - tri[:, 0]
    cross = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    limit = float(2**30)
    ok = np.isfinite(tri).all(axis=(1, 2)) & (np.abs(tri) < limit).all(axis=(1, 2))
    front = tri[ok & (cross < 0)]
    if len(front) == 0:
        # A mesh with inward-facing triangles (or a mirrored camera): draw the others.
        front = tri[ok & (cross > 0)]
    ints = np.round(front).astype(np.int32)
    for t in ints:
        cv2.fillConvexPoly(canvas, t, 1, lineType=cv2.LINE_8, shift=_SHIFT)
    return canvas


@dataclass(frozen=True)
class Coverage:
    fraction: float  # covered silhouette pixels / silhouette pixels (0 when no silhouette)
    silhouette_px: int | None  # None: not rasterized (no blanket anywhere near the body)
    covered_px: int


def blanket_coverage(
    uv: np.ndarray,
    depth: np.ndarray,
    faces: np.ndarray,
    blanket: np.ndarray,
    image_size: tuple[int, int],
) -> Coverage:
    """Fraction of the body's silhouette (vertices at ``uv``) under visible blanket.

    Counted on the mask's pixel grid, inside the frame. Vertices behind the camera
    are dropped with their triangles (3DPW bodies are in front of the camera).
    """
    muv = to_mask_pixels(np.asarray(uv, dtype=np.float64), image_size, blanket.shape)
    h, w = blanket.shape
    front_of_camera = np.asarray(depth) > 0
    faces = np.asarray(faces)
    keep = front_of_camera[faces].all(axis=1)
    faces = faces[keep]
    if len(faces) == 0:
        return Coverage(0.0, 0, 0)
    used = muv[np.unique(faces)]
    x0 = int(max(0, np.floor(used[:, 0].min())))
    y0 = int(max(0, np.floor(used[:, 1].min())))
    x1 = int(min(w, np.ceil(used[:, 0].max()) + 1))
    y1 = int(min(h, np.ceil(used[:, 1].max()) + 1))
    if x1 <= x0 or y1 <= y0:
        return Coverage(0.0, 0, 0)
    if not blanket[y0:y1, x0:x1].any():
        # No blanket pixel near the body: nothing to intersect, and the silhouette
        # (the costly part) is not needed for a zero.
        return Coverage(0.0, None, 0)
    sil = rasterize_silhouette(muv, faces, (y1 - y0, x1 - x0), origin=(x0, y0))
    sil_px = int(sil.sum(dtype=np.int64))
    if sil_px == 0:
        return Coverage(0.0, 0, 0)
    covered = int(np.count_nonzero(sil.astype(bool) & blanket[y0:y1, x0:x1]))
    return Coverage(covered / sil_px, sil_px, covered)


@dataclass(frozen=True)
class OcclusionLabels:
    """Per-annotation labels from the blanket mask (:mod:`farm.labels.occlusion`)."""

    smpl_joint_occluded: np.ndarray  # (24,) bool
    smpl_joint_in_image: np.ndarray  # (24,) bool
    h36m_joint_occluded: np.ndarray  # (17,) bool
    coverage: float | None
    silhouette_area: int | None
