"""The names of an export's files and folders (:mod:`farm.export.writer` draws the tree).

They live here, apart from the code that writes them, because more than the writer
needs them: ``farm eval`` reads a split's annotations by :func:`annotation_file`, and
the evaluation must depend on the export, never the reverse. The module imports
nothing from the farm, so reading a name costs nothing.
"""

from __future__ import annotations

from pathlib import Path

#: Per-split COCO-style annotation files (:func:`annotation_file`).
JSON_DIR = "json"
#: ``imageFiles/<sequence>`` links into the paper's split folders: what HybrIK opens.
IMAGE_ROOT = "imageFiles"
#: What was exported, by digest: what makes a re-export incremental.
INDEX_FILE = "export_index.json"
#: The paper's counts, per split.
STATS_FILE = "stats.json"
#: Where the videos of an object-store output root are mirrored for the export.
SOURCE_MIRROR = Path(".export") / "source"
#: Each exported video's COCO records, cached between exports (:func:`records_path`).
RECORDS_DIR = Path(".export") / "records"
#: Each video's COCO keypoint records (``--coco-keypoints``): :func:`keypoint_records_path`.
KEYPOINT_RECORDS_DIR = Path(".export") / "coco_keypoints"


def annotation_file(export_dir: Path, split: str) -> Path:
    """Where an export keeps one split's annotations (HybrIK's naming)."""
    return Path(export_dir) / JSON_DIR / f"3DPW_{split}_new.json"


def coco_keypoints_file(export_dir: Path, split: str) -> Path:
    """Where an export keeps one split's COCO keypoints (``farm export --coco-keypoints``)."""
    return Path(export_dir) / JSON_DIR / f"3DPW_{split}_coco_keypoints.json"


def hybrik_cache(annotation: Path) -> Path:
    """HybrIK's parsed copy of an annotation file, stale once that file changes."""
    return Path(str(annotation) + ".pt")


def records_path(out: Path, key: str) -> Path:
    """The cached records of the video ``key`` (``<split>/<video>``)."""
    split, video = key.split("/", 1)
    return Path(out) / RECORDS_DIR / split / f"{video}.records"


def keypoint_records_path(out: Path, key: str) -> Path:
    """The cached COCO keypoint records of the video ``key`` (``<split>/<video>``)."""
    split, video = key.split("/", 1)
    return Path(out) / KEYPOINT_RECORDS_DIR / split / f"{video}.records"
