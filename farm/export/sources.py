"""Where a video's annotations come from: the interface the writer builds on.

Two sources implement :class:`AnnotationSource`:

- :class:`farm.export.computed_source.ComputedSource` writes every field from the
  video's ground truth (the sequence files and SMPL models, as the Blender job saw
  them; stored by the worker as ``labels.npz``);
- :class:`farm.export.hybrik_source.HybrikJsonSource` keeps the user's existing
  HybrIK / I2L 3DPW JSON, re-pointed at the augmented frames.

``digest(entry)`` names a video's inputs cheaply (file sizes and times), so the
writer can tell whether its cached records are still valid; ``records(entry, slot)``
builds them. Both give the same occlusion labels and coverage for the same joints.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

from farm.storage.finished_videos import VideoEntry

if TYPE_CHECKING:  # torch, seconds: only the sources themselves load it
    from farm.labels.ground_truth import GroundTruthInputs

#: Bump when the records' content changes, so every video is rebuilt once. 3: a
#: frame's source file name is image_{k:05d}.jpg (was named by img_frame_ids[k]).
RECORDS_VERSION = 3


@dataclass
class VideoRecords:
    """The COCO entries of one video."""

    images: list[dict] = field(default_factory=list)
    annotations: list[dict] = field(default_factory=list)
    frames_without_annotation: int = 0
    #: Where the labels came from, counted (summed into the export's report): for the
    #: bench and the tests, and for an operator wondering why an export ran smplx.
    label_sources: Counter = field(default_factory=Counter)
    #: The records hold ``msgspec.Raw`` values (a user's JSON, passed through).
    raw_values: bool = False


class AnnotationSource(Protocol):
    description: str
    #: The sequence files and SMPL models (also what the COCO keypoints are made from).
    dataset: GroundTruthInputs

    def prepare(self) -> None:
        """Load what every video needs (once, before the export's workers fork)."""

    def digest(self, entry: VideoEntry) -> str: ...

    def records(self, entry: VideoEntry, slot: int) -> VideoRecords: ...
