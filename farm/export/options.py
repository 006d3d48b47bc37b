"""What an export is asked to do (``farm export``'s options)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class ExportOptions:
    min_frames: int = 1
    run: str | None = None
    link: Literal["hardlink", "copy"] = "hardlink"
    masks: bool = True
    #: Worker processes that build the changed videos (None: one per CPU core).
    jobs: int | None = None
    #: Leave out the videos whose ground-truth check flagged them (``gt_suspect`` in
    #: their manifest). Off by default: the check only points an operator at videos
    #: to review, it excludes nothing by itself.
    exclude_suspects: bool = False
    #: Also write each split's COCO keypoints for 2D pose models
    #: (:mod:`farm.export.coco_keypoints`).
    coco_keypoints: bool = False

    def key(self) -> str:
        """The options that change a video's output (so a change rebuilds it).

        Selection options (``min_frames``, ``exclude_suspects``) are not among them:
        they decide which videos are exported, not what an exported video holds, and
        the writer removes a video they leave out and builds one they let back in.
        ``coco_keypoints`` adds the video's keypoint records: turning it on builds every
        video once more (it is left out of the key when off, so the digests of an
        export made before the option existed still hold)."""
        return f"masks={self.masks}" + (";coco_keypoints" if self.coco_keypoints else "")
