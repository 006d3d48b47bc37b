"""Compositing the rendered blanket onto the source frames, and the frame, mask and
preview files it writes (OpenCV, no Blender)."""

from farm.compositing.alpha_over import (
    FRAME_NAME,
    MASK_DIR,
    MASK_NAME,
    PREVIEW_NAME,
)

__all__ = ["FRAME_NAME", "MASK_DIR", "MASK_NAME", "PREVIEW_NAME"]
