"""Alpha-over of the rendered blanket onto the source frames (OpenCV, no Blender).

The paper composites in Blender's node editor; doing it here instead keeps the
Blender process free of the source photos and lets a worker re-composite without
re-rendering. Blender writes straight (unassociated) alpha PNGs in display sRGB (view
transform 'Standard'), so the blend is ``out = a * blanket + (1 - a) * photo`` in the
same sRGB space as the JPG. A render made at ``resolution_scale < 1`` is resized to
the frame with its colour premultiplied, which keeps edges free of dark fringes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from farm.errors import DataError, StorageError

#: Output names follow 3DPW's own frame names.
FRAME_NAME = "image_{frame:05d}.jpg"
MASK_DIR = "masks"
MASK_NAME = "image_{frame:05d}.png"
PREVIEW_NAME = "preview.jpg"
JPEG_QUALITY = 95


@dataclass(frozen=True)
class CompositedFrame:
    frame: int
    image: str  # path relative to the video folder
    mask: str
    coverage: float  # fraction of the frame covered by the blanket


def read_render(path: Path) -> np.ndarray:
    """An RGBA render as float32 (H, W, 4) in [0, 1] (BGR order, as OpenCV reads)."""
    im = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if im is None:
        raise DataError(path, None, "an RGBA PNG written by the Blender job")
    if im.ndim != 3 or im.shape[2] != 4:
        raise DataError(path, None, "an RGBA image with 4 channels", f"shape {im.shape}")
    scale = 65535.0 if im.dtype == np.uint16 else 255.0
    return im.astype(np.float32) / scale


def read_frame(path: Path) -> np.ndarray:
    im = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if im is None:
        raise DataError(path, None, "a readable source frame image (JPG/PNG)")
    return im


def alpha_over(render_rgba: np.ndarray, frame_bgr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Blanket over photo. Returns the composite (uint8 BGR) and the alpha (float32)."""
    h, w = frame_bgr.shape[:2]
    premult = render_rgba[..., :3] * render_rgba[..., 3:4]
    alpha = render_rgba[..., 3]
    if render_rgba.shape[:2] != (h, w):
        premult = cv2.resize(premult, (w, h), interpolation=cv2.INTER_LINEAR)
        alpha = cv2.resize(alpha, (w, h), interpolation=cv2.INTER_LINEAR)
    alpha = np.clip(alpha, 0.0, 1.0)
    photo = frame_bgr.astype(np.float32) / 255.0
    out = premult + (1.0 - alpha[..., None]) * photo
    return np.clip(out * 255.0 + 0.5, 0, 255).astype(np.uint8), alpha


def _write(path: Path, image: np.ndarray, params: Sequence[int] = ()) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), image, list(params)):
        raise StorageError(f"could not write {path}")


def _alpha_box(alpha: np.ndarray) -> tuple[int, int, int, int] | None:
    """(y0, y1, x0, x1) of a render's pixels with any alpha, None for an empty render."""
    rows = np.flatnonzero(alpha.any(axis=1))
    if len(rows) == 0:
        return None
    cols = np.flatnonzero(alpha.any(axis=0))
    return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1


def alpha_over_box(render_png: Path, frame_bgr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`alpha_over` of the render at ``render_png`` onto the photo, blending only
    the box of the pixels the blanket touches (a border render leaves the rest of the
    frame transparent): the same bytes as blending the whole frame, where a pixel of
    alpha 0 keeps the photo's value exactly, at the cost of the box. A render of another
    size than the frame (``resolution_scale < 1``) is blended whole, resized."""
    raw = cv2.imread(str(render_png), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.ndim != 3 or raw.shape[2] != 4 or raw.shape[:2] != frame_bgr.shape[:2]:
        return alpha_over(read_render(render_png), frame_bgr)
    comp = frame_bgr.copy()
    alpha = np.zeros(frame_bgr.shape[:2], dtype=np.float32)
    box = _alpha_box(raw[..., 3])
    if box is None:
        return comp, alpha
    y0, y1, x0, x1 = box
    scale = 65535.0 if raw.dtype == np.uint16 else 255.0
    sub = raw[y0:y1, x0:x1].astype(np.float32) / scale
    comp[y0:y1, x0:x1], alpha[y0:y1, x0:x1] = alpha_over(sub, frame_bgr[y0:y1, x0:x1])
    return comp, alpha


def composite_frame(render_png: Path, source: Path, frame: int, out_dir: Path) -> CompositedFrame:
    """Write ``image_<frame>.jpg`` and ``masks/image_<frame>.png`` into ``out_dir``."""
    comp, alpha = alpha_over_box(render_png, read_frame(source))
    image = FRAME_NAME.format(frame=frame)
    mask = f"{MASK_DIR}/{MASK_NAME.format(frame=frame)}"
    _write(out_dir / image, comp, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    _write(out_dir / mask, np.clip(alpha * 255.0 + 0.5, 0, 255).astype(np.uint8))
    return CompositedFrame(frame, image, mask, float(alpha.mean()))


def contact_sheet(
    images: Sequence[Path], labels: Sequence[str], out: Path, *, max_tiles: int = 12
) -> None:
    """A preview grid of evenly spaced frames, each labelled, for review."""
    if not images:
        return
    n = min(max_tiles, len(images))
    idx = np.unique(np.linspace(0, len(images) - 1, n).round().astype(int))
    tiles = []
    tile_w = 320
    for i in idx:
        im = read_frame(images[i])
        h = max(1, round(im.shape[0] * tile_w / im.shape[1]))
        im = cv2.resize(im, (tile_w, h), interpolation=cv2.INTER_AREA)
        cv2.putText(im, labels[i], (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (0, 0, 0), 3)
        cv2.putText(im, labels[i], (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 1)
        tiles.append(im)
    tile_h = max(t.shape[0] for t in tiles)
    tiles = [
        cv2.copyMakeBorder(t, 0, tile_h - t.shape[0], 0, 0, cv2.BORDER_CONSTANT) for t in tiles
    ]
    cols = min(4, len(tiles))
    rows = math.ceil(len(tiles) / cols)
    blank = np.zeros_like(tiles[0])
    tiles += [blank] * (rows * cols - len(tiles))
    sheet = np.vstack([np.hstack(tiles[r * cols : (r + 1) * cols]) for r in range(rows)])
    _write(out, sheet, [cv2.IMWRITE_JPEG_QUALITY, 85])


def composite_video(
    render_dir: Path,
    render_pattern: str,
    frames: Sequence[int],
    sources: Sequence[Path],
    out_dir: Path,
) -> list[CompositedFrame]:
    """Composite every rendered frame of one video and write its preview sheet."""
    if len(frames) != len(sources):
        raise ValueError(f"{len(frames)} frames but {len(sources)} source images")
    done = [
        composite_frame(render_dir / render_pattern.format(frame=f), Path(src), f, out_dir)
        for f, src in zip(frames, sources, strict=True)
    ]
    contact_sheet(
        [out_dir / c.image for c in done],
        [f"frame {c.frame}" for c in done],
        out_dir / PREVIEW_NAME,
    )
    return done
