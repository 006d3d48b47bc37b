"""Each exported video's COCO records, cached between exports.

``<export>/.export/records/<split>/<video>.records`` holds a header line with two byte
lengths, then the video's ``images`` array and its ``annotations`` array as JSON. A
split's annotation file is these arrays spliced together without decoding them, so a
re-export after a few videos changed encodes only those. (A user's raw values may
hold any bytes, so lengths, not a separator, delimit the arrays.)
"""

from __future__ import annotations

from pathlib import Path

import msgspec

from farm.errors import DataError
from farm.export.sources import VideoRecords

RECORDS_DIR = Path(".export") / "records"
_ENCODER = msgspec.json.Encoder()


def records_path(out: Path, key: str) -> Path:
    split, video = key.split("/", 1)
    return Path(out) / RECORDS_DIR / split / f"{video}.records"


def atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to a temporary name and rename it into place."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    tmp.replace(path)


def write_records(path: Path, rec: VideoRecords) -> None:
    images = _ENCODER.encode(rec.images)
    annotations = _ENCODER.encode(rec.annotations)
    header = b"%d %d\n" % (len(images), len(annotations))
    atomic_write(path, header + images + annotations)


def read_fragments(path: Path) -> tuple[bytes, bytes]:
    """The contents (without brackets) of a records file's two arrays."""
    data = path.read_bytes()
    try:
        end = data.index(b"\n")
        n_images, n_annotations = (int(v) for v in data[:end].split())
    except ValueError:
        raise DataError(path, None, "an export records file", "no length header") from None
    images = data[end + 1 : end + 1 + n_images]
    annotations = data[end + 1 + n_images : end + 1 + n_images + n_annotations]
    if len(annotations) != n_annotations:
        raise DataError(path, None, "an export records file", "truncated")
    return images[1:-1], annotations[1:-1]
