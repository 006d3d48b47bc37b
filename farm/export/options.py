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

    def key(self) -> str:
        """The options that change a video's output (so a change rebuilds it)."""
        return f"masks={self.masks}"
