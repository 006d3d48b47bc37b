"""What the labels need to know about a video: which frames of which sequence, where
its masks are, and where its ground truth lives.

Two kinds of video are labelled: a finished one found by its manifest
(:class:`farm.storage.finished_videos.VideoEntry`, at export time) and one still in
its staging folder, right after compositing (:class:`StagedVideo`, in the worker). Both
satisfy :class:`LabelledVideo`, so neither has to pretend to be the other.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol


class LabelledVideo(Protocol):
    """The fields of a video that its labels are computed from."""

    @property
    def split(self) -> str: ...
    @property
    def sequence(self) -> str: ...
    @property
    def video(self) -> str: ...
    @property
    def key(self) -> str: ...
    @property
    def path(self) -> Path: ...
    @property
    def frames(self) -> tuple[int, ...]: ...
    @property
    def masks(self) -> tuple[str, ...]: ...
    @property
    def dataset_root(self) -> str: ...
    @property
    def smpl_dir(self) -> str: ...


@dataclass(frozen=True)
class StagedVideo:
    """A video in its staging folder: its frames and masks, not yet promoted."""

    split: str
    sequence: str
    video: str
    folder: Path
    frames: tuple[int, ...]
    masks: tuple[str, ...]  # relative to the folder
    dataset_root: str
    smpl_dir: str

    @property
    def key(self) -> str:
        return f"{self.split}/{self.video}"

    @property
    def path(self) -> Path:
        return Path(self.folder)
