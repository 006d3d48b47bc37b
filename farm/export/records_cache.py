"""Each exported video's COCO records, cached between exports.

``<export>/.export/records/<split>/<video>.records`` holds a header line with two byte
lengths, then the video's ``images`` array and its ``annotations`` array as JSON. A
split's annotation file is these arrays spliced together without decoding them, so a
re-export after a few videos changed encodes only those. (A user's raw values may
hold any bytes, so lengths, not a separator, delimit the arrays.) Where a video's
file lies is the export's naming: :func:`farm.export.layout.records_path`.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path
from typing import BinaryIO

import msgspec
import orjson

from farm.errors import DataError
from farm.export.sources import VideoRecords
from farm.storage.atomic import atomic_write

_ENCODER = msgspec.json.Encoder()


def write_records(path: Path, rec: VideoRecords) -> None:
    # msgspec writes raw values verbatim; orjson formats floats faster (computed records).
    encode = _ENCODER.encode if rec.raw_values else orjson.dumps
    images = encode(rec.images)
    annotations = encode(rec.annotations)
    header = b"%d %d\n" % (len(images), len(annotations))
    atomic_write(path, header + images + annotations)


Range = tuple[int, int]  # (offset, length) of bytes in a file


def fragment_ranges(path: Path) -> tuple[Range, Range]:
    """Where a records file's two arrays' contents (without brackets) lie in it."""
    with path.open("rb") as fh:
        head = fh.read(64)
        size = os.fstat(fh.fileno()).st_size
    try:
        end = head.index(b"\n")
        n_images, n_annotations = (int(v) for v in head[:end].split())
    except ValueError:
        raise DataError(path, None, "an export records file", "no length header") from None
    if end + 1 + n_images + n_annotations != size or min(n_images, n_annotations) < 2:
        raise DataError(path, None, "an export records file", "truncated")
    images = (end + 2, n_images - 2)
    return images, (end + 1 + n_images + 1, n_annotations - 2)


def copy_range(path: Path, dst_fd: int, where: Range) -> None:
    """Append bytes ``where`` of ``path`` to the file open at ``dst_fd``, in the kernel
    where it can (``copy_file_range``: no trip through Python's buffers)."""
    offset, length = where
    with path.open("rb") as src:
        fd = src.fileno()
        while length > 0:
            try:
                n = os.copy_file_range(fd, dst_fd, length, offset)
            except OSError as exc:
                if exc.errno not in (errno.EXDEV, errno.ENOSYS, errno.EINVAL, errno.EOPNOTSUPP):
                    raise
                n = _copy_through_memory(src, dst_fd, offset, length)
            if n == 0:
                raise DataError(path, None, "an export records file", "shorter than its header")
            offset, length = offset + n, length - n


def _copy_through_memory(src: BinaryIO, dst_fd: int, offset: int, length: int) -> int:
    src.seek(offset)
    data = memoryview(src.read(length))
    written = 0
    while written < len(data):
        written += os.write(dst_fd, data[written:])
    return written
