"""Big JSON files read with msgspec, values kept raw (``msgspec.Raw``) until needed.

A 3DPW annotation file is hundreds of megabytes of floats; turning each into a Python
object is most of the cost of reading it. The readers (a user's HybrIK JSON in the
export, an export's split in ``farm eval``) decode the structure with msgspec, keep
the arrays as raw JSON text, and parse one field of many records in a single call
(:func:`parse_many`). When that fails they parse record by record, so that the error
names the record.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

import msgspec
import numpy as np
import orjson

_AT = re.compile(r" - at `\$\.?(.*)`$")


def parse_many(raws: Sequence[msgspec.Raw | bytes]) -> np.ndarray | None:
    """The raw JSON arrays ``raws`` as one float64 array (records first), or None when
    one of them is not an array of numbers of the same shape as the others."""
    try:
        block = np.asarray(orjson.loads(b"[" + b",".join(raws) + b"]"), dtype=np.float64)
    except (orjson.JSONDecodeError, TypeError, ValueError):
        return None
    return block if len(block) == len(raws) else None


def error_place(exc: msgspec.ValidationError) -> str | None:
    """Where in the document msgspec found the error, as a key (``annotations[3].id``):
    the path it reports, plus the missing field's name when one is missing."""
    msg = str(exc)
    m = _AT.search(msg)
    place = m.group(1) if m else None
    if "missing required field" in msg:
        missing = msg.split("`")[1]
        place = f"{place}.{missing}" if place else missing
    return place
